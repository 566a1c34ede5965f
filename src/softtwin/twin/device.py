"""An in-process robot on virtual time, with the host API of :class:`softtwin.link.SerialLink`.

:class:`VirtualDevice` pairs a :class:`~softtwin.twin.robot.SimulatedRobot` with a
:class:`~softtwin.twin.firmware.FirmwareEmulator` on a
:class:`~softtwin.twin.clock.VirtualClock`, and talks to it the way ``SerialLink`` talks to a
board: it sends real encoded protocol lines (``HELLO``, ``HB`` every heartbeat period,
``INF``/``VNT``/...), so every firmware rule applies (sequence window, limits, watchdog,
latched faults), and it parses what the firmware sends with :mod:`softtwin.protocol` into the
same typed samples, in SI (:class:`softtwin.link.TofSample`, :class:`~softtwin.link.ImuSample`,
:class:`~softtwin.link.StatusSample`), delivered to a callback and to a bounded queue.

Time passes only when the device is driven: :meth:`VirtualDevice.advance` (or
``clock.sleep(dt)``: the device installs itself as the clock's driver), and while a command
waits for its answer (as ``SerialLink``'s commands take real time, these take virtual time:
the answer's transmission at 115200 baud, about a millisecond). A 60 s session runs in a few
seconds and is exactly reproducible for a seed.

Differences from ``SerialLink`` (duck typing, no common base class):

- single-threaded: callbacks run inside :meth:`~VirtualDevice.advance` and the command calls;
- ``host_t_s`` of the samples and ``latency_s`` of the results are virtual time;
- no unplugging (use the pseudo-terminal twin, :mod:`softtwin.twin.pty`, for that); a board
  reset (:meth:`VirtualDevice.reset_board`) is recovered like ``SerialLink`` does: pending
  commands fail with ``"link lost"``, then a fresh handshake;
- extra: :meth:`~VirtualDevice.advance`, :attr:`~VirtualDevice.sim`,
  :attr:`~VirtualDevice.firmware`, :attr:`~VirtualDevice.faults` (frame drop, corruption,
  delay on either direction).
"""

from __future__ import annotations

import heapq
import math
from typing import Callable

import numpy as np

from .. import protocol as p
from ..link import (CLOSED, DeviceCommands, CONNECTING, LOST, READY, REASON_CLOSED, REASON_LINK_LOST,
                    REASON_NOT_READY, REASON_TIMEOUT, CommandResult, ImuSample, LinkCounters,
                    LinkError, LinkInfo, Sample, StatusSample, TelemetryQueue, TimeUnwrapper,
                    TofSample)
from ..robot import Robot
from .clock import VirtualClock
from .firmware import FirmwareEmulator
from .robot import SimulatedRobot

__all__ = ["VirtualDevice", "LineFaults"]


class LineFaults:
    """Frame faults of one direction of a serial line: drop, corrupt (flip a bit), delay.

    Parameters
    ----------
    seed : int
        Seeds the random choices (reproducible faults).

    Attributes
    ----------
    drop : float
        Probability that a line is lost.
    corrupt : float
        Probability that one bit of a line (not its LF) is flipped.
    delay_s : float [s]
        Every line arrives this much later (order kept).
    dropped, corrupted, delayed : int
        Counters.
    """

    def __init__(self, seed: int = 0) -> None:
        self.rng = np.random.default_rng(seed)
        self.drop = 0.0
        self.corrupt = 0.0
        self.delay_s = 0.0
        self.dropped = self.corrupted = self.delayed = 0

    def configure(self, drop: float | None = None, corrupt: float | None = None,
                  delay_s: float | None = None) -> None:
        """Change any of ``drop``, ``corrupt`` (probabilities 0..1) and ``delay_s`` [s]."""
        for name, v, hi in (("drop", drop, 1.0), ("corrupt", corrupt, 1.0),
                            ("delay_s", delay_s, math.inf)):
            if v is None:
                continue
            if not (isinstance(v, (int, float)) and math.isfinite(v) and 0.0 <= v <= hi):
                raise ValueError(f"LineFaults.{name} = {v!r} must be within 0..{hi:g}")
            setattr(self, name, float(v))

    @property
    def active(self) -> bool:
        return self.drop > 0 or self.corrupt > 0 or self.delay_s > 0

    def apply(self, line: bytes, now_s: float) -> tuple[float, bytes] | None:
        """What becomes of ``line`` sent at ``now_s``: (arrival time [s], bytes) or None."""
        if self.drop > 0 and self.rng.random() < self.drop:
            self.dropped += 1
            return None
        if self.corrupt > 0 and self.rng.random() < self.corrupt and len(line) > 1:
            body = len(line) - 1 if line.endswith(b"\n") else len(line)
            i = int(self.rng.integers(0, body))
            bit = 1 << int(self.rng.integers(0, 7))  # stay 7-bit: a flipped bit, not a new LF
            b = bytearray(line)
            b[i] ^= bit
            if b[i] == 0x0A:  # never create a line break: flip another bit instead
                b[i] ^= bit ^ 0x01
            line = bytes(b)
            self.corrupted += 1
        if self.delay_s > 0:
            self.delayed += 1
        return now_s + self.delay_s, line


