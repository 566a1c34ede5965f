"""What the host side of a serial session reports: states, results, robot info, samples.

Everything here is plain data, defined once and used by :class:`~softtwin.serial.host.HostSession`,
its drivers (:class:`softtwin.serial.link.SerialLink`, the twin's ``VirtualDevice``), the legacy
adapter, the server and the ROS 2 bridge (they import these names from :mod:`softtwin.serial.link`,
which re-exports them).

Events returned by the session (``receive_bytes``, ``tick``, ``connect``, ``lose``, ``close``):

- samples in SI (:class:`TofSample`, :class:`ImuSample`, :class:`StatusSample`),
- :class:`CommandDone` (a command's :class:`CommandResult`: ACK, NAK, time-out, loss),
- :class:`BootSeen` (the board sent ``BOOT``),
- state changes (:class:`Connecting`, :class:`Ready`, :class:`Lost`, :class:`Closed`; each has
  ``state``, one of :data:`LINK_STATES`).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from dataclasses import fields as dc_fields
from typing import TYPE_CHECKING, ClassVar

from softtwin.serial import protocol as p

if TYPE_CHECKING:
    from softtwin.serial.host import PendingCommand

__all__ = [
    "CONNECTING",
    "READY",
    "LOST",
    "CLOSED",
    "LINK_STATES",
    "REASON_TIMEOUT",
    "REASON_LINK_LOST",
    "REASON_NOT_READY",
    "REASON_CLOSED",
    "REASON_UNCONFIRMED",
    "REASON_UNSUPPORTED",
    "CommandResult",
    "LinkInfo",
    "LinkCounters",
    "TofSample",
    "ImuSample",
    "StatusSample",
    "Sample",
    "BootSeen",
    "Connecting",
    "Ready",
    "Lost",
    "Closed",
    "CommandDone",
    "Event",
    "StateChange",
    "STATE_CHANGES",
]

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
        Protocol version of the firmware (== :data:`softtwin.serial.protocol.PROTOCOL_VERSION`).
    fw_version : str
    modules : int
    actuators : tuple of int
        Actuator count per module.
    pulse_max_s : float [s]
    fill_max_s : float [s]
    watchdog_s : float [s]
    reset_cause : str or None
        From the ``BOOT`` frame, when one was seen.
    limits : softtwin.serial.protocol.RobotLimits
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
    """Counters of a link (a snapshot is returned by the drivers' ``counters``).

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
        Samples dropped from the driver's full telemetry queue.
    callback_errors : int
        Exceptions raised by the driver's telemetry or state callbacks (logged, swallowed).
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

    def copy(self) -> LinkCounters:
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
        :class:`softtwin.serial.protocol.TofStatus`.
    t_s : float [s]
        Sample time on the firmware clock (unwrapped; for legacy: host time).
    host_t_s : float [s]
        Host time when the frame arrived (``time.monotonic()``; virtual time on the twin).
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
        :class:`softtwin.serial.protocol.ImuStatus`.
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
    faults : softtwin.serial.protocol.Fault
    valves : str
        One of ``-IV`` per actuator, all modules in order.
    fills_s : tuple of float [s]
        Cumulative inflation per actuator, shape (total actuators,).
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


@dataclass(frozen=True, slots=True)
class BootSeen:
    """The board sent ``BOOT``: it (re)started and forgot everything.

    Attributes
    ----------
    reset_cause : str
        One of :data:`softtwin.serial.protocol.RESET_CAUSES`.
    fw_version : str
    host_t_s : float [s]
        Host time of arrival.
    """

    reset_cause: str
    fw_version: str
    host_t_s: float


@dataclass(frozen=True, slots=True)
class Connecting:
    """State change to ``connecting``: waiting for ``BOOT``, or ``HELLO`` sent.

    Attributes
    ----------
    boot_seen : bool
        True when a ``BOOT`` is already known (the handshake starts at once).
    """

    state: ClassVar[str] = CONNECTING
    boot_seen: bool = False


@dataclass(frozen=True, slots=True)
class Ready:
    """State change to ``ready``: ``VER`` answered the last ``HELLO`` and was accepted.

    Attributes
    ----------
    info : LinkInfo
    reconnected : bool
        True when the session was ready before (a reconnection).
    """

    state: ClassVar[str] = READY
    info: LinkInfo
    reconnected: bool = False


@dataclass(frozen=True, slots=True)
class Lost:
    """State change to ``lost``; pending commands failed with ``"link lost"`` just before.

    Attributes
    ----------
    reason : str
        Why (``"board reset (EXT)"``, ``"silence: ..."``, ``"no VER answer to 3 HELLO"``, an
        incompatible firmware, the driver's I/O error).
    fatal : bool
        True for an incompatible firmware (protocol version, watchdog): do not reconnect.
    board_reset : bool
        True when a ``BOOT`` caused it; the session then reconnects at once (a
        :class:`Connecting` event follows).
    """

    state: ClassVar[str] = LOST
    reason: str
    fatal: bool = False
    board_reset: bool = False


@dataclass(frozen=True, slots=True)
class Closed:
    """State change to ``closed`` (final)."""

    state: ClassVar[str] = CLOSED


@dataclass(frozen=True, slots=True, eq=False)
class CommandDone:
    """A command sent earlier has its outcome (ACK, NAK, time-out, loss, close).

    Attributes
    ----------
    command : PendingCommand
        The handle :meth:`HostSession.command` returned (its ``result`` is now set).
    result : CommandResult
    """

    command: PendingCommand
    result: CommandResult


StateChange = Connecting | Ready | Lost | Closed
#: The event classes that change ``state`` (for ``isinstance``).
STATE_CHANGES = (Connecting, Ready, Lost, Closed)
Event = TofSample | ImuSample | StatusSample | BootSeen | Connecting | Ready | Lost | Closed | CommandDone
