"""Host side of serial protocol v1: :class:`SerialLink` talks to the firmware or the twin.

One :class:`SerialLink` owns one serial port (a real port, a pseudo-terminal such as
``/dev/pts/N`` of a socat pair, or any pyserial URL: ``serial.serial_for_url``). It

- opens the port and waits for the board's boot (opening the port of an Arduino resets it:
  nothing is sent until ``BOOT`` arrives or ``boot_timeout_s`` passes),
- handshakes (``HELLO`` -> ``VER``: protocol version check; the robot's module and actuator
  counts and limits become :attr:`SerialLink.info`),
- sends a heartbeat (``HB`` every ``heartbeat_period_s``, well inside the firmware's watchdog),
- reads telemetry into typed samples in SI units (:class:`TofSample`, :class:`ImuSample`,
  :class:`StatusSample`: metres, radians, sample time in seconds on the unwrapped firmware clock,
  plus the host's ``time.monotonic()`` arrival time), delivered to a callback and to a bounded
  queue (oldest dropped first, drops counted),
- sends commands and waits for their ``ACK``/``NAK`` (:class:`CommandResult`),
- reconnects after an unplug, a board reset or silence: reopen, wait for boot, handshake again.
  A command sent before the loss is **never** sent again: it fails with reason ``"link lost"``.

States (:attr:`SerialLink.state`): ``connecting`` -> ``ready`` -> ``lost`` -> ``connecting``
-> ... and ``closed`` after :meth:`SerialLink.close`. Every method is thread-safe. Every buffer
is bounded. All times come from ``time.monotonic``.
"""

from __future__ import annotations

import collections
import logging
import math
import os
import threading
import time
from dataclasses import dataclass, fields as dc_fields, replace
from typing import Callable

import serial

from . import protocol as p

__all__ = [
    "CONNECTING", "READY", "LOST", "CLOSED", "LINK_STATES",
    "REASON_TIMEOUT", "REASON_LINK_LOST", "REASON_NOT_READY", "REASON_CLOSED",
    "REASON_UNCONFIRMED", "REASON_UNSUPPORTED",
    "LinkError", "CommandResult", "LinkInfo", "LinkCounters",
    "TofSample", "ImuSample", "StatusSample", "Sample", "TimeUnwrapper", "TelemetryQueue",
    "SerialLink",
]

log = logging.getLogger(__name__)

CONNECTING = "connecting"
READY = "ready"
LOST = "lost"
CLOSED = "closed"
LINK_STATES = (CONNECTING, READY, LOST, CLOSED)

#: CommandResult.reason values besides the NAK reasons of the protocol (RANGE, FAULT, ...).
REASON_TIMEOUT = "timeout"
REASON_LINK_LOST = "link lost"
REASON_NOT_READY = "not ready"
REASON_CLOSED = "closed"
REASON_UNCONFIRMED = "unconfirmed"
REASON_UNSUPPORTED = "unsupported"


class LinkError(RuntimeError):
    """The link cannot be used: no handshake, incompatible firmware, closed."""


@dataclass(frozen=True, slots=True)
class CommandResult:
    """Outcome of one command.

    Attributes
    ----------
    ok : bool
        True when the firmware accepted it (``ACK``); for the legacy adapter: when it was sent.
    reason : str
        "" when ok; a NAK reason (``RANGE``, ``FAULT``, ``LIMIT``, ...; also for a local refusal
        that was never sent), ``"timeout"``, ``"link lost"``, ``"not ready"``, ``"closed"``;
        the legacy adapter says ``"unconfirmed"`` for a command it sent.
    latency_s : float [s]
        From sending to the answer (0 when nothing was sent).
    seq : int or None
        Seq of the frame sent, None when nothing was sent.
    detail : str
        Human-readable explanation.
    confirmed : bool
        True when the board confirmed the outcome (ACK or NAK); always False on legacy.
    """

    ok: bool
    reason: str = ""
    latency_s: float = 0.0
    seq: int | None = None
    detail: str = ""
    confirmed: bool = False


@dataclass(frozen=True, slots=True)
class LinkInfo:
    """What the handshake told about the robot.

    Attributes
    ----------
    port : str
    proto : int
        Protocol version of the firmware (== :data:`softtwin.protocol.PROTOCOL_VERSION`).
    fw_version : str
    modules : int
    actuators : tuple of int
        Actuator count per module.
    pulse_max_s : float [s]
    fill_max_s : float [s]
    watchdog_s : float [s]
    reset_cause : str or None
        From the ``BOOT`` frame, when one was seen.
    limits : softtwin.protocol.RobotLimits
        The same limits in wire units.
    """

    port: str
    proto: int
    fw_version: str
    modules: int
    actuators: tuple[int, ...]
    pulse_max_s: float
    fill_max_s: float
    watchdog_s: float
    reset_cause: str | None
    limits: p.RobotLimits