class _Pending:
    __slots__ = ("verb", "sent_t", "result")

    def __init__(self, verb: str, sent_t: float) -> None:
        self.verb = verb
        self.sent_t = sent_t
        self.result: CommandResult | None = None


class VirtualDevice(DeviceCommands):
    """A simulated robot + its firmware on virtual time, used like a ``SerialLink``.

    Parameters
    ----------
    robot : softtwin.robot.Robot
    seed : int
        Seeds the simulated robot (sensor noise, timing) and the line faults.
    clock : VirtualClock, optional
        Default: a new one at t = 0. The device becomes its driver.
    sim : SimulatedRobot, optional
        Default ``SimulatedRobot(robot, seed, t0_s=clock.now())``.
    firmware_args : dict, optional
        Extra keyword arguments of :class:`~softtwin.twin.firmware.FirmwareEmulator`
        (``baud``, ``pulse_max_ms``, ...).
    command_timeout_s, heartbeat_period_s, handshake_timeout_s, boot_timeout_s : float [s]
        As for ``SerialLink`` (virtual seconds).
    queue_size : int
    on_telemetry : callable (Sample) -> None, optional
    on_state : callable (str) -> None, optional

    Attributes
    ----------
    clock, sim, firmware
    telemetry : softtwin.link.TelemetryQueue
    faults : dict {"tx": LineFaults, "rx": LineFaults}
        ``tx`` = host -> firmware, ``rx`` = firmware -> host.
    last_status : softtwin.link.StatusSample or None

    Examples
    --------
    >>> dev = VirtualDevice(robot, seed=0)              # doctest: +SKIP
    >>> dev.open(); dev.inflate(1, 0, 0.5).ok           # doctest: +SKIP
    True
    >>> dev.advance(1.0); dev.sim.lengths()             # doctest: +SKIP
    """

    port_url = "virtual"

    def __init__(self, robot: Robot, seed: int = 0, clock: VirtualClock | None = None, *,
                 sim: SimulatedRobot | None = None, firmware_args: dict | None = None,
                 command_timeout_s: float = 0.5, heartbeat_period_s: float = 0.1,
                 handshake_timeout_s: float = 0.5, boot_timeout_s: float = 2.0,
                 queue_size: int = 1024, on_telemetry: Callable[[Sample], None] | None = None,
                 on_state: Callable[[str], None] | None = None) -> None:
        self.clock = clock if clock is not None else VirtualClock()
        if not getattr(self.clock, "virtual", False):
            raise ValueError("VirtualDevice needs a VirtualClock (use SerialLink in real time)")
        self.robot = robot
        self.seed = int(seed)
        self.sim = sim if sim is not None else SimulatedRobot(robot, seed, t0_s=self.clock.now())
        self.firmware = FirmwareEmulator(robot, self.sim, self.clock, **(firmware_args or {}))
        self.command_timeout_s = command_timeout_s
        self.heartbeat_period_s = heartbeat_period_s
        self.handshake_timeout_s = handshake_timeout_s
        self.boot_timeout_s = boot_timeout_s
        self.telemetry = TelemetryQueue(queue_size)
        self._on_telemetry = on_telemetry
        self._on_state = on_state
        self.faults = {"tx": LineFaults(seed * 2 + 1), "rx": LineFaults(seed * 2 + 2)}
        self._counters = LinkCounters()
        self._state = CONNECTING
        self._closed = False
        self._opened = False
        self._info: LinkInfo | None = None
        self._reset_cause: str | None = None
        self._seq = 0
        self._pending: dict[int, _Pending] = {}
        self._asm = p.LineAssembler(max_line=4096)  # the host reads generously, then checks
        self._gaps = p.SeqGapCounter()
        self._unwrap = TimeUnwrapper()
        self._hello_ref: int | None = None
        self._deadline = math.inf  # of the current connection phase (BOOT wait, VER wait)
        self._boot_seen = False  # a BOOT arrived since the last handshake
        self._next_hb = math.inf
        self._tx_heap: list = []  # (arrival_s, n, bytes) of delayed host lines
        self._rx_heap: list = []  # (arrival_s, n, bytes) of delayed firmware lines
        self._n = 0
        self.last_status: StatusSample | None = None
        self.last_error = ""
        self.clock.driver = self.advance_to

    # ------------------------------------------------------------------ state
    @property
    def state(self) -> str:
        """``connecting``, ``ready``, ``lost`` or ``closed``."""
        return self._state

    @property
    def info(self) -> LinkInfo | None:
        """What the last handshake said (None before the first one)."""
        return self._info

    @property
    def counters(self) -> LinkCounters:
        """A snapshot of the counters."""
        c = self._counters.copy()
        c.telemetry_dropped = self.telemetry.dropped
        return c

    def _set_state(self, state: str) -> None:
        if self._state == state or (self._state == CLOSED and state != CLOSED):
            return
        self._state = state
        if self._on_state is not None:
            try:
                self._on_state(state)
            except Exception:
                self._counters.callback_errors += 1

    # ------------------------------------------------------------------ life cycle
    def open(self, wait_s: float | None = None) -> bool:
        """Wait for the board's ``BOOT``, handshake; True when ready (virtual time passes).

        Raises
        ------
        LinkError
            When the device was closed or the firmware is incompatible.
        """
        if self._closed:
            raise LinkError("virtual: the device is closed")
        self._opened = True
        if self._state == READY:
            return True
        if wait_s is None:
            wait_s = self.boot_timeout_s + self.handshake_timeout_s * 3 + 1
        self._connect()
        self.advance_to(self.clock.now() + wait_s, until=lambda: self._state == READY)
        return self._state == READY

    def _connect(self) -> None:
        """Like SerialLink: listen for the board's BOOT (up to boot_timeout_s), then HELLO."""
        self._set_state(CONNECTING)
        if self._boot_seen:
            self._send_hello()
        else:
            self._hello_ref = None
            self._deadline = self.clock.now() + self.boot_timeout_s

    def _send_hello(self) -> None:
        self._boot_seen = False
        self._hello_ref = self._alloc_seq()
        self._deadline = self.clock.now() + self.handshake_timeout_s
        self._send(p.HelloFrame(self._hello_ref).encode())

    def close(self, timeout_s: float = 1.0) -> None:
        """Send ``CLOSE`` (best effort), stop heartbeats. Idempotent."""
        if self._closed:
            return
        if self._state == READY:
            self._command(lambda s: p.CloseFrame(s).encode(), "CLOSE", 0.2)
        self._closed = True
        self._next_hb = math.inf
        self._fail_pending(REASON_CLOSED, "the device was closed")
        if self.clock.driver == self.advance_to:
            self.clock.driver = None
        self._set_state(CLOSED)

    def __enter__(self) -> "VirtualDevice":
        if not self.open():
            self.close()
            raise LinkError(self.last_error or "virtual: no handshake")
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def wait_state(self, state: str, timeout_s: float) -> bool:
        """Run until the device is in ``state`` (True) or ``timeout_s`` [s] passed (False)."""
        self.advance_to(self.clock.now() + timeout_s, until=lambda: self._state == state)
        return self._state == state

    def get_telemetry(self, timeout_s: float | None = 0.0) -> Sample | None:
        """Oldest queued sample, running up to ``timeout_s`` [s] for one; None if none came."""
        if not len(self.telemetry) and timeout_s:
            horizon = 3600.0 if timeout_s is None else timeout_s
            self.advance_to(self.clock.now() + horizon, until=lambda: len(self.telemetry) > 0)
        return self.telemetry.get(0.0)

    # ------------------------------------------------------------------ commands
    def _command(self, build, verb: str, timeout_s: float | None) -> CommandResult:
        timeout_s = self.command_timeout_s if timeout_s is None else timeout_s
        if self._closed:
            return CommandResult(False, REASON_CLOSED, detail="the device is closed")
        if self._state != READY:
            return CommandResult(False, REASON_NOT_READY, detail=f"device is {self._state}")
        seq = self._alloc_seq()
        pend = _Pending(verb, self.clock.now())
        self._pending[seq] = pend
        self._send(build(seq))
        self.advance_to(self.clock.now() + timeout_s, until=lambda: pend.result is not None)
        if pend.result is None:
            self._pending.pop(seq, None)
            self._counters.timeouts += 1
            pend.result = CommandResult(False, REASON_TIMEOUT, self.clock.now() - pend.sent_t,
                                        seq, f"no answer to {verb} {seq} in {timeout_s:g} s")
        return pend.result

    def _alloc_seq(self) -> int:
        seq = self._seq
        self._seq = p.seq_next(seq)
        return seq

    def _send(self, line: bytes) -> None:
        now = self.clock.now()
        f = self.faults["tx"]
        if f.active:
            out = f.apply(line, now)
            if out is None:
                return
            t, line = out
            if t > now:
                self._n += 1
                heapq.heappush(self._tx_heap, (t, self._n, line))
                return
        self.firmware.feed(line)

    # ------------------------------------------------------------------ fault switches
    def reset_board(self, cause: str = "EXT") -> None:
        """Reset the board now (it sends ``BOOT``; its state is lost; the device recovers)."""
        self.firmware.boot(cause)

    def set_line_faults(self, direction: str = "rx", **kw) -> None:
        """Configure frame faults: ``direction`` ``"rx"`` (firmware -> host), ``"tx"``
        (host -> firmware) or ``"both"``; keywords ``drop``, ``corrupt``, ``delay_s``."""
        dirs = ("tx", "rx") if direction == "both" else (direction,)
        for d in dirs:
            if d not in self.faults:
                raise ValueError(f"direction {direction!r} is not 'rx', 'tx' or 'both'")
            self.faults[d].configure(**kw)

    # ------------------------------------------------------------------ running
    def advance(self, dt_s: float) -> None:
        """Run robot, firmware and host for ``dt_s`` [s] of virtual time."""
        if not (isinstance(dt_s, (int, float)) and math.isfinite(dt_s) and dt_s >= 0):
            raise ValueError(f"advance: dt_s {dt_s!r} must be a finite number >= 0 [s]")
        self.advance_to(self.clock.now() + dt_s)

    def advance_to(self, t_end_s: float, until: Callable[[], bool] | None = None) -> None:
        """Run up to clock time ``t_end_s`` [s] (or until ``until()`` is true), event by event."""
        clock, fw = self.clock, self.firmware
        end_ns = int(round(t_end_s * 1e9))
        same = 0
        while True:
            now_ns = clock.now_ns()
            t_ns = min(fw.next_event_ns(), end_ns)
            for t in (self._next_hb, self._tx_heap[0][0] if self._tx_heap else math.inf,
                      self._rx_heap[0][0] if self._rx_heap else math.inf):
                if t < math.inf:
                    t_ns = min(t_ns, int(math.ceil(t * 1e9)))
            if self._state == CONNECTING and self._opened:
                t_ns = min(t_ns, int(math.ceil(self._deadline * 1e9)))
            if t_ns > now_ns:
                clock.advance_to_ns(t_ns)
                same = 0
            else:
                same += 1
                if same > 8:  # nothing moves at this instant: let a microsecond pass
                    clock.advance_ns(1000)
                    same = 0
            self._host_io()
            fw.tick()
            self._pump()
            if until is not None and until():
                return
            if clock.now_ns() >= end_ns:
                return

    def _host_io(self) -> None:
        """Heartbeat, handshake retries and delayed host lines due now."""
        now = self.clock.now()
        while self._tx_heap and self._tx_heap[0][0] <= now:
            self.firmware.feed(heapq.heappop(self._tx_heap)[2])
        if self._state == READY and now >= self._next_hb:
            self._send(p.HbFrame(self._alloc_seq()).encode())
            self._counters.heartbeats += 1
            self._next_hb += self.heartbeat_period_s
            if self._next_hb <= now:
                self._next_hb = now + self.heartbeat_period_s
        if self._state == CONNECTING and self._opened and now >= self._deadline:
            self._send_hello()  # no BOOT, or no VER in time: (again) HELLO

    def _pump(self) -> None:
        """Read what the firmware sent, dispatch it."""
        data = self.firmware.take_output()
        now = self.clock.now()
        lines = self._asm.feed(data) if data else []
        f = self.faults["rx"]
        ready_lines = []
        if f.active:
            for line in lines:
                out = f.apply(line, now)
                if out is None:
                    continue
                t, line = out
                self._n += 1
                heapq.heappush(self._rx_heap, (t, self._n, line))
        else:
            ready_lines = lines
        while self._rx_heap and self._rx_heap[0][0] <= now:
            ready_lines.append(heapq.heappop(self._rx_heap)[2])
        for line in ready_lines:
            self._line(line, now)

    def _line(self, line: bytes, now: float) -> None:
        c = self._counters
        try:
            frame = p.parse_line(line)
        except p.FrameError:
            c.frames_corrupt += 1
            return
        try:
            typed = p.decode_firmware(frame)
        except p.FrameError:
            c.frames_invalid += 1
            return
        if isinstance(typed, p.BootFrame):
            self._gaps.reset()
            self._unwrap.reset()
        c.frames_dropped += self._gaps.observe(frame.seq)
        c.frames_ok += 1
        if isinstance(typed, p.BootFrame):
            self._reset_cause = typed.reset_cause
            self._boot_seen = True
            if self._state == READY:  # the board reset under us: recover like SerialLink
                self._lose(f"board reset ({typed.reset_cause})")
                self._set_state(LOST)
                self._connect()
            elif self._state == CONNECTING and self._opened:
                self._send_hello()  # booted (again) while we were connecting: handshake now
            return
        if isinstance(typed, p.VerFrame):
            if self._state == CONNECTING and typed.ref == self._hello_ref:
                self._accept_ver(typed)
            return
        if isinstance(typed, (p.AckFrame, p.NakFrame)):
            pend = self._pending.pop(typed.ref, None)
            if pend is None:
                c.late_replies += 1
                return
            ok = isinstance(typed, p.AckFrame)
            if ok:
                c.acks += 1
            else:
                c.naks += 1
            reason = "" if ok else typed.reason
            pend.result = CommandResult(ok, reason, now - pend.sent_t, typed.ref,
                                        "" if ok else f"{pend.verb} {typed.ref} refused: {reason}",
                                        confirmed=True)
            return
        if isinstance(typed, p.TofFrame):
            s: Sample = TofSample(typed.module, typed.distance_m, typed.status,
                                  self._unwrap.unwrap_s(typed.t_ms), now, typed.seq)
        elif isinstance(typed, p.ImuFrame):
            s = ImuSample(typed.module, typed.roll_rad, typed.pitch_rad, typed.calib,
                          typed.status, self._unwrap.unwrap_s(typed.t_ms), now, typed.seq)
        else:
            s = StatusSample(typed.fault_flags, typed.valves, typed.fills_s, typed.rx_bad,
                             self._unwrap.unwrap_s(typed.t_ms), now, typed.seq)
            self.last_status = s
        self.telemetry.put(s)
        if self._on_telemetry is not None:
            try:
                self._on_telemetry(s)
            except Exception:
                c.callback_errors += 1

    def _accept_ver(self, ver: p.VerFrame) -> None:
        if ver.proto != p.PROTOCOL_VERSION:
            self.last_error = (f"firmware {ver.fw_version} speaks protocol {ver.proto}, "
                               f"this host speaks {p.PROTOCOL_VERSION}")
            self._closed = True
            self._set_state(LOST)
            raise LinkError(self.last_error)
        first = self._info is None
        self._info = LinkInfo(self.port_url, ver.proto, ver.fw_version, ver.modules,
                              ver.actuators, ver.pulse_max_s, ver.fill_max_s, ver.watchdog_s,
                              self._reset_cause, ver.limits)
        if not first:
            self._counters.reconnects += 1
        self._hello_ref = None
        self._next_hb = self.clock.now() + self.heartbeat_period_s
        self._set_state(READY)

    def _lose(self, reason: str) -> None:
        self.last_error = reason
        self._fail_pending(REASON_LINK_LOST, reason)

    def _fail_pending(self, reason: str, detail: str) -> None:
        now = self.clock.now()
        pending, self._pending = self._pending, {}
        if reason == REASON_LINK_LOST:
            self._counters.lost_commands += len(pending)
        for seq, pend in pending.items():
            pend.result = CommandResult(False, reason, now - pend.sent_t, seq, detail)
