"""The host side of serial protocol v1, sans I/O: :class:`HostSession`.

A session holds every rule of the host side and nothing else: no port, no thread, no clock.
Its driver feeds it what the line delivered and the time, and writes what it returns:

- :meth:`HostSession.receive_bytes` ``(data, now_s)`` -> events: samples in SI, command
  results, ``BOOT`` seen, ready after ``VER``, lost;
- :meth:`HostSession.command` ``(verb, args, now_s)`` -> the bytes to write and a
  :class:`PendingCommand` (a command the robot's limits refuse is answered at once, unsent);
- :meth:`HostSession.tick` ``(now_s)`` -> heartbeats due (queued), command time-outs,
  handshake time-outs and retries, silence;
- :meth:`HostSession.data_to_send` -> bytes queued by the calls above (``HELLO``, ``HB``).

The rules, once: after :meth:`~HostSession.connect` nothing is sent until ``BOOT`` arrives or
``boot_timeout_s`` passes (opening an Arduino's port resets it); then ``HELLO``, up to
``handshake_attempts`` times ``handshake_timeout_s``; ``VER`` must answer that ``HELLO``,
speak :data:`softtwin.serial.protocol.PROTOCOL_VERSION` and announce a watchdog of at least two
heartbeat periods, else the session is lost for good (``fatal``); ready, it queues ``HB``
every ``heartbeat_period_s`` and declares the link lost after ``silence_timeout_s`` (at least 3
telemetry periods) without a valid frame. A ``BOOT`` while ready fails every pending command
with ``"link lost"`` and handshakes again; a command sent before a loss is **never** sent
again. Sequence numbers of host frames increase by one per frame, wrapping at 65536.

The drivers: :class:`softtwin.serial.link.SerialLink` (pyserial, threads, ``time.monotonic``) and
:class:`softtwin.twin.device.VirtualDevice` (the twin's firmware on a virtual clock).

Examples
--------
>>> from softtwin.serial import protocol as p
>>> s = HostSession("demo")
>>> s.connect(0.0)                     # nothing is sent while the board may be booting
[]
>>> [type(e).__name__ for e in s.receive_bytes(p.BootFrame(0, "1.0", "POWER").encode(), 0.1)]
['BootSeen']
>>> s.data_to_send()
b'HELLO 0*2C5A\\n'
>>> ver = p.VerFrame(1, 0, 1, "1.0", 2, (3, 3), 2000, 6000, 300).encode()
>>> [type(e).__name__ for e in s.receive_bytes(ver, 0.11)], s.state
(['Ready'], 'ready')
>>> data, cmd = s.command("INF", (1, 0, 0.5), now_s=0.2)
>>> data, cmd.seq
(b'INF 1 1 0 500*EB81\\n', 1)
"""

from __future__ import annotations

import math

from softtwin.serial import protocol as p
from softtwin.serial.events import (
    CLOSED,
    CONNECTING,
    LOST,
    READY,
    REASON_CLOSED,
    REASON_LINK_LOST,
    REASON_NOT_READY,
    REASON_TIMEOUT,
    BootSeen,
    Closed,
    CommandDone,
    CommandResult,
    Connecting,
    Event,
    ImuSample,
    LinkCounters,
    LinkInfo,
    Lost,
    Ready,
    StatusSample,
    TofSample,
)

__all__ = ["HostSession", "PendingCommand", "TimeUnwrapper", "COMMAND_VERBS"]

#: Verbs :meth:`HostSession.command` sends (HELLO and HB belong to the session itself).
COMMAND_VERBS = ("INF", "VNT", "CLOSE", "ESTOP", "RESET", "RATE")
_NO_ARGS = {"CLOSE": p.CloseFrame, "ESTOP": p.EstopFrame, "RESET": p.ResetFrame}
_PULSES = {"INF": p.InfFrame, "VNT": p.VntFrame}

# phases of CONNECTING
_IDLE = "idle"  # not connecting (before connect(), or ready / lost / closed)
_BOOT_WAIT = "boot"  # listening, sending nothing, until BOOT or the boot time-out
_HELLO = "hello"  # HELLO sent, waiting for its VER
#: Times closer than this are the same instant [s] (sums of float periods: 0.1 + 0.1 + 0.1).
_EPS_S = 1e-9


