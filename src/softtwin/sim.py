"""``softtwin sim``: the digital twin behind a pseudo-terminal, until SIGINT or SIGTERM.

Prints the device path (``/dev/pts/N``) as the first line of standard output, optionally
creates a symlink to it (``--link``), and serves the firmware's serial protocol in real time:
connect pyserial, ``screen``, ``softtwin.serial.link.SerialLink`` or the server to it as to the robot.

Signals: SIGINT / SIGTERM close every valve and exit 0 (the symlink is removed); SIGUSR1
resets the board (``BOOT`` again, its state lost); SIGUSR2 unplugs the cable for
``--unplug-s`` seconds (the pty closes; a new one comes up behind the same ``--link``).
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading

from softtwin.model.robot import default_robot_path, load_robot

__all__ = ["register", "run_sim", "main"]


def run_sim(args, stop: threading.Event | None = None, ready=None) -> int:
    """Run the twin for parsed ``args`` until ``stop`` is set (or a signal); exit status.

    Parameters
    ----------
    args : argparse.Namespace
        ``robot``, ``seed``, ``link``, ``reset_on_open``, ``reset_delay_s``, ``unplug_s``.
    stop : threading.Event, optional
        Set it to stop (default: a new event set by SIGINT / SIGTERM).
    ready : callable (PtyTwin) -> None, optional
        Called once the pty is up.
    """
    from softtwin.twin.pty import PtyTwin

    robot = load_robot(args.robot)
    stop = stop if stop is not None else threading.Event()
    twin = PtyTwin(
        robot, args.seed, link_path=args.link, reset_on_open=args.reset_on_open, reset_delay_s=args.reset_delay_s
    )
    in_main = threading.current_thread() is threading.main_thread()
    old = {}
    if in_main:

        def on_stop(signum, frame):
            stop.set()

        def on_reset(signum, frame):
            twin.reset_board("EXT")

        def on_unplug(signum, frame):
            twin.unplug()
            timer = threading.Timer(args.unplug_s, twin.replug)
            timer.daemon = True
            timer.start()

        for sig, fn in (
            (signal.SIGINT, on_stop),
            (signal.SIGTERM, on_stop),
            (signal.SIGUSR1, on_reset),
            (signal.SIGUSR2, on_unplug),
        ):
            old[sig] = signal.signal(sig, fn)
    try:
        twin.start()
        print(twin.path, flush=True)
        counts = ",".join(str(n) for n in robot.actuator_counts)
        print(
            f"softtwin sim: {robot.name} ({robot.n_modules} modules, actuators {counts}), "
            f"seed {args.seed}, on {twin.path}"
            + (f" (link {args.link})" if args.link else "")
            + (", reset on open" if args.reset_on_open else "")
            + "; SIGINT/SIGTERM to stop, SIGUSR1 resets the board, SIGUSR2 unplugs it",
            file=sys.stderr,
            flush=True,
        )
        if ready is not None:
            ready(twin)
        while not stop.wait(0.2):
            pass
    finally:
        twin.stop()
        for sig, prev in old.items():
            signal.signal(sig, prev)
    print("softtwin sim: stopped, valves closed", file=sys.stderr, flush=True)
    return 0


def register(subparsers) -> argparse.ArgumentParser:
    """Add ``sim`` to the ``softtwin`` subcommands (``set_defaults(func=...)``).

    Parameters
    ----------
    subparsers : argparse._SubParsersAction
        What ``ArgumentParser.add_subparsers`` returned.
    """
    ap = subparsers.add_parser(
        "sim",
        help="run the digital twin behind a pseudo-terminal (a serial port like the robot's)",
        description="Simulate the robot and its firmware in real time behind a pseudo-terminal "
        "and print its device path; connect to it as to the robot. SIGINT/SIGTERM stop it "
        "(valves closed), SIGUSR1 resets the board, SIGUSR2 unplugs it for --unplug-s.",
    )
    ap.add_argument(
        "--robot", default=str(default_robot_path()), help="robot description (TOML; default robots/peter.toml)"
    )
    ap.add_argument("--seed", type=int, default=0, help="seed of the sensor noise (default 0)")
    ap.add_argument("--link", metavar="PATH", help="also create a symlink PATH to the device")
    ap.add_argument(
        "--reset-on-open", action="store_true", help="reset the board when a host opens the port (as an Arduino does)"
    )
    ap.add_argument(
        "--reset-delay-s", type=float, default=0.25, help="time the board stays in reset before BOOT [s] (default 0.25)"
    )
    ap.add_argument("--unplug-s", type=float, default=1.0, help="how long SIGUSR2 unplugs the board [s] (default 1)")
    ap.set_defaults(func=run_sim)
    return ap


def main(argv: list[str] | None = None) -> int:
    """``python -m softtwin.sim`` (the same as ``softtwin sim``); exit status.

    Parameters
    ----------
    argv : list of str, optional
        The arguments after ``sim`` (default ``sys.argv[1:]``).
    """
    parser = argparse.ArgumentParser(prog="softtwin")
    sub = parser.add_subparsers(dest="command", required=True)
    register(sub)
    args = parser.parse_args(["sim", *(sys.argv[1:] if argv is None else argv)])
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