@dataclass(slots=True)
class LinkCounters:
    """Counters of a link (a snapshot is returned by :attr:`SerialLink.counters`).

    Attributes
    ----------
    frames_ok : int
        Valid firmware frames received.
    frames_corrupt : int
        Lines dropped by framing (checksum, grammar, non-printable, oversized).
    frames_invalid : int
        Framing-valid lines that are not a valid firmware frame (unknown verb, bad fields).
    frames_dropped : int
        Firmware frames lost, from gaps in their sequence numbers.
    reconnects : int
        Successful handshakes after a loss.
    acks, naks, timeouts : int
        Command outcomes.
    lost_commands : int
        Commands failed with "link lost" (never resent).
    late_replies : int
        ACK/NAK for no pending command (after a time-out, or unknown).
    heartbeats : int
        HB frames sent.
    telemetry_dropped : int
        Samples dropped from the full telemetry queue.
    callback_errors : int
        Exceptions raised by the telemetry or state callbacks (logged, swallowed).
    """

    frames_ok: int = 0
    frames_corrupt: int = 0
    frames_invalid: int = 0
    frames_dropped: int = 0
    reconnects: int = 0
    acks: int = 0
    naks: int = 0
    timeouts: int = 0
    lost_commands: int = 0
    late_replies: int = 0
    heartbeats: int = 0
    telemetry_dropped: int = 0
    callback_errors: int = 0

    def copy(self) -> "LinkCounters":
        return replace(self)

    def as_dict(self) -> dict[str, int]:
        return {f.name: getattr(self, f.name) for f in dc_fields(self)}


@dataclass(frozen=True, slots=True)
class TofSample:
    """One TOF reading in SI.

    Attributes
    ----------
    module : int
        1-based.
    distance_m : float or None [m]
        None when the sensor status is not OK.
    status : int
        :class:`softtwin.protocol.TofStatus`.
    t_s : float [s]
        Sample time on the firmware clock (unwrapped; for legacy: host time).
    host_t_s : float [s]
        ``time.monotonic()`` when the frame arrived.
    seq : int or None
        Firmware seq of the frame.
    """

    module: int
    distance_m: float | None
    status: int
    t_s: float
    host_t_s: float
    seq: int | None = None

    @property
    def ok(self) -> bool:
        return self.status == p.TofStatus.OK


@dataclass(frozen=True, slots=True)
class ImuSample:
    """One IMU reading in SI: n = Rx(roll) Ry(pitch) e_z (docs/design.md).

    Attributes
    ----------
    module : int
    roll_rad, pitch_rad : float [rad]
    calib : int
        0..3 (BNO055 system calibration); -1 when unknown (legacy).
    status : int
        :class:`softtwin.protocol.ImuStatus`.
    t_s : float [s]
        Sample time on the firmware clock (unwrapped; for legacy: host time).
    host_t_s : float [s]
    seq : int or None
    """

    module: int
    roll_rad: float
    pitch_rad: float
    calib: int
    status: int
    t_s: float
    host_t_s: float
    seq: int | None = None

    @property
    def ok(self) -> bool:
        return self.status == p.ImuStatus.OK


@dataclass(frozen=True, slots=True)
class StatusSample:
    """One STA frame in SI.

    Attributes
    ----------
    faults : softtwin.protocol.Fault
    valves : str
        One of ``-IV`` per actuator, all modules in order.
    fills_s : tuple of float [s]
        Cumulative inflation per actuator.
    rx_bad : int
        Host lines the firmware dropped since boot.
    t_s, host_t_s : float [s]
    seq : int or None
    """

    faults: p.Fault
    valves: str
    fills_s: tuple[float, ...]
    rx_bad: int
    t_s: float
    host_t_s: float
    seq: int | None = None


Sample = TofSample | ImuSample | StatusSample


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
        """Unwrapped time [s] of a raw ``t_ms`` (0..2**32-1)."""
        if self._last_raw is None:
            self._last_raw, self._last_ms = t_ms, t_ms
            return t_ms / 1000.0
        d = (t_ms - self._last_raw) % p.T_MS_MOD
        if d < p.T_MS_MOD // 2:
            self._last_raw = t_ms
            self._last_ms += d
            return self._last_ms / 1000.0
        return (self._last_ms - (p.T_MS_MOD - d)) / 1000.0