class TimeUnwrapper:
    """Unwrap the firmware's u32 millisecond clock into seconds.

    Samples of different sensors may arrive slightly out of order (``t_ms`` is the sample time,
    not the send time): a step backwards of less than half the range is taken as reordering,
    not as a wrap.
    """

    def __init__(self) -> None:
        self._last_raw: int | None = None
        self._last_ms = 0

    def reset(self) -> None:
        """Forget the clock (the firmware rebooted)."""
        self._last_raw = None

    def unwrap_s(self, t_ms: int) -> float:
        """Unwrapped time [s] of a raw firmware time.

        Parameters
        ----------
        t_ms : int [ms]
            the wire's ``t_ms``, 0..2**32-1.
        """
        if self._last_raw is None:
            self._last_raw, self._last_ms = t_ms, t_ms
            return t_ms / 1000.0
        d = (t_ms - self._last_raw) % p.T_MS_MOD
        if d < p.T_MS_MOD // 2:
            self._last_raw = t_ms
            self._last_ms += d
            return self._last_ms / 1000.0
        return (self._last_ms - (p.T_MS_MOD - d)) / 1000.0


class PendingCommand:
    """Handle of one command given to :meth:`HostSession.command`.

    Parameters
    ----------
    verb : str
        The command (``INF``, ``VNT``, ``CLOSE``, ``ESTOP``, ``RESET``, ``RATE``); kept as the
        attribute ``verb``.
    args : tuple
        Wire arguments: ``(module, actuator, ms)`` for INF/VNT, ``(hz,)`` for RATE, ``()``;
        kept as the attribute ``args``.

    Attributes
    ----------
    seq : int or None
        Seq of the frame sent; None when it was refused locally (nothing sent).
    sent_s, deadline_s : float [s]
        Session time of sending, and when it times out (``inf`` when not sent).
    result : CommandResult or None
        None while the answer is awaited.
    """

    __slots__ = ("verb", "args", "seq", "sent_s", "deadline_s", "result")

    def __init__(self, verb: str, args: tuple = ()) -> None:
        self.verb = verb
        self.args = args
        self.seq: int | None = None
        self.sent_s = math.nan
        self.deadline_s = math.inf
        self.result: CommandResult | None = None

    @property
    def done(self) -> bool:
        """True once :attr:`result` is set."""
        return self.result is not None

    def __repr__(self) -> str:
        return f"PendingCommand({self.verb} {self.args}, seq={self.seq}, result={self.result})"


def _positive(name: str, v: object) -> float:
    if isinstance(v, bool) or not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
        raise ValueError(f"HostSession: {name} = {v!r} must be a finite number >= 0 [s]")
    return float(v)


