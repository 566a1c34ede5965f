"""A minimal, scriptable fake firmware behind a pseudo-terminal, for the link tests.

Not the digital twin: it answers HELLO with VER, ACKs/NAKs commands through
``softtwin.serial.protocol.CommandGate``, streams TOF/IMU/STA frames, and can be told to misbehave
(stay silent, inject garbage, skip sequence numbers, reboot in the middle of a command,
disappear). It also serves the legacy-firmware tests (:class:`FakeLegacyBoard`).
"""

from __future__ import annotations

import os
import select
import threading
import time
import tty
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from softtwin.serial import protocol as p


@dataclass
class Pty:
    """A pseudo-terminal pair in raw mode: the fake holds ``master``, the link opens ``path``."""

    master: int
    slave: int
    path: str

    @classmethod
    def open(cls) -> Pty:
        master, slave = os.openpty()
        tty.setraw(slave)
        os.set_blocking(master, False)
        return cls(master, slave, os.ttyname(slave))

    def close(self) -> None:
        for fd in (self.master, self.slave):
            try:
                os.close(fd)
            except OSError:
                pass


def point_symlink(link: Path, target: str) -> None:
    """Atomically (re-)point ``link`` at ``target``."""
    tmp = link.with_name(link.name + ".tmp")
    if tmp.is_symlink():
        tmp.unlink()
    os.symlink(target, tmp)
    os.replace(tmp, link)


class _PeerThread:
    """Read lines from the master side, call ``handle_line``; ``tick`` every few ms."""

    def __init__(self, pty: Pty) -> None:
        self.pty = pty
        self.asm = p.LineAssembler(max_line=4096)
        self.received: list[tuple[float, bytes]] = []
        self._stop = threading.Event()
        self._wlock = threading.Lock()
        self._thread = threading.Thread(target=self._loop, daemon=True, name="fake-peer")
        self.unplugged = False

    def start(self) -> _PeerThread:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive() and self._thread is not threading.current_thread():
            self._thread.join(2.0)

    def unplug(self) -> None:
        """The cable is pulled: stop, close both ends of the pty."""
        self.unplugged = True
        self.stop()
        self.pty.close()

    def write(self, data: bytes) -> None:
        if self.unplugged:
            return
        with self._wlock:
            try:
                os.write(self.pty.master, data)
            except (BlockingIOError, OSError):
                pass  # nobody reading: the bytes are lost, as on a real wire

    def lines(self, verb: str | None = None) -> list[bytes]:
        out = [line for _, line in list(self.received)]
        if verb is not None:
            out = [line for line in out if line.startswith(verb.encode() + b" ")]
        return out

    def tick(self, now: float) -> None:  # pragma: no cover - overridden
        pass

    def handle_line(self, line: bytes, now: float) -> None:  # pragma: no cover - overridden
        pass

    def _loop(self) -> None:
        while not self._stop.is_set():
            try:
                ready, _, _ = select.select([self.pty.master], [], [], 0.005)
            except (OSError, ValueError):
                return
            now = time.monotonic()
            if ready:
                try:
                    data = os.read(self.pty.master, 4096)
                except BlockingIOError:
                    data = b""
                except OSError:  # the host closed its end (EIO): wait for a reopen
                    data = b""
                    time.sleep(0.01)
                for line in self.asm.feed(data):
                    self.received.append((now, line))
                    self.handle_line(line, now)
            self.tick(now)