class TelemetryQueue:
    """Bounded FIFO of samples: when full, the oldest is dropped and counted.

    Parameters
    ----------
    maxlen : int
    """

    def __init__(self, maxlen: int = 1024) -> None:
        if maxlen < 1:
            raise ValueError(f"TelemetryQueue: maxlen {maxlen} must be >= 1")
        self._q: collections.deque = collections.deque(maxlen=maxlen)
        self._cv = threading.Condition()
        self.dropped = 0

    def put(self, item: object) -> bool:
        """Append; return False when the oldest item had to be dropped."""
        with self._cv:
            full = len(self._q) == self._q.maxlen
            if full:
                self.dropped += 1
            self._q.append(item)
            self._cv.notify()
            return not full

    def get(self, timeout_s: float | None = 0.0):
        """Oldest item, waiting up to ``timeout_s`` [s] (None: forever); None when empty."""
        with self._cv:
            if not self._q and timeout_s != 0.0:
                self._cv.wait_for(lambda: bool(self._q), timeout=timeout_s)
            return self._q.popleft() if self._q else None

    def drain(self) -> list:
        """Every item, oldest first; the queue is left empty."""
        with self._cv:
            out = list(self._q)
            self._q.clear()
            return out

    def __len__(self) -> int:
        with self._cv:
            return len(self._q)


class _Lost(Exception):
    """Internal: the connection is gone (reason in args[0])."""


class _Reset(Exception):
    """Internal: the board sent BOOT while we were connected."""

    def __init__(self, boot: p.BootFrame) -> None:
        super().__init__("board reset")
        self.boot = boot


class _Fatal(Exception):
    """Internal: do not reconnect (incompatible firmware)."""


@dataclass(slots=True)
class _Pending:
    epoch: int
    verb: str
    event: threading.Event
    sent_t: float = 0.0
    result: CommandResult | None = None


class _LinkBase:
    """State, callbacks, telemetry queue and counters shared by SerialLink and LegacyLink."""

    def __init__(self, port_url: str, baud: int, port_factory, read_timeout_s: float,
                 write_timeout_s: float, queue_size: int, on_telemetry, on_state) -> None:
        if isinstance(port_url, os.PathLike):
            port_url = os.fspath(port_url)
        if not isinstance(port_url, str) or not port_url:
            raise ValueError(f"port_url {port_url!r} must be a non-empty string")
        if baud <= 0:
            raise ValueError(f"baud {baud} must be > 0")
        self.port_url = port_url
        self.baud = baud
        self._port_factory = port_factory
        self._read_timeout_s = read_timeout_s
        self._write_timeout_s = write_timeout_s
        self._lock = threading.RLock()
        self._state_cv = threading.Condition(self._lock)
        self._tx_lock = threading.Lock()
        self._stop = threading.Event()
        self._state = CONNECTING
        self._closed = False
        self._started = False
        self._threads: list[threading.Thread] = []
        self._port: serial.SerialBase | None = None
        self._counters = LinkCounters()
        self.telemetry = TelemetryQueue(queue_size)
        self._on_telemetry = on_telemetry
        self._on_state = on_state
        self.last_error = ""

    # ----------------------------------------------------------------- public state
    @property
    def state(self) -> str:
        """``connecting``, ``ready``, ``lost`` or ``closed``."""
        with self._lock:
            return self._state

    @property
    def counters(self) -> LinkCounters:
        """A snapshot of the counters."""
        with self._lock:
            c = self._counters.copy()
        c.telemetry_dropped = self.telemetry.dropped
        return c

    def wait_state(self, state: str, timeout_s: float) -> bool:
        """Wait until the link is in ``state`` (True) or ``timeout_s`` [s] passed (False)."""
        with self._state_cv:
            return self._state_cv.wait_for(lambda: self._state == state, timeout=timeout_s)

    def get_telemetry(self, timeout_s: float | None = 0.0) -> Sample | None:
        """Oldest queued sample, waiting up to ``timeout_s`` [s]; None when none came."""
        return self.telemetry.get(timeout_s)

    def __enter__(self):
        if not self.open():
            err = self.last_error or f"no connection to {self.port_url}"
            self.close()
            raise LinkError(err)
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ----------------------------------------------------------------- internals
    def _set_state(self, state: str) -> None:
        with self._state_cv:
            if self._state == state or (self._state == CLOSED and state != CLOSED):
                return
            self._state = state
            self._state_cv.notify_all()
        log.debug("%s: %s", self.port_url, state)
        if self._on_state is not None:
            try:
                self._on_state(state)
            except Exception:  # a user callback must not kill the link
                log.exception("state callback failed")
                with self._lock:
                    self._counters.callback_errors += 1

    def _deliver(self, sample: Sample) -> None:
        self.telemetry.put(sample)
        if self._on_telemetry is not None:
            try:
                self._on_telemetry(sample)
            except Exception:
                log.exception("telemetry callback failed")
                with self._lock:
                    self._counters.callback_errors += 1

    def _open_port(self) -> serial.SerialBase:
        if self._port_factory is not None:
            port = self._port_factory()
            try:
                port.timeout = self._read_timeout_s
                port.write_timeout = self._write_timeout_s
            except Exception:
                pass
        else:
            port = serial.serial_for_url(self.port_url, baudrate=self.baud,
                                         timeout=self._read_timeout_s,
                                         write_timeout=self._write_timeout_s)
        try:
            port.reset_input_buffer()
        except Exception:
            pass
        return port

    def _close_port(self) -> None:
        with self._lock:
            port, self._port = self._port, None
        if port is not None:
            try:
                port.close()
            except Exception:
                pass

    def _read(self, port: serial.SerialBase) -> bytes:
        """Read what is there (waits up to read_timeout_s); raise _Lost on a dead port."""
        try:
            n = port.in_waiting
            data = port.read(min(max(1, n), 4096))
        except (serial.SerialException, OSError, TypeError, AttributeError) as e:
            # TypeError/AttributeError: pyserial's posix read after a concurrent close
            raise _Lost(f"read failed: {e}") from None
        return data

    def _write(self, port: serial.SerialBase, data: bytes) -> None:
        try:
            port.write(data)
        except (serial.SerialException, OSError, TypeError, AttributeError) as e:
            raise _Lost(f"write failed: {e}") from None

    def _sleep(self, seconds: float) -> bool:
        """Sleep unless closing; True when the link is being closed."""
        return self._stop.wait(max(0.0, seconds))


