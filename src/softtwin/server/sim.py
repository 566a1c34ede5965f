"""``softtwin serve --sim``: the digital twin behind a real pseudo-terminal, in real time.

The server talks to it through :class:`softtwin.serial.link.SerialLink` on the pty, exactly as to the
robot's serial port (the full serial path: framing, checksums, handshake, heartbeat, ACKs,
reconnection). :class:`SimTwin` wraps :class:`softtwin.twin.pty.PtyTwin` (the simulated robot
and its firmware emulator on the real clock, in a thread of this process) with what the server
and its tests need:

- a stable port path (a symlink re-pointed at the new pty after a replug, as a USB serial
  device comes back under the same name);
- the fault switches (cable, board reset, e-stop input, sensor faults);
- the ground truth for the recording (:meth:`SimTwin.truth`);
- a log of the host frames the firmware received (:attr:`SimTwin.lines_in`): what reached the
  robot, and when (``time.monotonic``).
"""

from __future__ import annotations

import logging
import os
import tempfile
import threading
import time
from pathlib import Path

from softtwin.model.robot import Robot

__all__ = ["SimTwin", "default_sim_baud", "default_sim_tx_buffer"]

log = logging.getLogger("softtwin.sim")


def default_sim_baud(robot: Robot) -> int:
    """115200 (the robot's) while one 50 Hz telemetry cycle fits in it, else 1 Mbaud.

    Parameters
    ----------
    robot : Robot
        the robot description (module and actuator counts).
    """
    cycle_bytes = 40 + 6 * robot.n_actuators + 46 * robot.n_modules  # STA + one IMU per module
    return 115200 if cycle_bytes * 50 * 10 < 0.9 * 115200 else 1_000_000


