"""The ``softtwin`` command line: one subcommand per job, ``--help`` on each."""

from __future__ import annotations

import argparse
import os
import re
import sys
import tempfile
from pathlib import Path

from softtwin import __version__


def _observe(args) -> int:
    from softtwin.estimation.observers import make_observer
    from softtwin.model.robot import load_robot
    from softtwin.sensorlog import format_pose_csv, read_sensor_csv

    robot = load_robot(args.robot)
    observer = make_observer(args.observer, robot, args.tare_s)
    log = read_sensor_csv(args.sensors, n_modules=robot.n_modules)
    pose, _ = observer.observe(log.t, log.tof, log.roll, log.pitch)
    text = format_pose_csv(log.t, pose.p_upper, pose.p_tip)
    if args.output in (None, "-"):
        sys.stdout.write(text)
    else:
        write_atomically(args.output, text)
    return 0


def write_atomically(path, text: str) -> None:
    """Write a file whole or not at all (temporary file in the same folder, then rename).

    Parameters
    ----------
    path : str or os.PathLike
        The file written (replaced if there).
    text : str
        Its whole content (UTF-8, newlines as given).
    """
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent or ".")
    try:
        with os.fdopen(fd, "w", encoding="utf-8", newline="") as f:
            f.write(text)
        os.replace(tmp, path)
    except BaseException:
        os.unlink(tmp)
        raise


#: a value that starts like a negative number: "-5", "-.5", "-5,3,108" (argparse takes only
#: "-5" and "-.5" for numbers, and reads "-5,3,108" as an unknown option)
_NEGATIVE_VALUE = re.compile(r"-\.?\d")


def join_negative_values(argv, options) -> list[str]:
    """``["--target-mm", "-5,3,108"]`` -> ``["--target-mm=-5,3,108"]`` for the ``options`` that
    take one value which may start with a minus (a negative coordinate); everything else, and
    everything after ``--``, unchanged.

    Parameters
    ----------
    argv : iterable of str
        Command-line arguments.
    options : iterable of str
        Long options whose value may start with a minus, e.g. ``"--target-mm"``.
    """
    options = set(options)
    argv = list(argv)
    out: list[str] = []
    i = 0
    while i < len(argv):
        a = argv[i]
        if a == "--":
            out.extend(argv[i:])
            break
        if a in options and i + 1 < len(argv) and _NEGATIVE_VALUE.match(argv[i + 1]):
            out.append(f"{a}={argv[i + 1]}")
            i += 2
            continue
        out.append(a)
        i += 1
    return out


def build_parser() -> argparse.ArgumentParser:
    from softtwin.estimation.observers import DEFAULT_OBSERVER, OBSERVERS

    parser = argparse.ArgumentParser(
        prog="softtwin",
        description="Teleoperate modular pneumatic soft robots, observe their pose, simulate them.",
    )
    parser.add_argument("--version", action="version", version=f"softtwin {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True

    obs = sub.add_parser(
        "observe",
        help="observe platform positions from a sensor log (CSV in, CSV out)",
        description="Run an observer over a sensor log (t_s,m1_tof_mm,m1_roll_deg,m1_pitch_deg,...) "
        "and write t_s,m1_x_mm,...,tip_z_mm, one row per input row.",
    )
    obs.add_argument("--robot", required=True, help="robot description (TOML)")
    obs.add_argument(
        "--observer",
        default=DEFAULT_OBSERVER,
        choices=list(OBSERVERS),
        help=f"observer (default {DEFAULT_OBSERVER}; rigid = the paper's)",
    )
    obs.add_argument(
        "--tare-s",
        type=float,
        default=0.0,
        metavar="S",
        help="the robot rests straight for the first S seconds: take the IMU readings there as zero (default 0: off)",
    )
    obs.add_argument("-o", "--output", help="output CSV file (default: standard output)")
    obs.add_argument("sensors", help="sensor log CSV")
    obs.set_defaults(func=_observe)

    for register in _EXTRA_COMMANDS:
        register(sub)
    return parser


def _register_extras() -> list:
    """Subcommands that live in their own modules (each has ``register(subparsers)``)."""
    import importlib

    out = []
    _NEGATIVE_VALUE_OPTIONS.clear()
    for name in EXTRA_COMMAND_MODULES:
        mod = importlib.import_module(name)
        out.append(mod.register)
        _NEGATIVE_VALUE_OPTIONS.update(getattr(mod, "NEGATIVE_VALUE_OPTIONS", ()))
    return out


#: modules that add a subcommand (each imports its heavy dependencies only when run); one may
#: list ``NEGATIVE_VALUE_OPTIONS``: options whose value may start with a minus (see
#: :func:`join_negative_values`)
EXTRA_COMMAND_MODULES = (
    "softtwin.sim",
    "softtwin.experiment",
    "softtwin.calibrate",
    "softtwin.serve",
    "softtwin.move",
    "softtwin.replay",
    "softtwin.ros2_cli",
    "softtwin.mocap",
)


_EXTRA_COMMANDS: list = []
_NEGATIVE_VALUE_OPTIONS: set[str] = set()


def main(argv: list[str] | None = None) -> int:
    """Run the ``softtwin`` command line; exit status (2 on a usage or data error).

    Parameters
    ----------
    argv : list of str, optional
        The arguments (default ``sys.argv[1:]``).
    """
    from softtwin.model.robot import RobotError
    from softtwin.sensorlog import LogError

    _EXTRA_COMMANDS[:] = _register_extras()
    parser = build_parser()
    if argv is None:
        argv = sys.argv[1:]
    args = parser.parse_args(join_negative_values(argv, _NEGATIVE_VALUE_OPTIONS))
    try:
        return int(args.func(args) or 0)
    except (RobotError, LogError, ValueError) as exc:
        print(f"softtwin {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:
        return 0


if __name__ == "__main__":
    sys.exit(main())