class FakeFirmware(_PeerThread):
    """Fake protocol-v1 firmware.

    Parameters
    ----------
    pty : Pty
    boot_delay_s : float [s] or None
        Send ``BOOT`` this long after start (None: never).
    rate_hz : float [Hz]
        STA and IMU rate; TOF every ``tof_every`` ticks.
    t0_ms : int
        Firmware clock at start (near 2**32 to test the unwrapping).
    proto : int
        Protocol version announced in VER.
    on_command : callable (Frame) -> str or None, optional
        Called for each valid host frame before the normal answer; return "IGNORE" to not
        answer, "REBOOT" to reboot instead of answering.
    """

    def __init__(
        self,
        pty: Pty,
        *,
        boot_delay_s: float | None = 0.05,
        rate_hz: float = 20.0,
        tof_every: int = 3,
        t0_ms: int = 5000,
        proto: int = 1,
        limits: p.RobotLimits | None = None,
        on_command: Callable[[p.Frame], str | None] | None = None,
    ) -> None:
        super().__init__(pty)
        self.limits = limits or p.RobotLimits()
        self.proto = proto
        self.rate_hz = rate_hz
        self.tof_every = tof_every
        self.t0_ms = t0_ms
        self.on_command = on_command
        self.silent = False
        self.seq_skip = 0  # add this to the next frame's seq (a gap), once
        self.started = time.monotonic()
        self.boot_at = None if boot_delay_s is None else self.started + boot_delay_s
        self.boot_sent: list[float] = []
        self.gate = p.CommandGate(self.limits)
        self.seq = 0
        self._next_tick = self.started
        self._ticks = 0

    # ------------------------------------------------------------------ helpers
    def t_ms(self, now: float) -> int:
        return (self.t0_ms + int((now - self.started) * 1000)) % p.T_MS_MOD

    def send(self, build: Callable[[int], bytes]) -> None:
        self.seq = (self.seq + self.seq_skip) % p.SEQ_MOD
        self.seq_skip = 0
        line = build(self.seq)
        self.seq = p.seq_next(self.seq)
        self.write(line)

    def reboot(self, cause: str = "EXT") -> None:
        """Reset: forget everything, seq from 0, send BOOT."""
        self.gate = p.CommandGate(self.limits)
        self.seq = 0
        self.boot_sent.append(time.monotonic())
        self.send(lambda s: p.BootFrame(s, "1.0.0", cause).encode())

    # ------------------------------------------------------------------ peer
    def tick(self, now: float) -> None:
        if self.boot_at is not None and now >= self.boot_at:
            self.boot_at = None
            self.boot_sent.append(now)
            self.send(lambda s: p.BootFrame(s, "1.0.0", "POWER").encode())
        if self.silent or now < self._next_tick:
            return
        self._next_tick = now + 1.0 / self.rate_hz
        self._ticks += 1
        t = self.t_ms(now)
        nact = self.limits.total_actuators
        self.send(
            lambda s: p.StaFrame(s, t, int(self.gate.latched), "-" * nact, (0,) * nact, self.gate.rx_bad).encode()
        )
        for m in range(1, self.limits.modules + 1):
            self.send(lambda s: p.ImuFrame(s, t, m, 150 * m, -75 * m, 3, 0).encode())
            if self._ticks % self.tof_every == 0:
                self.send(lambda s: p.TofFrame(s, max(0, t - 20) % p.T_MS_MOD, m, 40 + m, 0).encode())

    def handle_line(self, line: bytes, now: float) -> None:
        if self.silent:
            return
        try:
            frame = p.parse_line(line)
        except p.FrameError:
            self.gate.rx_bad += 1
            return
        if self.on_command is not None:
            action = self.on_command(frame)
            if action == "IGNORE":
                return
            if action == "REBOOT":
                self.reboot()
                return
        answer = self.gate.handle(frame)
        if answer.kind == "VER":
            lim = self.limits
            self.send(
                lambda s: p.VerFrame(
                    s,
                    frame.seq,
                    self.proto,
                    "1.0.0",
                    lim.modules,
                    lim.actuators,
                    lim.pulse_max_ms,
                    lim.fill_max_ms,
                    lim.watchdog_ms,
                ).encode()
            )
        elif answer.kind == "ACK":
            self.send(lambda s: p.AckFrame(s, frame.seq).encode())
        elif answer.kind == "NAK":
            self.send(lambda s: p.NakFrame(s, frame.seq, answer.reason).encode())


class FakeLegacyBoard(_PeerThread):
    """Fake original PETER firmware: ``f,<valve>,<ms>``, ``e,<valve>,<ms>``, ``M``.

    ``M`` is answered with one line of comma-separated Euler angles in degrees, ``yaw,roll,
    pitch`` per module (``per_line=False``) or one such line per module (``per_line=True``).
    """

    def __init__(self, pty: Pty, modules: int = 2, per_line: bool = False) -> None:
        super().__init__(pty)
        self.modules = modules
        self.per_line = per_line
        self.silent = False
        self.angles = [(10.0 * m, 1.5 * m, -2.25 * m) for m in range(1, modules + 1)]

    def handle_line(self, line: bytes, now: float) -> None:
        if self.silent:
            return
        text = line.strip().decode("ascii", "replace")
        if text == "M":
            rows = [",".join(f"{a:.2f}" for a in ang) for ang in self.angles]
            if self.per_line:
                self.write(b"".join(r.encode() + b"\r\n" for r in rows))
            else:
                self.write(",".join(rows).encode() + b"\r\n")