class HostSession:
    """The host side of one serial session, sans I/O (see the module docstring).

    Parameters
    ----------
    port : str
        Name of the line, for :attr:`LinkInfo.port` and messages.
    boot_timeout_s : float [s]
        After :meth:`connect`, wait this long for ``BOOT`` before the handshake.
    handshake_timeout_s : float [s]
        Wait for ``VER`` after each ``HELLO``.
    handshake_attempts : int
        HELLOs per connection before the session is lost.
    command_timeout_s : float [s]
        Default wait for a command's ACK/NAK.
    heartbeat_period_s : float [s]
        ``HB`` period; the firmware's watchdog must be at least twice as long.
    silence_timeout_s : float [s]
        No valid frame for this long while ready -> lost (at least 3 telemetry periods).

    Attributes
    ----------
    state : str
        ``connecting``, ``ready``, ``lost`` or ``closed``.
    info : LinkInfo or None
        From the last accepted ``VER``.
    counters : LinkCounters
        Live counters (``telemetry_dropped``, ``callback_errors`` are the driver's).
    last_status : StatusSample or None
    last_error : str
        Reason of the last loss.
    fatal : bool
        True after an incompatible firmware: :meth:`connect` does nothing any more.
    rate_hz : int [Hz]
        The firmware's telemetry rate as far as the host knows (RATE acknowledged, BOOT).
    assembler : softtwin.serial.protocol.LineAssembler
        Cuts the received bytes into lines (at most ``MAX_LINE`` bytes are buffered).
    """

    def __init__(
        self,
        port: str = "",
        *,
        boot_timeout_s: float = 2.0,
        handshake_timeout_s: float = 0.5,
        handshake_attempts: int = 3,
        command_timeout_s: float = 0.5,
        heartbeat_period_s: float = 0.1,
        silence_timeout_s: float = 1.0,
    ) -> None:
        self.boot_timeout_s = _positive("boot_timeout_s", boot_timeout_s)
        self.handshake_timeout_s = _positive("handshake_timeout_s", handshake_timeout_s)
        self.command_timeout_s = _positive("command_timeout_s", command_timeout_s)
        self.heartbeat_period_s = _positive("heartbeat_period_s", heartbeat_period_s)
        self.silence_timeout_s = _positive("silence_timeout_s", silence_timeout_s)
        if isinstance(handshake_attempts, bool) or not isinstance(handshake_attempts, int) or handshake_attempts < 1:
            raise ValueError(f"HostSession: handshake_attempts {handshake_attempts!r} must be an int >= 1")
        self.handshake_attempts = handshake_attempts
        self.port = port
        self.state = CONNECTING
        self.info: LinkInfo | None = None
        self.counters = LinkCounters()
        self.last_status: StatusSample | None = None
        self.last_error = ""
        self.fatal = False
        self.rate_hz = p.DEFAULT_RATE_HZ
        self.assembler = p.LineAssembler()
        self._gaps = p.SeqGapCounter()
        self._clock = TimeUnwrapper()
        self._out = bytearray()
        self._seq = 0
        self._pending: dict[int, PendingCommand] = {}
        self._phase = _IDLE
        self._deadline = math.inf  # of the phase: end of the BOOT wait, or of the VER wait
        self._attempts = 0
        self._hello_ref: int | None = None
        self._boot_seen = False  # a BOOT arrived since the last HELLO
        self._reset_cause: str | None = None
        self._ever_ready = False
        self._next_hb = math.inf
        self._last_rx = -math.inf

    # ------------------------------------------------------------------ driver's calls
    def connect(self, now_s: float, fresh: bool = True) -> list[Event]:
        """Start a connection: wait for ``BOOT`` (nothing sent), or ``HELLO`` at once when
        a ``BOOT`` is already known.

        Parameters
        ----------
        now_s : float [s]
        fresh : bool
            A newly opened line: forget partial lines, sequence and clock history, and any
            ``BOOT`` seen before.

        Returns
        -------
        list of Event
            ``[Connecting]`` when the state changed; nothing when ready, closed or fatal.
        """
        if self.state in (READY, CLOSED) or self.fatal or self._phase != _IDLE:
            return []
        if fresh:
            self.assembler.reset()
            self._gaps.reset()
            self._clock.reset()
            self._boot_seen = False
            self._reset_cause = None
        events = self._enter(Connecting(self._boot_seen))
        self._attempts = 0
        if self._boot_seen:
            self._hello(now_s)
        else:
            self._phase, self._deadline = _BOOT_WAIT, now_s + self.boot_timeout_s
        return events

    def receive_bytes(self, data: bytes, now_s: float) -> list[Event]:
        """Bytes from the firmware arrived at ``now_s``: decode, apply, report.

        Lines that fail framing count as ``frames_corrupt``, frames that are no valid firmware
        frame as ``frames_invalid``; neither changes anything else.

        Parameters
        ----------
        data : bytes
            what was read, any cut (partial lines are kept for the next call).
        now_s : float [s]
            session time of arrival.

        Returns
        -------
        list of Event
            In order of arrival.
        """
        asm, c = self.assembler, self.counters
        before = asm.oversized
        lines = asm.feed(data)
        c.frames_corrupt += asm.oversized - before
        events: list[Event] = []
        for line in lines:
            try:
                frame = p.parse_line(line)
            except p.FrameError:
                c.frames_corrupt += 1
                continue
            try:
                typed = p.decode_firmware(frame)
            except p.FrameError:
                c.frames_invalid += 1
                continue
            if isinstance(typed, p.BootFrame):
                self._gaps.reset()
                self._clock.reset()
            c.frames_dropped += self._gaps.observe(frame.seq)
            c.frames_ok += 1
            self._last_rx = now_s
            self._frame(typed, now_s, events)
        return events

    def tick(self, now_s: float) -> list[Event]:
        """Let time pass to ``now_s``: time-outs, handshake retries, silence, heartbeats.

        Heartbeats (and HELLO retries) are queued: take them with :meth:`data_to_send`.

        Parameters
        ----------
        now_s : float [s]
            session time.
        """
        events: list[Event] = []
        if self.state == CLOSED:
            return events
        due = now_s + _EPS_S
        for seq in [s for s, c in self._pending.items() if due >= c.deadline_s]:
            cmd = self._pending.pop(seq)
            self.counters.timeouts += 1
            self._finish(
                cmd,
                CommandResult(
                    False,
                    REASON_TIMEOUT,
                    now_s - cmd.sent_s,
                    seq,
                    f"no answer to {cmd.verb} {seq} in {cmd.deadline_s - cmd.sent_s:g} s",
                ),
                events,
            )
        if self._phase == _BOOT_WAIT and due >= self._deadline:
            self._hello(now_s)  # no BOOT: the board was up already
        elif self._phase == _HELLO and due >= self._deadline:
            if self._attempts < self.handshake_attempts:
                self._hello(now_s)
            else:
                self._lose(f"no VER answer to {self.handshake_attempts} HELLO", now_s, events)
        elif self.state == READY:
            quiet = now_s - self._last_rx
            if quiet > self._silence_s():
                self._lose(f"silence: no valid frame for {quiet:.2f} s", now_s, events)
            elif due >= self._next_hb:
                self._queue(p.HbFrame(self._alloc_seq()).encode())
                self.counters.heartbeats += 1
                self._next_hb += self.heartbeat_period_s
                if self._next_hb <= now_s:  # fell behind (suspended, loaded): do not burst
                    self._next_hb = now_s + self.heartbeat_period_s
        return events

    def command(
        self, verb: str, args: tuple = (), now_s: float = 0.0, timeout_s: float | None = None
    ) -> tuple[bytes, PendingCommand]:
        """Send one command, or refuse it locally.

        Parameters
        ----------
        verb : str
            One of :data:`COMMAND_VERBS`.
        args : tuple
            ``(module, actuator, duration_s)`` for INF/VNT (module 1-based, actuator 0-based,
            duration [s] rounded to the ms), ``(hz,)`` for RATE [Hz], ``()`` otherwise.
        now_s : float [s]
        timeout_s : float [s], optional
            Wait for the answer (default ``command_timeout_s``).

        Returns
        -------
        data : bytes
            Everything to write now, in order (the command's frame last); ``b""`` when refused.
        command : PendingCommand
            ``result`` already set when refused (``closed``, ``not ready``, ``RANGE``: a pulse
            outside the handshake's limits or a rate outside 1..100 Hz), else set later by a
            :class:`CommandDone` event.

        Raises
        ------
        TypeError, ValueError
            Arguments of the wrong type or count, a non-finite duration, an unknown verb.
        """
        cmd = PendingCommand(verb, self._wire_args(verb, args))
        why = self._refusal(cmd)
        if why is not None:
            cmd.result = why
            return b"", cmd
        timeout_s = self.command_timeout_s if timeout_s is None else timeout_s
        seq = cmd.seq = self._alloc_seq()
        if verb in _PULSES:
            line = _PULSES[verb](seq, *cmd.args).encode()
        elif verb == "RATE":
            line = p.RateFrame(seq, *cmd.args).encode()
        else:
            line = _NO_ARGS[verb](seq).encode()
        cmd.sent_s, cmd.deadline_s = now_s, now_s + timeout_s
        self._pending[seq] = cmd
        self._queue(line)
        return self.data_to_send(), cmd

    def data_to_send(self) -> bytes:
        """The bytes queued for the firmware, in sequence order; the queue is left empty."""
        out = bytes(self._out)
        self._out.clear()
        return out

    def lose(self, reason: str, now_s: float) -> list[Event]:
        """The driver lost the line (unplugged, I/O error): fail pending commands, ``lost``.

        Parameters
        ----------
        reason : str
            why, for the operator.
        now_s : float [s]
            session time.
        """
        events: list[Event] = []
        if self.state != CLOSED:
            self._lose(reason, now_s, events)
        return events

    def close(self, now_s: float) -> list[Event]:
        """End the session for good: pending commands fail with ``"closed"``.

        Parameters
        ----------
        now_s : float [s]
            session time.
        """
        if self.state == CLOSED:
            return []
        events: list[Event] = []
        self._fail_pending(REASON_CLOSED, "the link was closed", now_s, events)
        self._phase, self._next_hb = _IDLE, math.inf
        self._out.clear()
        return events + self._enter(Closed())

    def next_deadline_s(self) -> float:
        """Earliest time [s] at which :meth:`tick` has something to do (``inf``: none)."""
        t = min([c.deadline_s for c in self._pending.values()]) if self._pending else math.inf
        if self._phase != _IDLE:
            t = min(t, self._deadline)
        elif self.state == READY:
            t = min(t, self._next_hb, self._last_rx + self._silence_s())
        return t

    @property
    def pending(self) -> tuple[PendingCommand, ...]:
        """Commands sent and not answered yet, oldest first."""
        return tuple(self._pending.values())

    # ------------------------------------------------------------------ rules
    def _frame(self, typed, now_s: float, events: list[Event]) -> None:
        if isinstance(typed, (p.TofFrame, p.ImuFrame, p.StaFrame)):
            events.append(self._sample(typed, now_s))
        elif isinstance(typed, (p.AckFrame, p.NakFrame)):
            self._answer(typed, now_s, events)
        elif isinstance(typed, p.BootFrame):
            self._boot(typed, now_s, events)
        elif self._phase == _HELLO and typed.ref == self._hello_ref:  # VER; others ignored
            self._accept_ver(typed, now_s, events)

    def _sample(self, typed, now_s: float):
        t_s = self._clock.unwrap_s(typed.t_ms)
        if isinstance(typed, p.TofFrame):
            return TofSample(typed.module, typed.distance_m, typed.status, t_s, now_s, typed.seq)
        if isinstance(typed, p.ImuFrame):
            return ImuSample(
                typed.module, typed.roll_rad, typed.pitch_rad, typed.calib, typed.status, t_s, now_s, typed.seq
            )
        s = StatusSample(typed.fault_flags, typed.valves, typed.fills_s, typed.rx_bad, t_s, now_s, typed.seq)
        self.last_status = s
        return s

    def _answer(self, typed, now_s: float, events: list[Event]) -> None:
        cmd = self._pending.pop(typed.ref, None)
        if cmd is None:  # after its time-out, from before a loss, or never sent
            self.counters.late_replies += 1
            return
        ok = isinstance(typed, p.AckFrame)
        if ok:
            self.counters.acks += 1
            if cmd.verb == "RATE":
                self.rate_hz = cmd.args[0]
        else:
            self.counters.naks += 1
        reason = "" if ok else typed.reason
        self._finish(
            cmd,
            CommandResult(
                ok,
                reason,
                now_s - cmd.sent_s,
                typed.ref,
                "" if ok else f"{cmd.verb} {typed.ref} refused: {reason}",
                confirmed=True,
            ),
            events,
        )

    def _boot(self, boot: p.BootFrame, now_s: float, events: list[Event]) -> None:
        self._boot_seen = True
        self._reset_cause = boot.reset_cause
        self.rate_hz = p.DEFAULT_RATE_HZ
        events.append(BootSeen(boot.reset_cause, boot.fw_version, now_s))
        if self.state == READY:  # the board reset under us: nothing pending survives it
            self._lose(f"board reset ({boot.reset_cause})", now_s, events, board_reset=True)
            events += self.connect(now_s, fresh=False)
        elif self._phase != _IDLE:  # booted (again) while connecting: handshake from scratch
            self._attempts = 0
            self._hello(now_s)

    def _accept_ver(self, ver: p.VerFrame, now_s: float, events: list[Event]) -> None:
        if ver.proto != p.PROTOCOL_VERSION:
            why = (
                f"{self.port}: firmware {ver.fw_version} speaks protocol {ver.proto}, "
                f"this host speaks {p.PROTOCOL_VERSION}"
            )
            return self._lose(why, now_s, events, fatal=True)
        if ver.watchdog_ms / 1000.0 < 2 * self.heartbeat_period_s:
            why = (
                f"{self.port}: firmware watchdog {ver.watchdog_ms} ms is shorter than two "
                f"heartbeat periods ({self.heartbeat_period_s:g} s)"
            )
            return self._lose(why, now_s, events, fatal=True)
        self.info = LinkInfo(
            self.port,
            ver.proto,
            ver.fw_version,
            ver.modules,
            ver.actuators,
            ver.pulse_max_s,
            ver.fill_max_s,
            ver.watchdog_s,
            self._reset_cause,
            ver.limits,
        )
        reconnected = self._ever_ready
        if reconnected:
            self.counters.reconnects += 1
        self._ever_ready = True
        self._phase, self._deadline, self._hello_ref = _IDLE, math.inf, None
        self._last_rx = now_s
        self._next_hb = now_s + self.heartbeat_period_s
        events += self._enter(Ready(self.info, reconnected))

    def _refusal(self, cmd: PendingCommand) -> CommandResult | None:
        if self.state == CLOSED:
            return CommandResult(False, REASON_CLOSED, detail="the link is closed")
        if cmd.verb in _PULSES:
            if self.info is None:
                return CommandResult(False, REASON_NOT_READY, detail="no handshake yet")
            why = self.info.limits.check_pulse(*cmd.args)
            if why:
                return CommandResult(False, p.RANGE, detail=f"not sent: {why}")
        elif cmd.verb == "RATE" and not p.RATE_MIN_HZ <= cmd.args[0] <= p.RATE_MAX_HZ:
            return CommandResult(
                False, p.RANGE, detail=f"rate {cmd.args[0]} Hz outside {p.RATE_MIN_HZ}..{p.RATE_MAX_HZ}"
            )
        if self.state != READY:
            return CommandResult(False, REASON_NOT_READY, detail=f"link is {self.state}")
        return None

    @staticmethod
    def _wire_args(verb: str, args: tuple) -> tuple:
        args = tuple(args)
        if verb in _PULSES:
            if len(args) != 3:
                raise TypeError(f"{verb}: args {args!r} must be (module, actuator, duration_s)")
            module, actuator, duration_s = args
            for name, v in (("module", module), ("actuator", actuator)):
                if isinstance(v, bool) or not isinstance(v, int):
                    raise TypeError(f"{verb}: {name} {v!r} must be an int")
            if (
                isinstance(duration_s, bool)
                or not isinstance(duration_s, (int, float))
                or not math.isfinite(duration_s)
            ):
                raise ValueError(f"{verb}: duration_s {duration_s!r} is not a finite number [s]")
            return module, actuator, int(round(duration_s * 1000.0))
        if verb == "RATE":
            hz = args[0] if len(args) == 1 else args
            if isinstance(hz, bool) or not isinstance(hz, int):
                raise TypeError(f"set_rate: hz {hz!r} must be an int [Hz]")
            return (hz,)
        if verb not in _NO_ARGS:
            raise ValueError(f"command: verb {verb!r} is not one of {', '.join(COMMAND_VERBS)}")
        if args:
            raise TypeError(f"{verb}: takes no args, got {args!r}")
        return ()

    # ------------------------------------------------------------------ helpers
    def _silence_s(self) -> float:
        return max(self.silence_timeout_s, 3.0 / self.rate_hz)

    def _alloc_seq(self) -> int:
        seq = self._seq
        self._seq = p.seq_next(seq)
        return seq

    def _queue(self, line: bytes) -> None:
        self._out += line

    def _hello(self, now_s: float) -> None:
        self._attempts += 1
        self._boot_seen = False
        self._hello_ref = self._alloc_seq()
        self._phase, self._deadline = _HELLO, now_s + self.handshake_timeout_s
        self._queue(p.HelloFrame(self._hello_ref).encode())

    def _enter(self, change) -> list[Event]:
        if self.state == change.state or self.state == CLOSED:
            return []
        self.state = change.state
        return [change]

    def _finish(self, cmd: PendingCommand, result: CommandResult, events: list[Event]) -> None:
        cmd.result = result
        events.append(CommandDone(cmd, result))

    def _fail_pending(self, reason: str, detail: str, now_s: float, events: list[Event]) -> None:
        pending, self._pending = self._pending, {}
        if reason == REASON_LINK_LOST:
            self.counters.lost_commands += len(pending)
        for seq, cmd in pending.items():
            self._finish(cmd, CommandResult(False, reason, now_s - cmd.sent_s, seq, detail), events)

    def _lose(
        self, reason: str, now_s: float, events: list[Event], fatal: bool = False, board_reset: bool = False
    ) -> None:
        self.last_error = reason
        self.fatal = self.fatal or fatal
        self._fail_pending(REASON_LINK_LOST, reason, now_s, events)
        self._phase, self._deadline, self._hello_ref = _IDLE, math.inf, None
        self._next_hb = math.inf
        if self.state == LOST:  # lost again (a reopening failed): a new reason, no change
            return
        events += self._enter(Lost(reason, fatal, board_reset))