def default_sim_tx_buffer(robot: Robot) -> int:
    """The emulated UART's transmit buffer [bytes]: the firmware's 512, or what one telemetry
    cycle needs when that is more (9 modules: STA + 9 IMU + 9 TOF, ~900 bytes; with 512 the
    firmware drops the last modules' IMU frames every cycle).

    Parameters
    ----------
    robot : Robot
        the robot description (module and actuator counts).
    """
    cycle = 64 + 12 * robot.n_actuators + 2 * 48 * robot.n_modules
    return max(512, 256 * -(-(cycle + 56) // 256))


class SimTwin:
    """The twin behind a pseudo-terminal (see the module docstring).

    Parameters
    ----------
    robot : softtwin.model.robot.Robot
    seed : int
        Sensor noise and timing seed.
    baud : int or None
        Emulated line speed [bit/s] (None: unlimited; default :func:`default_sim_baud`).
    tx_buffer_bytes : int, optional
        The emulated UART's transmit buffer (default :func:`default_sim_tx_buffer`).
    """

    def __init__(self, robot: Robot, seed: int = 0, baud: int | None = -1, tx_buffer_bytes: int | None = None) -> None:
        from softtwin.serial.protocol import LineAssembler
        from softtwin.twin.pty import PtyTwin

        self.robot = robot
        if baud == -1:
            baud = default_sim_baud(robot)
        if tx_buffer_bytes is None:
            tx_buffer_bytes = default_sim_tx_buffer(robot)
        self._dir = tempfile.mkdtemp(prefix="softtwin-sim-")
        self.port = str(Path(self._dir) / "ttySIM")
        self.twin = PtyTwin(
            robot, seed, link_path=self.port, firmware_args={"baud": baud, "tx_buffer_bytes": tx_buffer_bytes}
        )
        self.baud = baud
        self.lines_in: list[tuple[float, bytes]] = []  # host lines received (time, line), bounded
        self._asm = LineAssembler(max_line=4096)
        fw = self.twin.firmware
        feed = fw.feed

        def logged_feed(data: bytes) -> None:  # the twin's thread, under its lock
            now = time.monotonic()
            for line in self._asm.feed(data):
                self.lines_in.append((now, line))
            if len(self.lines_in) > 20000:
                del self.lines_in[:10000]
            feed(data)

        fw.feed = logged_feed  # type: ignore[method-assign]  # wraps this instance's feed on purpose

    @property
    def sim(self):
        return self.twin.sim

    @property
    def firmware(self):
        return self.twin.firmware

    # --- switches ----------------------------------------------------------------------------
    def start(self) -> SimTwin:
        self.twin.start()
        return self

    def stop(self) -> None:
        self.twin.stop()
        try:
            os.rmdir(self._dir)
        except OSError:
            pass

    def unplug(self) -> None:
        """Pull the cable: the host's port dies, the board is off (valves closed)."""
        self.twin.unplug()
        log.info("sim: cable pulled")

    def replug(self) -> None:
        """Plug the cable back: a new pty under the same path, the board boots."""
        self.twin.replug()
        log.info("sim: cable plugged back")

    def reset_board(self, cause: str = "EXT") -> None:
        """The board reboots (``BOOT``): every state lost, valves closed.

        Parameters
        ----------
        cause : str
            the ``BOOT`` frame's reset cause, one of :data:`~softtwin.serial.protocol.RESET_CAUSES`.
        """
        self.twin.reset_board(cause)
        log.info("sim: board reset (%s)", cause)

    def set_estop_input(self, pressed: bool) -> None:
        """Press or release the board's emergency-stop input.

        Parameters
        ----------
        pressed : bool
            press (True) or release (False).
        """
        self.twin.press_estop(pressed)

    def set_sensor_fault(self, sensor: str, module: int, fault: str | None) -> None:
        """Switch a sensor fault on or off (:meth:`softtwin.twin.robot.SimulatedRobot.set_sensor_fault`).

        Parameters
        ----------
        sensor : {"tof", "imu"}
            which kind.
        module : int
            1-based.
        fault : str or None
            the fault (None: healthy).
        """
        self.twin.set_sensor_fault(sensor, module, fault)

    def truth(self):
        """The true pose now (``softtwin.model.kinematics.Pose``)."""
        with self.twin._lock:
            return self.twin.sim.truth()

    def valve_states(self) -> str:
        """One of ``-IV`` per actuator, as the firmware has them now."""
        with self.twin._lock:
            return self.twin.firmware.valve_states()

    def host_verbs(self) -> list[str]:
        """Verbs of the host lines received so far (``HELLO``, ``HB``, ``INF``, ...)."""
        return [line.split(b" ", 1)[0].decode("ascii", "replace") for _, line in list(self.lines_in)]


def _event_reporter(twin: SimTwin, stop: threading.Event, period_s: float = 0.005) -> threading.Thread:
    """``--events``: print what happens at the firmware, in order, stamped with the time it
    happened (``time.monotonic()``: comparable with any process's on this machine)::

        valve T J S      actuator J (flat, 0-based) set to S (- closed, I inflate, V vent) at T
        host T LINE      the firmware received the host line LINE at T (HB, INF, VNT, ...)

    Hooks the firmware's input now (nothing it receives from here on is missed) and returns
    the thread (not started) that prints every ``period_s``; the events carry their own times (the valve changes the
    simulated robot logged, the host lines as they came off the pty), so the polling does not
    blur them. The thread runs until ``stop`` and prints what is left on the way out.
    """
    import queue
    import sys

    from softtwin.serial.protocol import LineAssembler

    chars = {0: "-", 1: "I", -1: "V"}  # Valve.CLOSED, INFLATE, VENT
    lines: queue.SimpleQueue = queue.SimpleQueue()
    asm = LineAssembler(max_line=4096)
    fw = twin.firmware
    feed = fw.feed  # SimTwin's logging feed (lines_in): keep it

    def reported_feed(data: bytes) -> None:  # the twin's thread, under its lock
        now = time.monotonic()
        for line in asm.feed(data):
            lines.put((now, line))
        feed(data)

    with twin.twin._lock:
        fw.feed = reported_feed

    def run() -> None:
        sent = 0  # valve_log entries printed (the whole log: it is never trimmed)
        while True:
            done = stop.wait(period_s)
            with twin.twin._lock:
                log = twin.sim.valve_log
                new_valves = log[sent:]
                sent = len(log)
            out = []
            while True:
                try:
                    t, line = lines.get_nowait()
                except queue.Empty:
                    break
                out.append((t, 1, f"host {t:.6f} {line.decode('ascii', 'replace').rstrip()}"))
            out.extend((e.t_s, 0, f"valve {e.t_s:.6f} {e.actuator} {chars.get(int(e.state), '?')}") for e in new_valves)
            if out:
                out.sort(key=lambda x: (x[0], x[1]))
                try:
                    sys.stdout.write("".join(o[2] + "\n" for o in out))
                    sys.stdout.flush()
                except (OSError, ValueError):  # nobody reads any more
                    return
            if done:
                return

    return threading.Thread(target=run, daemon=True, name="sim-events")


def main(argv: list[str] | None = None) -> int:
    """``python -m softtwin.server.sim [--robot FILE] [--baud N] [--seed N] [--events]``: the
    twin behind a pty in its own process; prints ``port: PATH`` and runs until stdin closes or
    SIGTERM (for benchmarks and fault tests: the server then talks to it with ``softtwin serve
    --serial PATH``, and may be killed and restarted while the twin lives on). ``--events``
    then prints every valve change and every host line the firmware receives, with its
    ``time.monotonic()`` (see :func:`_event_reporter`).

    Parameters
    ----------
    argv : list of str, optional
        The arguments (default ``sys.argv[1:]``).
    """
    import argparse
    import signal
    import sys

    from softtwin.model.robot import default_robot_path, load_robot

    p = argparse.ArgumentParser(prog="python -m softtwin.server.sim")
    p.add_argument("--robot", default=str(default_robot_path()))
    p.add_argument("--baud", type=int, default=-1, help="0: unlimited; default: enough for the robot")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--events",
        action="store_true",
        help="print the valve changes and the host lines received, with their "
        "time.monotonic() (lines 'valve T J S' and 'host T LINE')",
    )
    a = p.parse_args(argv)
    twin = SimTwin(load_robot(a.robot), seed=a.seed, baud=None if a.baud == 0 else a.baud).start()
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())

    def stdin_closed():
        try:
            sys.stdin.read()
        except (ValueError, OSError):
            pass
        stop.set()

    threading.Thread(target=stdin_closed, daemon=True).start()
    reported = threading.Event()
    reporter = _event_reporter(twin, reported) if a.events else None
    print(f"port: {twin.port}", flush=True)  # the first line; the events come after it
    if reporter is not None:
        reporter.start()
    try:
        stop.wait()
    except KeyboardInterrupt:
        pass
    twin.stop()
    reported.set()  # the last events (the valves twin.stop() closed) still go out
    if reporter is not None:
        reporter.join(1.0)
    return 0


if __name__ == "__main__":
    import sys

    sys.exit(main())
