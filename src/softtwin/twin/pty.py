"""The digital twin behind a pseudo-terminal, in real time: a serial port like the robot's.

:class:`PtyTwin` runs a :class:`~softtwin.twin.robot.SimulatedRobot` and its
:class:`~softtwin.twin.firmware.FirmwareEmulator` on the real clock in a background thread and
exposes the firmware's serial line as the slave side of a pseudo-terminal (``os.openpty``, raw
mode). pyserial, a terminal (``screen /dev/pts/N``), :class:`softtwin.serial.link.SerialLink` and the
server open it as they open a real board. Optionally a symlink (``link_path``) points at it,
and is re-pointed when the board is "re-plugged".

Differences from a real Arduino, and the switches that emulate them:

- opening a pty does not reset the board (there is no DTR line). ``reset_on_open=True``
  emulates the Arduino's reset-on-open: when a host opens (or flushes) the port, the board is
  held in reset for ``reset_delay_s`` (the bootloader: silent, valves closed, input lost), then
  boots (``BOOT ... EXT``). Detected through the pty's packet mode (a host's open flushes the
  slave's input queue, which the master sees as ``TIOCPKT_FLUSHREAD``).
- when no host has the port open, what the firmware sends accumulates in the pty (up to the
  kernel's buffer, then it is dropped); a host that opens the port flushes it (pyserial does).

Fault switches (thread-safe Python API on the running twin; ``softtwin sim`` also maps
signals to some of them):

- :meth:`PtyTwin.set_line_faults`: drop frames (probability), corrupt frames (flip a bit),
  delay frames, on either direction;
- :meth:`PtyTwin.set_sensor_fault` / :meth:`PtyTwin.freeze`: freeze a sensor, a TOF that reads
  0 / its maximum / has ten times the outliers, a missing or silent sensor;
- :meth:`PtyTwin.reset_board`: the board resets (``BOOT`` again, its state lost);
- :meth:`PtyTwin.unplug` / :meth:`PtyTwin.replug`: the USB cable is pulled (the pty is closed:
  the host's reads fail) and plugged back (a new pty, the symlink re-pointed, ``BOOT ...
  POWER``);
- :meth:`PtyTwin.press_estop`: the emergency-stop input.
"""

from __future__ import annotations

import errno
import fcntl
import heapq
import logging
import os
import select
import struct
import termios
import threading
import tty
from pathlib import Path

from softtwin.model.robot import Robot
from softtwin.twin.clock import Clock, RealClock
from softtwin.twin.device import LineFaults
from softtwin.twin.firmware import FirmwareEmulator
from softtwin.twin.robot import SimulatedRobot

__all__ = ["PtyTwin", "point_symlink"]

log = logging.getLogger(__name__)

_TIOCPKT = getattr(termios, "TIOCPKT", 0x5420)
_TIOCPKT_FLUSHREAD = 0x01
#: Longest idle wait of the loop [s] (it wakes earlier for every firmware event and input).
IDLE_S = 0.005
#: Input kept while looking for a line end (line faults on) [bytes].
_PENDING_MAX = 1 << 16


def point_symlink(link: str | Path, target: str) -> None:
    """Atomically (re-)point a symlink.

    Parameters
    ----------
    link : str or Path
        the symlink (replaced if it exists).
    target : str
        what it points at (e.g. the pty's device path).
    """
    link = Path(link)
    tmp = link.with_name(f".{link.name}.{os.getpid()}.tmp")
    if tmp.is_symlink() or tmp.exists():
        tmp.unlink()
    os.symlink(target, tmp)
    os.replace(tmp, link)