class DeviceCommands:
    """The commands of a robot device, in SI, checked against the handshake's limits before
    anything is sent: shared by :class:`SerialLink` and the twin's ``VirtualDevice``, so that
    the controller and the server drive either the same way. A subclass provides ``info``
    (the handshake's :class:`LinkInfo`, None before it) and ``_command(build, verb, timeout_s)``.
    """

    def inflate(self, module: int, actuator: int, duration_s: float,
                timeout_s: float | None = None) -> CommandResult:
        """Open the inflate valve of one actuator for ``duration_s``.

        Parameters
        ----------
        module : int
            1-based module index.
        actuator : int
            0-based actuator index within the module.
        duration_s : float [s]
            Pulse length, rounded to the nearest ms; 0.001 .. ``info.pulse_max_s``.
        timeout_s : float [s], optional
            Wait for the answer (default ``command_timeout_s``).

        Returns
        -------
        CommandResult
            A pulse outside the limits is refused locally (reason ``RANGE``, nothing sent).
        """
        return self._pulse(p.InfFrame, module, actuator, duration_s, timeout_s)

    def vent(self, module: int, actuator: int, duration_s: float,
             timeout_s: float | None = None) -> CommandResult:
        """Open the vent valve of one actuator for ``duration_s`` [s] (see :meth:`inflate`)."""
        return self._pulse(p.VntFrame, module, actuator, duration_s, timeout_s)

    def close_all(self, timeout_s: float | None = None) -> CommandResult:
        """Close every valve now (hold the air): ``CLOSE``."""
        return self._command(lambda s: p.CloseFrame(s).encode(), "CLOSE", timeout_s)

    def estop(self, timeout_s: float | None = None) -> CommandResult:
        """Emergency stop: vent everything for pulse_max and latch fault ESTOP: ``ESTOP``."""
        return self._command(lambda s: p.EstopFrame(s).encode(), "ESTOP", timeout_s)

    def reset_faults(self, timeout_s: float | None = None) -> CommandResult:
        """Clear latched faults whose cause is gone: ``RESET``."""
        return self._command(lambda s: p.ResetFrame(s).encode(), "RESET", timeout_s)

    def set_rate(self, hz: int, timeout_s: float | None = None) -> CommandResult:
        """Telemetry rate of STA and IMU frames [Hz], 1..100: ``RATE``."""
        if isinstance(hz, bool) or not isinstance(hz, int):
            raise TypeError(f"set_rate: hz {hz!r} must be an int [Hz]")
        if not p.RATE_MIN_HZ <= hz <= p.RATE_MAX_HZ:
            return CommandResult(False, p.RANGE, detail=f"rate {hz} Hz outside "
                                 f"{p.RATE_MIN_HZ}..{p.RATE_MAX_HZ}")
        result = self._command(lambda s: p.RateFrame(s, hz).encode(), "RATE", timeout_s)
        if result.ok:
            self._rate_set(hz)
        return result

    def _rate_set(self, hz: int) -> None:
        """Called after the firmware accepted a new telemetry rate."""

    def _pulse(self, cls, module: int, actuator: int, duration_s: float,
               timeout_s: float | None) -> CommandResult:
        for name, v in (("module", module), ("actuator", actuator)):
            if isinstance(v, bool) or not isinstance(v, int):
                raise TypeError(f"{cls.VERB}: {name} {v!r} must be an int")
        if not isinstance(duration_s, (int, float)) or not math.isfinite(duration_s):
            raise ValueError(f"{cls.VERB}: duration_s {duration_s!r} is not a finite number [s]")
        ms = int(round(duration_s * 1000.0))
        info = self.info
        if info is None:
            return CommandResult(False, REASON_NOT_READY, detail="no handshake yet")
        why = info.limits.check_pulse(module, actuator, ms)
        if why:
            return CommandResult(False, p.RANGE, detail=f"not sent: {why}")
        return self._command(lambda s: cls(s, module, actuator, ms).encode(), cls.VERB, timeout_s)