class PtyTwin:
    """The simulated robot and its firmware behind a pseudo-terminal, in real time.

    Parameters
    ----------
    robot : Robot
    seed : int
        Seeds the simulated robot and the line faults.
    link_path : str or Path, optional
        Create (and re-point on re-plug) a symlink there to the pty's device.
    clock : Clock, optional
        Default :class:`~softtwin.twin.clock.RealClock`.
    reset_on_open : bool
        Emulate the Arduino's reset when a host opens the port.
    reset_delay_s : float [s]
        Time the board stays in reset (bootloader) before its ``BOOT``.
    firmware_args : dict, optional
        Extra :class:`~softtwin.twin.firmware.FirmwareEmulator` arguments.
    sim : SimulatedRobot, optional

    Attributes
    ----------
    path : str
        The pty's slave device (``/dev/pts/N``); changes on :meth:`replug`.
    sim, firmware
    plugged : bool
    resets_on_open : int
        Resets triggered by a host opening the port.

    Examples
    --------
    >>> with PtyTwin(robot, link_path="/tmp/peter") as twin:     # doctest: +SKIP
    ...     link = SerialLink("/tmp/peter"); link.open()
    """

    def __init__(
        self,
        robot: Robot,
        seed: int = 0,
        *,
        link_path: str | Path | None = None,
        clock: Clock | None = None,
        reset_on_open: bool = False,
        reset_delay_s: float = 0.25,
        firmware_args: dict | None = None,
        sim: SimulatedRobot | None = None,
    ) -> None:
        self.robot = robot
        self.clock = clock if clock is not None else RealClock()
        self.sim = sim if sim is not None else SimulatedRobot(robot, seed, t0_s=self.clock.now())
        self.firmware = FirmwareEmulator(robot, self.sim, self.clock, **(firmware_args or {}))
        self.link_path = Path(link_path) if link_path is not None else None
        self.reset_on_open = bool(reset_on_open)
        self.reset_delay_s = float(reset_delay_s)
        self.faults = {"tx": LineFaults(seed * 2 + 1), "rx": LineFaults(seed * 2 + 2)}
        self.resets_on_open = 0
        self.bytes_in = self.bytes_out = self.bytes_lost = 0
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._master = self._slave = -1
        self.path = ""
        self.plugged = False
        self._in_reset_until: float | None = None
        self._pending_out = bytearray()
        self._delayed: list = []  # (due_s, n, direction, bytes)
        self._n = 0
        self._partial = {"rx": bytearray(), "tx": bytearray()}  # a line cut between reads

    # ------------------------------------------------------------------ life cycle
    def start(self) -> PtyTwin:
        """Open the pty (and the symlink), start the loop; returns self."""
        with self._lock:
            if self._thread is not None:
                return self
            self._plug()
            self._thread = threading.Thread(target=self._loop, name="pty-twin", daemon=True)
            self._thread.start()
        return self

    def stop(self) -> None:
        """Close every valve, stop the loop, close the pty, remove the symlink. Idempotent."""
        self._stop.set()
        t = self._thread
        if t is not None and t is not threading.current_thread():
            t.join(2.0)
        with self._lock:
            self.firmware.close_valves()
            self._close_pty()
            if self.link_path is not None and self.link_path.is_symlink():
                try:
                    self.link_path.unlink()
                except OSError:
                    pass

    def __enter__(self) -> PtyTwin:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def _plug(self) -> None:
        master, slave = os.openpty()
        tty.setraw(slave)
        tty.setraw(master)
        fcntl.ioctl(master, _TIOCPKT, struct.pack("i", 1))
        os.set_blocking(master, False)
        self._master, self._slave = master, slave
        self.path = os.ttyname(slave)
        self.plugged = True
        self._pending_out.clear()
        if self.link_path is not None:
            point_symlink(self.link_path, self.path)

    def _close_pty(self) -> None:
        for fd in (self._master, self._slave):
            if fd >= 0:
                try:
                    os.close(fd)
                except OSError:
                    pass
        self._master = self._slave = -1
        self.plugged = False

    # ------------------------------------------------------------------ fault switches
    def set_line_faults(self, direction: str = "tx", **kw) -> None:
        """Configure frame faults of one or both directions of the line.

        Parameters
        ----------
        direction : str
            ``"tx"`` (firmware -> host), ``"rx"`` (host -> firmware) or ``"both"``.
        **kw
            ``drop``, ``corrupt`` (probabilities), ``delay_s`` [s]: see
            :meth:`~softtwin.twin.device.LineFaults.configure`.
        """
        dirs = ("tx", "rx") if direction == "both" else (direction,)
        with self._lock:
            for d in dirs:
                if d not in self.faults:
                    raise ValueError(f"direction {direction!r} is not 'tx', 'rx' or 'both'")
                self.faults[d].configure(**kw)

    def set_sensor_fault(self, sensor: str, module: int, fault: str | None) -> None:
        """Switch a sensor fault on or off (:meth:`SimulatedRobot.set_sensor_fault`).

        Parameters
        ----------
        sensor : {"tof", "imu"}
            which kind.
        module : int
            1-based.
        fault : str or None
            the fault (None: healthy), as for :meth:`SimulatedRobot.set_sensor_fault`.
        """
        with self._lock:
            self.sim.set_sensor_fault(sensor, module, fault)

    def freeze(self, sensor: str, module: int, on: bool = True) -> None:
        """Freeze (or unfreeze) a sensor.

        Parameters
        ----------
        sensor : {"tof", "imu"}
            which kind.
        module : int
            1-based.
        on : bool
            freeze (True) or unfreeze (False).
        """
        with self._lock:
            self.sim.freeze(sensor, module, on)

    def press_estop(self, pressed: bool = True) -> None:
        """Press (or release) the emergency-stop input.

        Parameters
        ----------
        pressed : bool
            press (True) or release (False).
        """
        with self._lock:
            self.firmware.set_estop_input(pressed)

    def reset_board(self, cause: str = "EXT", hold_s: float = 0.0) -> None:
        """Reset the board: held in reset (silent, valves closed), then BOOT.

        Parameters
        ----------
        cause : str
            the ``BOOT`` frame's reset cause, one of :data:`~softtwin.serial.protocol.RESET_CAUSES`.
        hold_s : float [s]
            how long it is held in reset.
        """
        with self._lock:
            self._begin_reset(hold_s, cause)

    def unplug(self) -> None:
        """Pull the cable: the pty is closed (the host's reads and writes fail), the board is
        off (valves closed: the robot holds its air)."""
        with self._lock:
            if not self.plugged:
                return
            self.firmware.close_valves()
            self._close_pty()
            self._delayed.clear()
            self._in_reset_until = None

    def replug(self) -> str:
        """Plug the cable back: a new pty (the symlink re-pointed), the board boots (``POWER``).

        Returns
        -------
        str
            The new device path.
        """
        with self._lock:
            if not self.plugged:
                self._plug()
                self.firmware.take_output()
                self.firmware.boot("POWER")
            return self.path

    def _begin_reset(self, hold_s: float, cause: str) -> None:
        fw = self.firmware
        fw.close_valves()
        if hold_s <= 0:
            fw.take_output()
            fw.boot(cause)
            self._in_reset_until = None
        else:
            self._in_reset_until = self.clock.now() + hold_s
            self._reset_cause = cause

    # ------------------------------------------------------------------ the loop
    def _loop(self) -> None:
        while not self._stop.is_set():
            with self._lock:
                master = self._master
                wait = self._wait_s()
            if master < 0:
                self._stop.wait(IDLE_S)
                continue
            try:
                r, _, _ = select.select([master], [], [], wait)
            except (OSError, ValueError):  # closed by unplug() meanwhile
                continue
            with self._lock:
                if self._master != master:
                    continue
                if r:
                    self._read(master)
                self._run_firmware()
                self._write(master)

    def _wait_s(self) -> float:
        now = self.clock.now()
        t = now + IDLE_S
        if self._in_reset_until is not None:
            t = min(t, self._in_reset_until)
        else:
            t = min(t, self.firmware.next_event_s(all_tx=True))
        if self._delayed:
            t = min(t, self._delayed[0][0])
        if self._pending_out:
            t = min(t, now + 0.001)
        return max(0.0, t - now)

    def _read(self, master: int) -> None:
        try:
            data = os.read(master, 4096)
        except BlockingIOError:
            return
        except OSError as e:
            if e.errno in (errno.EIO, errno.EBADF):
                return
            raise
        if not data:
            return
        ctrl, data = data[0], data[1:]
        if ctrl != 0:  # packet mode status byte
            if ctrl & _TIOCPKT_FLUSHREAD and self.reset_on_open and self._in_reset_until is None:
                self.resets_on_open += 1
                self._begin_reset(self.reset_delay_s, "EXT")
            return
        self.bytes_in += len(data)
        if self._in_reset_until is not None:
            return  # the board is in reset: what it is sent is lost
        self._through_faults("rx", data, self.firmware.feed, self.clock.now())

    def _run_firmware(self) -> None:
        now = self.clock.now()
        while self._delayed and self._delayed[0][0] <= now:
            _, _, d, line = heapq.heappop(self._delayed)
            if d == "rx":
                if self._in_reset_until is None:
                    self.firmware.feed(line)
            else:
                self._queue_out(line)
        if self._in_reset_until is not None:
            if now < self._in_reset_until:
                return
            self._in_reset_until = None
            self.firmware.take_output()
            self.firmware.boot(getattr(self, "_reset_cause", "EXT"))
        self.firmware.tick()
        out = self.firmware.take_output()
        if not out:
            return
        self._through_faults("tx", out, self._queue_out, now)

    def _through_faults(self, direction: str, data: bytes, deliver, now: float) -> None:
        """Pass bytes of one direction ("rx": host -> firmware, "tx": firmware -> host) through
        its line faults: whole lines are dropped, corrupted or delayed (queued until due);
        without active faults the bytes go straight to ``deliver``."""
        f = self.faults[direction]
        if not f.active:
            deliver(data)
            return
        *lines, rest = bytes(self._partial[direction] + data).split(b"\n")
        self._partial[direction] = bytearray(rest[-_PENDING_MAX:])
        for line in lines:
            out = f.apply(line + b"\n", now)
            if out is None:
                continue
            t, line = out
            if t > now:
                self._n += 1
                heapq.heappush(self._delayed, (t, self._n, direction, line))
            else:
                deliver(line)

    def _queue_out(self, data: bytes) -> None:
        self._pending_out += data

    def _write(self, master: int) -> None:
        if not self._pending_out:
            return
        try:
            n = os.write(master, bytes(self._pending_out))
        except BlockingIOError:  # the pty is full (nobody reads): lost on the wire, as on a UART
            self.bytes_lost += len(self._pending_out)
            self._pending_out.clear()
            return
        except OSError as e:
            if e.errno in (errno.EIO, errno.EBADF):
                return
            raise
        self.bytes_out += n
        del self._pending_out[:n]