class SerialLink(_LinkBase, DeviceCommands):
    """Framed, checked, acknowledged serial link to the firmware (protocol v1).

    Parameters
    ----------
    port_url : str
        Device path (``/dev/ttyACM0``, ``/dev/pts/5``) or pyserial URL (``loop://``).
    baud : int
        Baud rate (default 115200).
    port_factory : callable () -> serial.SerialBase, optional
        Opens the port instead of ``serial.serial_for_url(port_url, ...)`` (tests, adapters).
    boot_timeout_s : float [s]
        After opening, wait this long for ``BOOT`` before the handshake; nothing is sent meanwhile.
    handshake_timeout_s : float [s]
        Wait for ``VER`` after each ``HELLO``.
    handshake_attempts : int
        HELLOs per connection before giving up and reopening.
    command_timeout_s : float [s]
        Default wait for a command's ACK/NAK.
    heartbeat_period_s : float [s]
        ``HB`` period; must be well below the firmware's watchdog (checked after the handshake).
    silence_timeout_s : float [s]
        No valid frame for this long while ready -> the link is lost (at least 3 telemetry
        periods are always allowed).
    reconnect_delay_s : float [s]
        Pause before reopening after a loss.
    read_timeout_s, write_timeout_s : float [s]
        Port time-outs.
    queue_size : int
        Length of the telemetry queue (:attr:`telemetry`).
    on_telemetry : callable (Sample) -> None, optional
        Called from the reader thread for each sample; keep it short.
    on_state : callable (str) -> None, optional
        Called on every state change (from the link's threads or the caller of close()).
    reconnect : bool
        Reconnect after a loss (default True).

    Examples
    --------
    >>> with SerialLink("/dev/ttyACM0") as link:           # doctest: +SKIP
    ...     print(link.info.modules, link.inflate(1, 0, 0.5))
    """

    def __init__(self, port_url: str, baud: int = 115200, *,
                 port_factory: Callable[[], serial.SerialBase] | None = None,
                 boot_timeout_s: float = 2.0, handshake_timeout_s: float = 0.5,
                 handshake_attempts: int = 3, command_timeout_s: float = 0.5,
                 heartbeat_period_s: float = 0.1, silence_timeout_s: float = 1.0,
                 reconnect_delay_s: float = 0.5, read_timeout_s: float = 0.02,
                 write_timeout_s: float = 0.5, queue_size: int = 1024,
                 on_telemetry: Callable[[Sample], None] | None = None,
                 on_state: Callable[[str], None] | None = None,
                 reconnect: bool = True) -> None:
        super().__init__(port_url, baud, port_factory, read_timeout_s, write_timeout_s,
                         queue_size, on_telemetry, on_state)
        for name, v in (("boot_timeout_s", boot_timeout_s),
                        ("handshake_timeout_s", handshake_timeout_s),
                        ("command_timeout_s", command_timeout_s),
                        ("heartbeat_period_s", heartbeat_period_s),
                        ("silence_timeout_s", silence_timeout_s),
                        ("reconnect_delay_s", reconnect_delay_s)):
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"SerialLink: {name} = {v!r} must be a finite number >= 0 [s]")
        if handshake_attempts < 1:
            raise ValueError(f"SerialLink: handshake_attempts {handshake_attempts} must be >= 1")
        self.boot_timeout_s = boot_timeout_s
        self.handshake_timeout_s = handshake_timeout_s
        self.handshake_attempts = handshake_attempts
        self.command_timeout_s = command_timeout_s
        self.heartbeat_period_s = heartbeat_period_s
        self.silence_timeout_s = silence_timeout_s
        self.reconnect_delay_s = reconnect_delay_s
        self.reconnect = reconnect
        self._seq = 0
        self._epoch = 0
        self._pending: dict[int, _Pending] = {}
        self._info: LinkInfo | None = None
        self._reset_cause: str | None = None
        self._asm = p.LineAssembler()
        self._gaps = p.SeqGapCounter()
        self._clock = TimeUnwrapper()
        self._rate_hz = p.DEFAULT_RATE_HZ
        self._last_rx = 0.0
        self._lost_reason: str | None = None
        self.last_status: StatusSample | None = None

    # ----------------------------------------------------------------- public API
    @property
    def info(self) -> LinkInfo | None:
        """Robot description from the last handshake (None before the first one)."""
        with self._lock:
            return self._info

    def open(self, wait_s: float | None = None) -> bool:
        """Start the link's threads and wait until it is ready.

        Parameters
        ----------
        wait_s : float [s], optional
            How long to wait for the first handshake (default: boot + handshake time-outs
            plus 1 s). The link keeps trying in the background afterwards.

        Returns
        -------
        bool
            True when ready.

        Raises
        ------
        LinkError
            When the link was closed, or the firmware is incompatible.
        """
        with self._lock:
            if self._closed:
                raise LinkError(f"{self.port_url}: the link is closed")
            if not self._started:
                self._started = True
                for target, name in ((self._run, "link-io"), (self._heartbeat, "link-hb")):
                    t = threading.Thread(target=target, name=f"{name} {self.port_url}",
                                         daemon=True)
                    self._threads.append(t)
                    t.start()
        if wait_s is None:
            wait_s = self.boot_timeout_s + self.handshake_timeout_s * self.handshake_attempts + 1
        deadline = time.monotonic() + wait_s
        with self._state_cv:
            self._state_cv.wait_for(
                lambda: self._state == READY or self._fatal or self._closed,
                timeout=max(0.0, deadline - time.monotonic()))
            if self._fatal:
                raise LinkError(self.last_error)
            return self._state == READY

    _fatal = False

    def close(self, timeout_s: float = 1.0) -> None:
        """Send ``CLOSE`` (best effort), stop the threads, close the port. Idempotent.

        Parameters
        ----------
        timeout_s : float [s]
            Longest wait for the threads to end.
        """
        with self._lock:
            if self._closed:
                return
            ready = self._state == READY
        if ready:
            try:
                self._command(lambda s: p.CloseFrame(s).encode(), "CLOSE", 0.2)
            except Exception:
                pass
        with self._lock:
            self._closed = True
        self._stop.set()
        for t in self._threads:
            if t is not threading.current_thread():
                t.join(timeout_s)
        self._close_port()
        self._fail_pending(REASON_CLOSED, "the link was closed")
        self._set_state(CLOSED)

    def _rate_set(self, hz: int) -> None:
        with self._lock:
            self._rate_hz = hz

    def _command(self, build: Callable[[int], bytes], verb: str,
                 timeout_s: float | None) -> CommandResult:
        timeout_s = self.command_timeout_s if timeout_s is None else timeout_s
        with self._lock:
            if self._closed:
                return CommandResult(False, REASON_CLOSED, detail="the link is closed")
            if self._state != READY or self._port is None:
                return CommandResult(False, REASON_NOT_READY, detail=f"link is {self._state}")
            port, epoch = self._port, self._epoch
        pend = _Pending(epoch, verb, threading.Event())
        with self._tx_lock:
            with self._lock:
                if self._epoch != epoch or self._state != READY:
                    return CommandResult(False, REASON_LINK_LOST, detail="lost before sending")
                seq = self._alloc_seq()
                self._pending[seq] = pend
            line = build(seq)
            pend.sent_t = time.monotonic()
            try:
                self._write(port, line)
            except _Lost as e:
                with self._lock:
                    self._pending.pop(seq, None)
                    self._counters.lost_commands += 1
                self._signal_lost(str(e))
                return CommandResult(False, REASON_LINK_LOST, 0.0, seq, str(e))
        if not pend.event.wait(timeout_s):
            with self._lock:
                if self._pending.get(seq) is pend:
                    del self._pending[seq]
                    self._counters.timeouts += 1
                    pend.result = CommandResult(False, REASON_TIMEOUT,
                                                time.monotonic() - pend.sent_t, seq,
                                                f"no answer to {verb} {seq} in {timeout_s:g} s")
        if pend.result is None:  # resolved or failed concurrently: the result is being set
            pend.event.wait(1.0)
        return pend.result or CommandResult(False, REASON_LINK_LOST, 0.0, seq, "no result")

    def _alloc_seq(self) -> int:
        seq = self._seq
        self._seq = p.seq_next(seq)
        return seq

    def _send(self, port: serial.SerialBase, build: Callable[[int], bytes]) -> int:
        """Send a frame that expects no registration (HELLO, HB); return its seq."""
        with self._tx_lock:
            with self._lock:
                seq = self._alloc_seq()
            self._write(port, build(seq))
        return seq

    def _resolve(self, ref: int, result_ok: bool, reason: str, now: float) -> None:
        with self._lock:
            pend = self._pending.pop(ref, None)
            if pend is None or pend.epoch != self._epoch:
                self._counters.late_replies += 1
                return
            if result_ok:
                self._counters.acks += 1
            else:
                self._counters.naks += 1
            pend.result = CommandResult(result_ok, reason, now - pend.sent_t, ref,
                                        "" if result_ok else f"{pend.verb} {ref} refused: {reason}",
                                        confirmed=True)
        pend.event.set()

    def _fail_pending(self, reason: str, detail: str) -> None:
        now = time.monotonic()
        with self._lock:
            pending, self._pending = self._pending, {}
            if reason == REASON_LINK_LOST:
                self._counters.lost_commands += len(pending)
            for seq, pend in pending.items():
                pend.result = CommandResult(False, reason, now - pend.sent_t, seq, detail)
        for pend in pending.values():
            pend.event.set()

    def _signal_lost(self, reason: str) -> None:
        with self._lock:
            if self._lost_reason is None:
                self._lost_reason = reason

    # ----------------------------------------------------------------- threads
    def _heartbeat(self) -> None:
        period = self.heartbeat_period_s
        next_t = time.monotonic() + period
        while not self._sleep(next_t - time.monotonic()):
            now = time.monotonic()
            next_t += period
            if next_t < now:  # fell behind (suspended, loaded machine): do not burst
                next_t = now + period
            with self._lock:
                port = self._port if self._state == READY else None
            if port is None:
                continue
            try:
                self._send(port, lambda s: p.HbFrame(s).encode())
            except _Lost as e:
                self._signal_lost(str(e))
                continue
            with self._lock:
                self._counters.heartbeats += 1

    def _run(self) -> None:
        """Connection manager and reader: open, boot, handshake, serve, reconnect."""
        first = True
        ever_ready = False
        while not self._stop.is_set():
            if not first:
                self._set_state(LOST)
                if not self.reconnect or self._sleep(self.reconnect_delay_s):
                    break
                self._set_state(CONNECTING)
            try:
                port = self._open_port()
            except Exception as e:  # noqa: BLE001 - any failure to open is retried
                self.last_error = f"cannot open {self.port_url}: {e}"
                log.debug(self.last_error)
                first = False
                continue
            with self._lock:
                self._port = port
                self._lost_reason = None
            self._asm.reset()
            self._gaps.reset()
            self._clock.reset()
            try:
                boot = self._wait_boot(port)
                while True:
                    self._handshake(port, boot)
                    first = False
                    if ever_ready:
                        with self._lock:
                            self._counters.reconnects += 1
                    ever_ready = True
                    self._set_state(READY)
                    try:
                        self._serve(port)
                    except _Reset as r:  # board reset: fresh handshake, same port
                        self._lose(f"board reset ({r.boot.reset_cause})")
                        self._set_state(LOST)
                        self._set_state(CONNECTING)
                        boot = r.boot
                        continue
            except _Lost as e:
                self._lose(str(e.args[0]) if e.args else "lost")
            except _Fatal as e:
                log.error("%s", e)
                self._lose(str(e))
                self._close_port()
                self._set_state(LOST)
                with self._state_cv:
                    self._fatal = True
                    self._state_cv.notify_all()
                return
            finally:
                self._close_port()
            first = False
        self._lose("closed")

    def _lose(self, reason: str) -> None:
        with self._lock:
            self._epoch += 1
        if reason != "closed":
            self.last_error = reason
            log.info("%s: link lost: %s", self.port_url, reason)
        self._fail_pending(REASON_LINK_LOST if reason != "closed" else REASON_CLOSED, reason)

    def _frames(self, port: serial.SerialBase):
        """Read once; yield (typed frame, arrival time) of every valid frame."""
        data = self._read(port)
        if not data:
            return
        now = time.monotonic()
        before = self._asm.oversized
        lines = self._asm.feed(data)
        corrupt = self._asm.oversized - before
        invalid = ok = dropped = 0
        out = []
        for line in lines:
            try:
                frame = p.parse_line(line)
            except p.FrameError as e:
                corrupt += 1
                log.debug("dropped line: %s", e)
                continue
            try:
                typed = p.decode_firmware(frame)
            except p.FrameError as e:
                invalid += 1
                log.debug("invalid frame: %s", e)
                continue
            if isinstance(typed, p.BootFrame):
                self._gaps.reset()
                self._clock.reset()
            dropped += self._gaps.observe(frame.seq)
            ok += 1
            out.append(typed)
        with self._lock:
            c = self._counters
            c.frames_ok += ok
            c.frames_corrupt += corrupt
            c.frames_invalid += invalid
            c.frames_dropped += dropped
            if ok:
                self._last_rx = now
        for typed in out:
            yield typed, now

    def _wait_boot(self, port: serial.SerialBase) -> p.BootFrame | None:
        """Listen (send nothing) until BOOT or boot_timeout_s."""
        deadline = time.monotonic() + self.boot_timeout_s
        while time.monotonic() < deadline:
            if self._stop.is_set():
                raise _Lost("closed")
            for typed, now in self._frames(port):
                if isinstance(typed, p.BootFrame):
                    return typed
                self._telemetry(typed, now)
        return None

    def _handshake(self, port: serial.SerialBase, boot: p.BootFrame | None) -> None:
        self._reset_cause = boot.reset_cause if boot is not None else None
        for _attempt in range(self.handshake_attempts):
            ref = self._send(port, lambda s: p.HelloFrame(s).encode())
            deadline = time.monotonic() + self.handshake_timeout_s
            while time.monotonic() < deadline:
                if self._stop.is_set():
                    raise _Lost("closed")
                for typed, now in self._frames(port):
                    if isinstance(typed, p.VerFrame) and typed.ref == ref:
                        self._accept_ver(typed)
                        return
                    if isinstance(typed, p.BootFrame):  # reset during the handshake: again
                        self._reset_cause = typed.reset_cause
                        deadline = 0.0
                        break
                    self._telemetry(typed, now)
        raise _Lost(f"no VER answer to {self.handshake_attempts} HELLO")

    def _accept_ver(self, ver: p.VerFrame) -> None:
        if ver.proto != p.PROTOCOL_VERSION:
            raise _Fatal(f"{self.port_url}: firmware {ver.fw_version} speaks protocol "
                         f"{ver.proto}, this host speaks {p.PROTOCOL_VERSION}")
        if ver.watchdog_ms / 1000.0 < 2 * self.heartbeat_period_s:
            raise _Fatal(f"{self.port_url}: firmware watchdog {ver.watchdog_ms} ms is shorter "
                         f"than two heartbeat periods ({self.heartbeat_period_s:g} s)")
        info = LinkInfo(self.port_url, ver.proto, ver.fw_version, ver.modules, ver.actuators,
                        ver.pulse_max_s, ver.fill_max_s, ver.watchdog_s, self._reset_cause,
                        ver.limits)
        with self._lock:
            self._info = info
            self._epoch += 1
            self._last_rx = time.monotonic()
            if self._reset_cause is not None:
                self._rate_hz = p.DEFAULT_RATE_HZ

    def _serve(self, port: serial.SerialBase) -> None:
        while not self._stop.is_set():
            for typed, now in self._frames(port):
                if isinstance(typed, p.AckFrame):
                    self._resolve(typed.ref, True, "", now)
                elif isinstance(typed, p.NakFrame):
                    self._resolve(typed.ref, False, typed.reason, now)
                elif isinstance(typed, p.BootFrame):
                    raise _Reset(typed)
                else:
                    self._telemetry(typed, now)
            with self._lock:
                lost = self._lost_reason
                silence = max(self.silence_timeout_s, 3.0 / self._rate_hz)
                quiet = time.monotonic() - self._last_rx
            if lost:
                raise _Lost(lost)
            if quiet > silence:
                raise _Lost(f"silence: no valid frame for {quiet:.2f} s")
        raise _Lost("closed")

    def _telemetry(self, typed, now: float) -> None:
        if isinstance(typed, p.TofFrame):
            s: Sample = TofSample(typed.module, typed.distance_m, typed.status,
                                  self._clock.unwrap_s(typed.t_ms), now, typed.seq)
        elif isinstance(typed, p.ImuFrame):
            s = ImuSample(typed.module, typed.roll_rad, typed.pitch_rad, typed.calib,
                          typed.status, self._clock.unwrap_s(typed.t_ms), now, typed.seq)
        elif isinstance(typed, p.StaFrame):
            s = StatusSample(typed.fault_flags, typed.valves, typed.fills_s, typed.rx_bad,
                             self._clock.unwrap_s(typed.t_ms), now, typed.seq)
            self.last_status = s
        else:  # VER / ACK / NAK outside their context: nothing to deliver
            if isinstance(typed, (p.AckFrame, p.NakFrame)):
                with self._lock:
                    self._counters.late_replies += 1
            return
        self._deliver(s)
