"""Serial protocol v1 between the host and the robot's firmware (or the digital twin).

The grammar is defined in ``protocol/serial/README.md``; this module is its Python
implementation, checked by the shared vectors in ``protocol/serial/vectors.json``.

Layers, each usable on its own:

1. Framing: :func:`crc16`, :func:`encode`, :func:`seal`, :class:`LineAssembler` (bytes -> lines,
   bounded) and :func:`parse_line` (line -> :class:`Frame`, or :class:`FrameError` with one of
   the framing reasons :data:`TOO_LONG`, :data:`NON_PRINTABLE`, :data:`NO_CHECKSUM`,
   :data:`BAD_CHECKSUM_FORMAT`, :data:`BAD_CHECKSUM`, :data:`GRAMMAR`).
2. Typed frames: one frozen dataclass per verb of both directions, fields in wire units
   (``ms``, ``mm``, ``cdeg``) with SI properties (``duration_s``, ``distance_m``, ``roll_rad``).
3. Semantics: :func:`decode_command` (host -> firmware frame -> command or
   :class:`Refusal` with a NAK reason, given the robot's :class:`RobotLimits`),
   :func:`decode_firmware` (firmware -> host frame -> typed frame, or :class:`FrameError`),
   :class:`SeqWindow` (the firmware's sequence window) and :class:`CommandGate` (the
   firmware's stateless-of-hardware answer logic: window, latched faults, refusals),
   shared by the firmware emulator and the tests.

Everything here is pure (no I/O, no clock) and thread-agnostic.
"""

from __future__ import annotations

import binascii
import enum
import math
import re
from collections.abc import Callable
from dataclasses import dataclass
from typing import ClassVar

__all__ = [
    # constants
    "PROTOCOL_VERSION",
    "MAX_LINE",
    "MAX_FIELD",
    "SEQ_MOD",
    "SEQ_WINDOW",
    "VENT_RATIO",
    "DEFAULT_PULSE_MAX_MS",
    "DEFAULT_FILL_MAX_MS",
    "DEFAULT_WATCHDOG_MS",
    "RATE_MIN_HZ",
    "RATE_MAX_HZ",
    "DEFAULT_RATE_HZ",
    "T_MS_MOD",
    "TOO_LONG",
    "NON_PRINTABLE",
    "NO_CHECKSUM",
    "BAD_CHECKSUM_FORMAT",
    "BAD_CHECKSUM",
    "GRAMMAR",
    "FRAMING_REASONS",
    "UNKNOWN",
    "SYNTAX",
    "RANGE",
    "LIMIT",
    "FAULT",
    "STALE",
    "NAK_REASONS",
    "Fault",
    "FAULT_ESTOP",
    "FAULT_ESTOP_INPUT",
    "FAULT_WATCHDOG",
    "FAULT_SENSOR",
    "FAULT_FILL_LIMIT",
    "TofStatus",
    "ImuStatus",
    "RESET_CAUSES",
    "VALVE_CLOSED",
    "VALVE_INFLATING",
    "VALVE_VENTING",
    "HOST_VERBS",
    "FIRMWARE_VERBS",
    # framing
    "crc16",
    "seal",
    "encode",
    "Frame",
    "FrameError",
    "parse_line",
    "LineAssembler",
    # typed frames
    "HelloFrame",
    "HbFrame",
    "InfFrame",
    "VntFrame",
    "CloseFrame",
    "EstopFrame",
    "ResetFrame",
    "RateFrame",
    "BootFrame",
    "VerFrame",
    "AckFrame",
    "NakFrame",
    "TofFrame",
    "ImuFrame",
    "StaFrame",
    "Command",
    "FirmwareFrame",
    "HOST_FRAME_TYPES",
    "FIRMWARE_FRAME_TYPES",
    # semantics
    "RobotLimits",
    "Refusal",
    "decode_command",
    "decode_firmware",
    "decode_frame",
    "SeqWindow",
    "NEW",
    "DUPLICATE",
    "SeqGapCounter",
    "seq_next",
    "seq_delta",
    "Answer",
    "CommandGate",
]

# --------------------------------------------------------------------------- constants

PROTOCOL_VERSION = 1
#: Longest line in bytes, every byte counted (a CR before the LF included).
MAX_LINE = 255
#: Longest field in characters.
MAX_FIELD = 160
SEQ_MOD = 65536
#: A host seq is new when 1 <= (seq - last) mod 65536 <= SEQ_WINDOW.
SEQ_WINDOW = 32767
#: Venting is this many times slower than filling on PETER (fill accounting, legacy quirk): the
#: firmware's fill counter drops by 1/VENT_RATIO ms per ms of venting, and the upstream protocol's
#: vent command for N ms of cumulative inflation opens the vent for VENT_RATIO N ms
#: (protocol/serial/README.md; firmware/include/softtwin/config.h keeps it as 7/2). The one
#: definition in Python: the controller, the twin's firmware, the legacy link and the PETER
#: data parsers import it from here.
VENT_RATIO = 3.5
DEFAULT_PULSE_MAX_MS = 2000
DEFAULT_FILL_MAX_MS = 6000
DEFAULT_WATCHDOG_MS = 300
RATE_MIN_HZ = 1
RATE_MAX_HZ = 100
DEFAULT_RATE_HZ = 50
#: The firmware clock ``t_ms`` is an unsigned 32-bit count of ms: it wraps at this value.
T_MS_MOD = 1 << 32

# Framing reasons (FrameError.reason): the first failing check, in this order.
TOO_LONG = "TOO_LONG"
NON_PRINTABLE = "NON_PRINTABLE"
NO_CHECKSUM = "NO_CHECKSUM"
BAD_CHECKSUM_FORMAT = "BAD_CHECKSUM_FORMAT"
BAD_CHECKSUM = "BAD_CHECKSUM"
GRAMMAR = "GRAMMAR"
FRAMING_REASONS = (TOO_LONG, NON_PRINTABLE, NO_CHECKSUM, BAD_CHECKSUM_FORMAT, BAD_CHECKSUM, GRAMMAR)

# Refusal reasons (NAK), also used by decode_firmware's FrameError for semantic errors.
UNKNOWN = "UNKNOWN"
SYNTAX = "SYNTAX"
RANGE = "RANGE"
LIMIT = "LIMIT"
FAULT = "FAULT"
STALE = "STALE"
NAK_REASONS = (UNKNOWN, SYNTAX, RANGE, LIMIT, FAULT, STALE)


class Fault(enum.IntFlag):
    """Bits of ``STA faults``."""

    ESTOP = 0x1  #: latched by ESTOP or the emergency-stop input; cleared by RESET
    ESTOP_INPUT = 0x2  #: the emergency-stop input is pressed now
    WATCHDOG = 0x4  #: no valid host frame for watchdog_ms; all valves closed
    SENSOR = 0x8  #: at least one TOF or IMU is not OK
    FILL_LIMIT = 0x10  #: at least one actuator reached fill_max_ms


FAULT_ESTOP = Fault.ESTOP
FAULT_ESTOP_INPUT = Fault.ESTOP_INPUT
FAULT_WATCHDOG = Fault.WATCHDOG
FAULT_SENSOR = Fault.SENSOR
FAULT_FILL_LIMIT = Fault.FILL_LIMIT
_FAULT_ALL = 0x1F


class TofStatus(enum.IntEnum):
    """``TOF status`` codes."""

    OK = 0
    NO_SENSOR = 1
    TIMEOUT = 2
    OUT_OF_RANGE = 3
    SIGNAL = 4


class ImuStatus(enum.IntEnum):
    """``IMU status`` codes."""

    OK = 0
    NO_SENSOR = 1
    TIMEOUT = 2


RESET_CAUSES = ("POWER", "EXT", "WDT", "BOD", "OTHER")
VALVE_CLOSED = "-"
VALVE_INFLATING = "I"
VALVE_VENTING = "V"

HOST_VERBS = ("HELLO", "HB", "INF", "VNT", "CLOSE", "ESTOP", "RESET", "RATE")
FIRMWARE_VERBS = ("BOOT", "VER", "ACK", "NAK", "TOF", "IMU", "STA")

_U16 = 0xFFFF
_U32 = 0xFFFFFFFF

# --------------------------------------------------------------------------- framing

_PRINTABLE = bytes(range(0x20, 0x7F))
_CRC_RE = re.compile(rb"[0-9A-F]{4}")
_VERB_RE = re.compile(r"[A-Z]{2,5}")
_SEQ_RE = re.compile(r"0|[1-9][0-9]{0,4}")
_FIELD_RE = re.compile(r"[\x21-\x29\x2B-\x7E]{1,%d}" % MAX_FIELD)
_BODY_RE = re.compile(rb"([A-Z]{2,5}) (0|[1-9][0-9]{0,4})((?: [\x21-\x29\x2B-\x7E]{1,%d})*)" % MAX_FIELD)
_INT_RE = re.compile(r"0|-?[1-9][0-9]*")
_HEX_RE = re.compile(r"[0-9A-F]{1,4}")
_VALVES_RE = re.compile(r"[-IV]+")


def crc16(data: bytes) -> int:
    """CRC-16/CCITT-FALSE: polynomial 0x1021, init 0xFFFF, no reflection, no final XOR.

    Parameters
    ----------
    data : bytes
        The bytes to check (for a frame: its body, up to but not including ``*``).

    Returns
    -------
    int
        The CRC, 0..0xFFFF. ``crc16(b"123456789") == 0x29B1``.
    """
    return binascii.crc_hqx(bytes(data), 0xFFFF)


def seal(body: str | bytes) -> bytes:
    """Append ``*CRC`` and LF to a body, without checking anything (for tests and vectors).

    Parameters
    ----------
    body : str or bytes
        The body; a str is encoded as latin-1 so that any byte can be produced.

    Returns
    -------
    bytes
        ``body + b"*" + CRC as 4 upper-case hex digits + b"\\n"``.
    """
    raw = body.encode("latin-1") if isinstance(body, str) else bytes(body)
    return raw + b"*%04X\n" % crc16(raw)


def encode(verb: str, seq: int, *fields: object) -> bytes:
    """Build one complete line: ``verb seq field... *CRC LF``.

    Parameters
    ----------
    verb : str
        2 to 5 upper-case letters.
    seq : int
        Sequence number, 0..65535.
    *fields : int or str
        Fields; ints are written in decimal, strs as they are (1..160 printable characters,
        no space, no ``*``).

    Returns
    -------
    bytes
        The line, at most :data:`MAX_LINE` bytes including its LF.

    Raises
    ------
    ValueError
        If the verb, the seq, a field or the resulting length breaks the grammar.
    """
    if not isinstance(verb, str) or not _VERB_RE.fullmatch(verb):
        raise ValueError(f"encode: verb {verb!r} is not 2 to 5 upper-case letters")
    if isinstance(seq, bool) or not isinstance(seq, int) or not 0 <= seq <= _U16:
        raise ValueError(f"encode: seq {seq!r} of {verb} is not an integer in 0..65535")
    parts = [verb, str(seq)]
    for i, f in enumerate(fields):
        if isinstance(f, bool):
            raise ValueError(f"encode: field {i} of {verb} is a bool; use 0 or 1")
        text = str(f) if isinstance(f, int) else f
        if not isinstance(text, str) or not _FIELD_RE.fullmatch(text):
            raise ValueError(
                f"encode: field {i} of {verb} ({f!r}) is not 1..{MAX_FIELD} printable ASCII "
                "characters without space or '*'"
            )
        parts.append(text)
    line = seal(" ".join(parts))
    if len(line) > MAX_LINE:
        raise ValueError(f"encode: {verb} line is {len(line)} bytes, more than {MAX_LINE}")
    return line


class FrameError(ValueError):
    """A line that must be dropped (framing) or a frame that makes no sense (semantics).

    The parameters are kept as attributes of the same names.

    Parameters
    ----------
    reason : str
        A framing reason (:data:`FRAMING_REASONS`) or, from :func:`decode_firmware`,
        :data:`UNKNOWN`, :data:`SYNTAX` or :data:`RANGE`.
    line : bytes or None
        The offending line (possibly truncated to 200 bytes in the message, never in the
        attribute; None: ``b""``).
    detail : str
        What is wrong and where.
    """

    def __init__(self, reason: str, line: bytes | None, detail: str = "") -> None:
        self.reason = reason
        self.line = bytes(line) if line is not None else b""
        self.detail = detail
        shown = self.line if len(self.line) <= 200 else self.line[:200] + b"..."
        super().__init__(f"{reason}: {detail} in line {shown!r}" if detail else f"{reason} in line {shown!r}")

    def __reduce__(self):  # picklable despite the custom __init__
        return (type(self), (self.reason, self.line, self.detail))


@dataclass(frozen=True, slots=True)
class Frame:
    """A checked line: grammar and CRC correct, fields still text.

    Attributes
    ----------
    verb : str
    seq : int
        0..65535.
    fields : tuple of str
    """

    verb: str
    seq: int
    fields: tuple[str, ...] = ()

    def encode(self) -> bytes:
        """The line of this frame (with CRC and LF)."""
        return encode(self.verb, self.seq, *self.fields)


def parse_line(line: bytes) -> Frame:
    """Check one line and split it into a :class:`Frame`.

    The checks run in the order of the README, the first failing one names the reason:
    length (:data:`TOO_LONG`), bytes outside 0x20..0x7E (:data:`NON_PRINTABLE`), no ``*``
    (:data:`NO_CHECKSUM`), not 4 upper-case hex digits after the last ``*``
    (:data:`BAD_CHECKSUM_FORMAT`), CRC mismatch (:data:`BAD_CHECKSUM`), body grammar
    (:data:`GRAMMAR`).

    Parameters
    ----------
    line : bytes
        One line with its terminator (LF or CRLF) as :class:`LineAssembler` yields it; a line
        without terminator is checked as if it ended in LF.

    Returns
    -------
    Frame

    Raises
    ------
    FrameError
        With the reason of the first failing check.
    TypeError
        If ``line`` is not bytes-like.
    """
    if not isinstance(line, (bytes, bytearray, memoryview)):
        raise TypeError(f"parse_line expects bytes, got {type(line).__name__}")
    line = bytes(line)
    if line.endswith(b"\n"):
        content, total = line[:-1], len(line)
    else:
        content, total = line, len(line) + 1
    if total > MAX_LINE:
        raise FrameError(TOO_LONG, line, f"{total} bytes, at most {MAX_LINE}")
    if content.endswith(b"\r"):
        content = content[:-1]
    bad = content.translate(None, _PRINTABLE)
    if bad:
        pos = next(i for i, b in enumerate(content) if not 0x20 <= b <= 0x7E)
        raise FrameError(NON_PRINTABLE, line, f"byte 0x{content[pos]:02X} at offset {pos}")
    star = content.rfind(b"*")
    if star < 0:
        raise FrameError(NO_CHECKSUM, line, "no '*' before the checksum")
    crc_txt = content[star + 1 :]
    if not _CRC_RE.fullmatch(crc_txt):
        raise FrameError(
            BAD_CHECKSUM_FORMAT, line, f"checksum {crc_txt.decode('ascii')!r} is not 4 upper-case hex digits"
        )
    body = content[:star]
    got, want = int(crc_txt, 16), crc16(body)
    if got != want:
        raise FrameError(BAD_CHECKSUM, line, f"checksum {got:04X}, body gives {want:04X}")
    m = _BODY_RE.fullmatch(body)
    if m is None:
        raise FrameError(GRAMMAR, line, _grammar_detail(body))
    seq = int(m.group(2))
    if seq > _U16:
        raise FrameError(GRAMMAR, line, f"seq {seq} above 65535")
    rest = m.group(3)
    fields = tuple(rest[1:].decode("ascii").split(" ")) if rest else ()
    return Frame(m.group(1).decode("ascii"), seq, fields)


def _grammar_detail(body: bytes) -> str:
    text = body.decode("ascii")
    parts = text.split(" ")
    if not _VERB_RE.fullmatch(parts[0]):
        return f"verb {parts[0]!r} is not 2 to 5 upper-case letters"
    if len(parts) < 2 or not _SEQ_RE.fullmatch(parts[1]):
        return f"seq {parts[1] if len(parts) > 1 else ''!r} is not 0..65535 without leading zeros"
    for i, p in enumerate(parts[2:]):
        if not p:
            return f"empty field {i} (double or trailing space)"
        if "*" in p:
            return f"field {i} contains '*'"
        if len(p) > MAX_FIELD:
            return f"field {i} is {len(p)} characters, at most {MAX_FIELD}"
    return "body does not match the grammar"


class LineAssembler:
    """Cut a byte stream into lines, with a bounded buffer.

    A line longer than ``max_line`` bytes (LF included) is dropped whole: the assembler
    discards bytes until the next LF and resynchronises there. At most ``max_line`` bytes are
    ever buffered.

    Parameters
    ----------
    max_line : int
        Longest line in bytes, LF included (default :data:`MAX_LINE`).

    Attributes
    ----------
    oversized : int
        Lines dropped because they were too long (counted once each, when detected).
    lines : int
        Lines returned so far.
    """

    def __init__(self, max_line: int = MAX_LINE) -> None:
        if max_line < 2:
            raise ValueError(f"LineAssembler: max_line {max_line} must be >= 2")
        self.max_line = max_line
        self._buf = bytearray()
        self._discarding = False
        self.oversized = 0
        self.lines = 0

    @property
    def pending(self) -> int:
        """Bytes of an incomplete line held now (0 while discarding)."""
        return len(self._buf)

    @property
    def discarding(self) -> bool:
        """True while the rest of an oversized line is being skipped."""
        return self._discarding

    def reset(self) -> None:
        """Forget any partial line (e.g. after a reconnection)."""
        self._buf.clear()
        self._discarding = False

    def feed(self, data: bytes) -> list[bytes]:
        """Add bytes; return the complete lines they finish, each ending in LF.

        Parameters
        ----------
        data : bytes

        Returns
        -------
        list of bytes
        """
        out: list[bytes] = []
        data = bytes(data)
        start, n = 0, len(data)
        buf, limit = self._buf, self.max_line
        while start < n:
            nl = data.find(b"\n", start)
            if self._discarding:
                if nl < 0:
                    return out
                self._discarding = False
                start = nl + 1
                continue
            if nl < 0:
                chunk_len = n - start
                if len(buf) + chunk_len >= limit:  # cannot fit together with its LF
                    buf.clear()
                    self._discarding = True
                    self.oversized += 1
                else:
                    buf += data[start:]
                return out
            if len(buf) + (nl + 1 - start) > limit:
                buf.clear()
                self.oversized += 1
            else:
                buf += data[start : nl + 1]
                out.append(bytes(buf))
                buf.clear()
                self.lines += 1
            start = nl + 1
        return out


# --------------------------------------------------------------------------- helpers


def _int(frame: Frame, i: int, name: str, lo: int | None = None, hi: int | None = None) -> int:
    text = frame.fields[i]
    if not _INT_RE.fullmatch(text):
        raise _Bad(
            SYNTAX, f"{frame.verb} field {i} ({name}) {text!r} is not a decimal integer (no leading zeros, no '+')"
        )
    v = int(text)
    if (lo is not None and v < lo) or (hi is not None and v > hi):
        raise _Bad(RANGE, f"{frame.verb} {name} {v} outside {lo}..{hi}")
    return v


def _int_list(frame: Frame, i: int, name: str, lo: int, hi: int) -> tuple[int, ...]:
    text = frame.fields[i]
    parts = text.split(",")
    if not all(_INT_RE.fullmatch(p) for p in parts):
        raise _Bad(SYNTAX, f"{frame.verb} field {i} ({name}) {text!r} is not a comma list of decimal integers")
    vals = tuple(int(p) for p in parts)
    for v in vals:
        if not lo <= v <= hi:
            raise _Bad(RANGE, f"{frame.verb} {name} value {v} outside {lo}..{hi}")
    return vals


class _Bad(Exception):
    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(detail)
        self.reason = reason
        self.detail = detail


def _count(frame: Frame, n: int) -> None:
    if len(frame.fields) != n:
        raise _Bad(SYNTAX, f"{frame.verb} takes {n} field{'s' if n != 1 else ''} after seq, got {len(frame.fields)}")


# --------------------------------------------------------------------------- typed frames


class _Typed:
    """Mixin of the typed frames: ``VERB``, ``wire_fields()``, ``frame()``, ``encode()``."""

    __slots__ = ()
    VERB: ClassVar[str]
    seq: int

    def wire_fields(self) -> tuple[object, ...]:  # pragma: no cover - overridden
        return ()

    def frame(self) -> Frame:
        """The generic :class:`Frame` of this typed frame."""
        return Frame(self.VERB, self.seq, tuple(str(f) for f in self.wire_fields()))

    def encode(self) -> bytes:
        """The complete line (with CRC and LF)."""
        return encode(self.VERB, self.seq, *self.wire_fields())

    @classmethod
    def _from(cls, frame: Frame):  # pragma: no cover - overridden
        raise NotImplementedError

    @classmethod
    def from_frame(cls, frame: Frame):
        """Build from a generic frame of this verb.

        Host frames are checked for form only (ranges need :class:`RobotLimits`: see
        :func:`decode_command`); firmware frames for form and fixed ranges.

        Raises
        ------
        FrameError
            Reason :data:`UNKNOWN` (other verb), :data:`SYNTAX` or :data:`RANGE`.
        """
        if frame.verb != cls.VERB:
            raise FrameError(UNKNOWN, frame.encode(), f"{frame.verb} is not {cls.VERB}")
        try:
            return cls._from(frame)
        except _Bad as e:
            raise FrameError(e.reason, frame.encode(), e.detail) from None


@dataclass(frozen=True, slots=True)
class _NoFields(_Typed):
    seq: int

    def wire_fields(self) -> tuple[object, ...]:
        return ()

    @classmethod
    def _from(cls, frame: Frame):
        _count(frame, 0)
        return cls(frame.seq)


@dataclass(frozen=True, slots=True)
class HelloFrame(_NoFields):
    """``HELLO seq``: handshake; resets the firmware's sequence window. Answer: ``VER``.

    Attributes
    ----------
    seq : int
        sequence number of the frame, 0..65535.
    """

    VERB: ClassVar[str] = "HELLO"


@dataclass(frozen=True, slots=True)
class HbFrame(_NoFields):
    """``HB seq``: heartbeat, feeds the watchdog. Never answered.

    Attributes
    ----------
    seq : int
        sequence number of the frame, 0..65535.
    """

    VERB: ClassVar[str] = "HB"


@dataclass(frozen=True, slots=True)
class CloseFrame(_NoFields):
    """``CLOSE seq``: close every valve now (hold the air).

    Attributes
    ----------
    seq : int
        sequence number of the frame, 0..65535.
    """

    VERB: ClassVar[str] = "CLOSE"


@dataclass(frozen=True, slots=True)
class EstopFrame(_NoFields):
    """``ESTOP seq``: vent everything for pulse_max_ms and latch fault ESTOP.

    Attributes
    ----------
    seq : int
        sequence number of the frame, 0..65535.
    """

    VERB: ClassVar[str] = "ESTOP"


@dataclass(frozen=True, slots=True)
class ResetFrame(_NoFields):
    """``RESET seq``: clear latched faults whose cause is gone.

    Attributes
    ----------
    seq : int
        sequence number of the frame, 0..65535.
    """

    VERB: ClassVar[str] = "RESET"


def _ms_from_s(duration_s: float, what: str) -> int:
    if not isinstance(duration_s, (int, float)) or not math.isfinite(duration_s):
        raise ValueError(f"{what}: duration_s {duration_s!r} is not a finite number [s]")
    return int(round(duration_s * 1000.0))


@dataclass(frozen=True, slots=True)
class _Pulse(_Typed):
    seq: int
    module: int
    actuator: int
    ms: int

    @property
    def duration_s(self) -> float:
        """Pulse length [s]."""
        return self.ms / 1000.0

    @classmethod
    def from_si(cls, seq: int, module: int, actuator: int, duration_s: float):
        """Build from a duration in seconds, rounded to the nearest ms.

        Parameters
        ----------
        seq : int
        module : int
            1-based module index.
        actuator : int
            0-based actuator index within the module.
        duration_s : float [s]
        """
        return cls(seq, module, actuator, _ms_from_s(duration_s, cls.VERB))

    def wire_fields(self) -> tuple[object, ...]:
        return (self.module, self.actuator, self.ms)

    @classmethod
    def _from(cls, frame: Frame):
        _count(frame, 3)
        return cls(frame.seq, _int(frame, 0, "module"), _int(frame, 1, "actuator"), _int(frame, 2, "ms"))


@dataclass(frozen=True, slots=True)
class InfFrame(_Pulse):
    """``INF seq module actuator ms``: open the inflate valve for ``ms`` [ms].

    Attributes
    ----------
    seq : int
        sequence number of the frame, 0..65535.
    module : int
        1-based module index.
    actuator : int
        0-based actuator index within the module.
    ms : int [ms]
        pulse length, 1..pulse_max_ms.
    """

    VERB: ClassVar[str] = "INF"


@dataclass(frozen=True, slots=True)
class VntFrame(_Pulse):
    """``VNT seq module actuator ms``: open the vent valve for ``ms`` [ms].

    Attributes
    ----------
    seq : int
        sequence number of the frame, 0..65535.
    module : int
        1-based module index.
    actuator : int
        0-based actuator index within the module.
    ms : int [ms]
        pulse length, 1..pulse_max_ms.
    """

    VERB: ClassVar[str] = "VNT"


@dataclass(frozen=True, slots=True)
class RateFrame(_Typed):
    """``RATE seq hz``: telemetry rate of STA and IMU frames.

    Attributes
    ----------
    seq : int
        sequence number of the frame, 0..65535.
    hz : int [Hz]
        the rate, 1..100.
    """

    VERB: ClassVar[str] = "RATE"
    seq: int
    hz: int

    @property
    def period_s(self) -> float:
        """Telemetry period [s]."""
        return 1.0 / self.hz

    def wire_fields(self) -> tuple[object, ...]:
        return (self.hz,)

    @classmethod
    def _from(cls, frame: Frame):
        _count(frame, 1)
        return cls(frame.seq, _int(frame, 0, "hz"))


@dataclass(frozen=True, slots=True)
class BootFrame(_Typed):
    """``BOOT seq fw_version reset_cause``: sent once after a reset.

    Attributes
    ----------
    seq : int
        sequence number of the frame, 0..65535.
    fw_version : str
        firmware version.
    reset_cause : str
        one of :data:`RESET_CAUSES`.
    """

    VERB: ClassVar[str] = "BOOT"
    seq: int
    fw_version: str
    reset_cause: str

    def wire_fields(self) -> tuple[object, ...]:
        return (self.fw_version, self.reset_cause)

    @classmethod
    def _from(cls, frame: Frame):
        _count(frame, 2)
        cause = frame.fields[1]
        if cause not in RESET_CAUSES:
            raise _Bad(RANGE, f"BOOT reset_cause {cause!r} not one of {', '.join(RESET_CAUSES)}")
        return cls(frame.seq, frame.fields[0], cause)


@dataclass(frozen=True, slots=True)
class VerFrame(_Typed):
    """``VER seq ref proto fw_version modules actuators pulse_max_ms fill_max_ms watchdog_ms``.

    The answer to ``HELLO``: the protocol and the limits the firmware enforces
    (:attr:`limits`).

    Attributes
    ----------
    seq : int
        sequence number of the frame, 0..65535.
    ref : int
        seq of the ``HELLO`` answered.
    proto : int
        protocol version (:data:`PROTOCOL_VERSION`).
    fw_version : str
        firmware version.
    modules : int
        number of modules.
    actuators : tuple of int, (modules,)
        actuator count of each module.
    pulse_max_ms, fill_max_ms, watchdog_ms : int [ms]
        longest pulse, cumulative inflation limit per actuator, watchdog period.
    """

    VERB: ClassVar[str] = "VER"
    seq: int
    ref: int
    proto: int
    fw_version: str
    modules: int
    actuators: tuple[int, ...]
    pulse_max_ms: int
    fill_max_ms: int
    watchdog_ms: int

    @property
    def pulse_max_s(self) -> float:
        """Longest pulse [s]."""
        return self.pulse_max_ms / 1000.0

    @property
    def fill_max_s(self) -> float:
        """Cumulative inflation limit per actuator [s]."""
        return self.fill_max_ms / 1000.0

    @property
    def watchdog_s(self) -> float:
        """Watchdog period [s]."""
        return self.watchdog_ms / 1000.0

    @property
    def limits(self) -> RobotLimits:
        """The robot limits announced by this frame."""
        return RobotLimits(self.modules, self.actuators, self.pulse_max_ms, self.fill_max_ms, self.watchdog_ms)

    def wire_fields(self) -> tuple[object, ...]:
        return (
            self.ref,
            self.proto,
            self.fw_version,
            self.modules,
            ",".join(str(a) for a in self.actuators),
            self.pulse_max_ms,
            self.fill_max_ms,
            self.watchdog_ms,
        )

    @classmethod
    def _from(cls, frame: Frame):
        _count(frame, 8)
        ref = _int(frame, 0, "ref", 0, _U16)
        proto = _int(frame, 1, "proto", 0, _U16)
        modules = _int(frame, 3, "modules", 1, 255)
        acts = _int_list(frame, 4, "actuators", 3, 255)
        if len(acts) != modules:
            raise _Bad(SYNTAX, f"VER lists {len(acts)} actuator counts for {modules} modules")
        return cls(
            frame.seq,
            ref,
            proto,
            frame.fields[2],
            modules,
            acts,
            _int(frame, 5, "pulse_max_ms", 1, _U32),
            _int(frame, 6, "fill_max_ms", 1, _U32),
            _int(frame, 7, "watchdog_ms", 1, _U32),
        )


@dataclass(frozen=True, slots=True)
class AckFrame(_Typed):
    """``ACK seq ref``: host command ``ref`` accepted.

    Attributes
    ----------
    seq : int
        sequence number of the frame, 0..65535.
    ref : int
        seq of the host command accepted.
    """

    VERB: ClassVar[str] = "ACK"
    seq: int
    ref: int

    def wire_fields(self) -> tuple[object, ...]:
        return (self.ref,)

    @classmethod
    def _from(cls, frame: Frame):
        _count(frame, 1)
        return cls(frame.seq, _int(frame, 0, "ref", 0, _U16))


@dataclass(frozen=True, slots=True)
class NakFrame(_Typed):
    """``NAK seq ref reason``: host command ``ref`` refused.

    Attributes
    ----------
    seq : int
        sequence number of the frame, 0..65535.
    ref : int
        seq of the host command refused.
    reason : str
        one of :data:`NAK_REASONS`.
    """

    VERB: ClassVar[str] = "NAK"
    seq: int
    ref: int
    reason: str

    def wire_fields(self) -> tuple[object, ...]:
        return (self.ref, self.reason)

    @classmethod
    def _from(cls, frame: Frame):
        _count(frame, 2)
        ref = _int(frame, 0, "ref", 0, _U16)
        if frame.fields[1] not in NAK_REASONS:
            raise _Bad(RANGE, f"NAK reason {frame.fields[1]!r} not one of {', '.join(NAK_REASONS)}")
        return cls(frame.seq, ref, frame.fields[1])


@dataclass(frozen=True, slots=True)
class TofFrame(_Typed):
    """``TOF seq t_ms module mm status``: one TOF reading sampled at firmware time t_ms.

    Attributes
    ----------
    seq : int
        sequence number of the frame, 0..65535.
    t_ms : int [ms]
        sample time on the firmware clock (wraps at 2**32).
    module : int
        1-based module index.
    mm : int [mm]
        the distance read.
    status : int
        :class:`TofStatus` (0: OK).
    """

    VERB: ClassVar[str] = "TOF"
    seq: int
    t_ms: int
    module: int
    mm: int
    status: int

    @property
    def ok(self) -> bool:
        """True when the reading is valid (status 0)."""
        return self.status == TofStatus.OK

    @property
    def distance_m(self) -> float | None:
        """The reading [m], or None when the status is not OK."""
        return self.mm / 1000.0 if self.status == TofStatus.OK else None

    @property
    def t_s(self) -> float:
        """Sample time on the firmware clock [s] (not unwrapped)."""
        return self.t_ms / 1000.0

    def wire_fields(self) -> tuple[object, ...]:
        return (self.t_ms, self.module, self.mm, self.status)

    @classmethod
    def _from(cls, frame: Frame):
        _count(frame, 4)
        return cls(
            frame.seq,
            _int(frame, 0, "t_ms", 0, _U32),
            _int(frame, 1, "module", 1, 255),
            _int(frame, 2, "mm", 0, _U16),
            _int(frame, 3, "status", 0, 4),
        )


@dataclass(frozen=True, slots=True)
class ImuFrame(_Typed):
    """``IMU seq t_ms module roll_cdeg pitch_cdeg calib status``.

    Roll and pitch as in docs/design.md: n = Rx(roll) Ry(pitch) e_z, in centidegrees.

    Attributes
    ----------
    seq : int
        sequence number of the frame, 0..65535.
    t_ms : int [ms]
        sample time on the firmware clock (wraps at 2**32).
    module : int
        1-based module index.
    roll_cdeg, pitch_cdeg : int [0.01 deg]
        the angles, -18000..18000.
    calib : int
        BNO055 calibration level, 0..3.
    status : int
        :class:`ImuStatus` (0: OK).
    """

    VERB: ClassVar[str] = "IMU"
    seq: int
    t_ms: int
    module: int
    roll_cdeg: int
    pitch_cdeg: int
    calib: int
    status: int

    @property
    def ok(self) -> bool:
        """True when the reading is valid (status 0)."""
        return self.status == ImuStatus.OK

    @property
    def roll_rad(self) -> float:
        """Roll [rad]."""
        return math.radians(self.roll_cdeg / 100.0)

    @property
    def pitch_rad(self) -> float:
        """Pitch [rad]."""
        return math.radians(self.pitch_cdeg / 100.0)

    @property
    def t_s(self) -> float:
        """Sample time on the firmware clock [s] (not unwrapped)."""
        return self.t_ms / 1000.0

    @classmethod
    def from_si(
        cls, seq: int, t_s: float, module: int, roll_rad: float, pitch_rad: float, calib: int = 3, status: int = 0
    ) -> ImuFrame:
        """Build from SI values (for emulators), rounded to the wire's units.

        Parameters
        ----------
        seq : int
            sequence number of the frame.
        t_s : float [s]
            sample time on the firmware clock (wrapped to 2**32 ms).
        module : int
            1-based module index.
        roll_rad, pitch_rad : float [rad]
            the angles.
        calib : int
            calibration level, 0..3.
        status : int
            :class:`ImuStatus` (0: OK).
        """
        return cls(
            seq,
            int(round(t_s * 1000.0)) % T_MS_MOD,
            module,
            int(round(math.degrees(roll_rad) * 100.0)),
            int(round(math.degrees(pitch_rad) * 100.0)),
            calib,
            status,
        )

    def wire_fields(self) -> tuple[object, ...]:
        return (self.t_ms, self.module, self.roll_cdeg, self.pitch_cdeg, self.calib, self.status)

    @classmethod
    def _from(cls, frame: Frame):
        _count(frame, 6)
        return cls(
            frame.seq,
            _int(frame, 0, "t_ms", 0, _U32),
            _int(frame, 1, "module", 1, 255),
            _int(frame, 2, "roll_cdeg", -18000, 18000),
            _int(frame, 3, "pitch_cdeg", -18000, 18000),
            _int(frame, 4, "calib", 0, 3),
            _int(frame, 5, "status", 0, 2),
        )


@dataclass(frozen=True, slots=True)
class StaFrame(_Typed):
    """``STA seq t_ms faults valves fills rx_bad``: status at the telemetry rate.

    Attributes
    ----------
    seq : int
        sequence number of the frame, 0..65535.
    t_ms : int [ms]
        sample time on the firmware clock (wraps at 2**32).
    faults : int
        :class:`Fault` bit mask (hex on the wire).
    valves : str, (n_actuators,)
        one of ``-IV`` (closed, inflating, venting) per actuator.
    fills : tuple of int, (n_actuators,) [ms]
        cumulative inflation per actuator.
    rx_bad : int
        host lines dropped (framing) since boot.
    """

    VERB: ClassVar[str] = "STA"
    seq: int
    t_ms: int
    faults: int
    valves: str
    fills: tuple[int, ...]
    rx_bad: int

    @property
    def fault_flags(self) -> Fault:
        """The faults as :class:`Fault` flags."""
        return Fault(self.faults & _FAULT_ALL)

    @property
    def fills_s(self) -> tuple[float, ...]:
        """Cumulative inflation per actuator [s]."""
        return tuple(f / 1000.0 for f in self.fills)

    @property
    def t_s(self) -> float:
        """Sample time on the firmware clock [s] (not unwrapped)."""
        return self.t_ms / 1000.0

    def wire_fields(self) -> tuple[object, ...]:
        return (self.t_ms, f"{self.faults:X}", self.valves, ",".join(map(str, self.fills)), self.rx_bad)

    @classmethod
    def _from(cls, frame: Frame):
        _count(frame, 5)
        t_ms = _int(frame, 0, "t_ms", 0, _U32)
        if not _HEX_RE.fullmatch(frame.fields[1]):
            raise _Bad(SYNTAX, f"STA faults {frame.fields[1]!r} is not 1-4 upper-case hex digits")
        valves = frame.fields[2]
        if not _VALVES_RE.fullmatch(valves):
            raise _Bad(SYNTAX, f"STA valves {valves!r} is not made of '-', 'I', 'V'")
        fills = _int_list(frame, 3, "fills", 0, _U32)
        if len(fills) != len(valves):
            raise _Bad(SYNTAX, f"STA has {len(valves)} valves but {len(fills)} fills")
        return cls(frame.seq, t_ms, int(frame.fields[1], 16), valves, fills, _int(frame, 4, "rx_bad", 0, _U32))


Command = HelloFrame | HbFrame | InfFrame | VntFrame | CloseFrame | EstopFrame | ResetFrame | RateFrame
FirmwareFrame = BootFrame | VerFrame | AckFrame | NakFrame | TofFrame | ImuFrame | StaFrame
HOST_FRAME_TYPES: dict[str, type[_Typed]] = {
    c.VERB: c for c in (HelloFrame, HbFrame, InfFrame, VntFrame, CloseFrame, EstopFrame, ResetFrame, RateFrame)
}
FIRMWARE_FRAME_TYPES: dict[str, type[_Typed]] = {
    c.VERB: c for c in (BootFrame, VerFrame, AckFrame, NakFrame, TofFrame, ImuFrame, StaFrame)
}


# --------------------------------------------------------------------------- semantics


@dataclass(frozen=True, slots=True)
class RobotLimits:
    """What the firmware announces in ``VER`` and enforces.

    Attributes
    ----------
    modules : int
        Number of modules (numbered from 1).
    actuators : tuple of int
        Actuator count of each module (actuators numbered from 0).
    pulse_max_ms : int [ms]
    fill_max_ms : int [ms]
    watchdog_ms : int [ms]
    """

    modules: int = 2
    actuators: tuple[int, ...] = (3, 3)
    pulse_max_ms: int = DEFAULT_PULSE_MAX_MS
    fill_max_ms: int = DEFAULT_FILL_MAX_MS
    watchdog_ms: int = DEFAULT_WATCHDOG_MS

    def __post_init__(self) -> None:
        object.__setattr__(self, "actuators", tuple(int(a) for a in self.actuators))
        if self.modules < 1 or len(self.actuators) != self.modules:
            raise ValueError(f"RobotLimits: {len(self.actuators)} actuator counts for {self.modules} modules")
        if any(a < 3 for a in self.actuators):
            raise ValueError(f"RobotLimits: actuator counts {self.actuators} must all be >= 3")
        for name in ("pulse_max_ms", "fill_max_ms", "watchdog_ms"):
            if getattr(self, name) < 1:
                raise ValueError(f"RobotLimits: {name} {getattr(self, name)} must be >= 1")

    @property
    def total_actuators(self) -> int:
        """Actuators over all modules."""
        return sum(self.actuators)

    def index(self, module: int, actuator: int) -> int:
        """Flat index (0-based, all modules in order) of an actuator.

        Parameters
        ----------
        module : int
            1-based module index.
        actuator : int
            0-based actuator index within the module.
        """
        return sum(self.actuators[: module - 1]) + actuator

    def check_pulse(self, module: int, actuator: int, ms: int) -> str | None:
        """None when the pulse is in range, else a sentence saying what is out of range.

        Parameters
        ----------
        module : int
            1-based module index.
        actuator : int
            0-based actuator index within the module.
        ms : int [ms]
            pulse length.
        """
        if not 1 <= module <= self.modules:
            return f"module {module} outside 1..{self.modules}"
        n = self.actuators[module - 1]
        if not 0 <= actuator < n:
            return f"actuator {actuator} outside 0..{n - 1} of module {module}"
        if not 1 <= ms <= self.pulse_max_ms:
            return f"pulse {ms} ms outside 1..{self.pulse_max_ms}"
        return None


@dataclass(frozen=True, slots=True)
class Refusal:
    """A host frame the firmware refuses: ``NAK seq ref reason``.

    Attributes
    ----------
    reason : str
        One of :data:`NAK_REASONS`.
    ref : int
        Seq of the refused frame.
    detail : str
        What is wrong (not sent on the wire).
    """

    reason: str
    ref: int
    detail: str = ""


def decode_command(frame: Frame, limits: RobotLimits | None = None) -> Command | Refusal:
    """Check a host -> firmware frame the way the firmware does (stateless part).

    Order: unknown verb (:data:`UNKNOWN`), field count and form (:data:`SYNTAX`), values
    against ``limits`` (:data:`RANGE`). State-dependent refusals (STALE, FAULT, LIMIT) are
    :class:`CommandGate`'s.

    Parameters
    ----------
    frame : Frame
    limits : RobotLimits, optional
        Default: PETER, 2 modules x 3 actuators, 2000 ms pulses.

    Returns
    -------
    Command or Refusal
    """
    limits = limits or RobotLimits()
    cls = HOST_FRAME_TYPES.get(frame.verb)
    if cls is None:
        return Refusal(UNKNOWN, frame.seq, f"unknown verb {frame.verb!r}")
    try:
        cmd = cls._from(frame)
    except _Bad as e:
        return Refusal(e.reason, frame.seq, e.detail)
    if isinstance(cmd, _Pulse):
        why = limits.check_pulse(cmd.module, cmd.actuator, cmd.ms)
        if why:
            return Refusal(RANGE, frame.seq, f"{frame.verb}: {why}")
    elif isinstance(cmd, RateFrame) and not RATE_MIN_HZ <= cmd.hz <= RATE_MAX_HZ:
        return Refusal(RANGE, frame.seq, f"RATE {cmd.hz} Hz outside {RATE_MIN_HZ}..{RATE_MAX_HZ}")
    return cmd


def decode_firmware(frame: Frame) -> FirmwareFrame:
    """Turn a firmware -> host frame into its typed frame.

    Parameters
    ----------
    frame : Frame
        a frame that passed the framing checks (:func:`parse_line`).

    Raises
    ------
    FrameError
        Reason :data:`UNKNOWN` (not a firmware verb), :data:`SYNTAX` (field count or form),
        :data:`RANGE` (a value outside its fixed range).
    """
    cls = FIRMWARE_FRAME_TYPES.get(frame.verb)
    if cls is None:
        raise FrameError(UNKNOWN, frame.encode(), f"{frame.verb} is not a firmware frame")
    return cls.from_frame(frame)


def decode_frame(frame: Frame) -> Command | FirmwareFrame:
    """Typed frame of either direction, checked for form (host ranges need limits).

    Parameters
    ----------
    frame : Frame
        a frame that passed the framing checks (:func:`parse_line`).

    Raises
    ------
    FrameError
        Reason UNKNOWN, SYNTAX or RANGE.
    """
    cls = HOST_FRAME_TYPES.get(frame.verb) or FIRMWARE_FRAME_TYPES.get(frame.verb)
    if cls is None:
        raise FrameError(UNKNOWN, frame.encode(), f"unknown verb {frame.verb!r}")
    return cls.from_frame(frame)


# --------------------------------------------------------------------------- sequence numbers

NEW = "NEW"
DUPLICATE = "DUPLICATE"


def seq_next(seq: int) -> int:
    """The seq after ``seq`` (wraps after 65535).

    Parameters
    ----------
    seq : int
        a sequence number, 0..65535.
    """
    return (seq + 1) % SEQ_MOD


def seq_delta(seq: int, last: int) -> int:
    """``(seq - last) mod 65536``.

    Parameters
    ----------
    seq, last : int
        sequence numbers, 0..65535.
    """
    return (seq - last) % SEQ_MOD


class SeqWindow:
    """The firmware's window on host sequence numbers.

    ``classify(seq)`` relative to ``last``, the seq of the last executed command:
    ``d = (seq - last) mod 65536``; ``1 <= d <= 32767`` is :data:`NEW`, ``d == 0``
    :data:`DUPLICATE`, anything else :data:`STALE`. Before the first ``HELLO`` (``last`` is
    None) every seq is STALE. ``HELLO`` is always accepted: call :meth:`reset`.

    Parameters
    ----------
    last : int or None
        Initial ``last`` (None: no HELLO yet).
    """

    NEW = NEW
    DUPLICATE = DUPLICATE
    STALE = STALE

    def __init__(self, last: int | None = None) -> None:
        self.last = last

    def classify(self, seq: int) -> str:
        """NEW, DUPLICATE or STALE (does not change the window).

        Parameters
        ----------
        seq : int
            the host frame's sequence number.
        """
        if self.last is None:
            return STALE
        d = (seq - self.last) % SEQ_MOD
        if d == 0:
            return DUPLICATE
        return NEW if d <= SEQ_WINDOW else STALE

    def accept(self, seq: int) -> None:
        """Record ``seq`` as the last executed command.

        Parameters
        ----------
        seq : int
            the executed command's sequence number.
        """
        self.last = seq % SEQ_MOD

    def reset(self, seq: int) -> None:
        """``HELLO seq``: restart the window at ``seq``.

        Parameters
        ----------
        seq : int
            the ``HELLO``'s sequence number.
        """
        self.last = seq % SEQ_MOD


class SeqGapCounter:
    """Receiver-side count of frames lost, from gaps in the peer's sequence numbers.

    A jump forward by ``d`` (1 < d <= 32767) counts ``d - 1`` lost frames; a repeat or a
    jump backwards counts nothing (and restarts from there).

    Attributes
    ----------
    lost : int
    """

    def __init__(self) -> None:
        self.last: int | None = None
        self.lost = 0

    def reset(self) -> None:
        """Forget the last seq (after a reconnection or a BOOT)."""
        self.last = None

    def observe(self, seq: int) -> int:
        """Record ``seq``; return how many frames were lost just before it.

        Parameters
        ----------
        seq : int
            the received frame's sequence number.
        """
        gap = 0
        if self.last is not None:
            d = (seq - self.last) % SEQ_MOD
            if 1 < d <= SEQ_WINDOW:
                gap = d - 1
        self.last = seq
        self.lost += gap
        return gap


# --------------------------------------------------------------------------- firmware gate


@dataclass(frozen=True, slots=True)
class Answer:
    """What the firmware answers to one received line.

    Attributes
    ----------
    kind : str
        ``"DROP"`` (framing error: dropped, counted, not answered), ``"NONE"`` (valid, not
        answered: HB), ``"VER"``, ``"ACK"`` or ``"NAK"``.
    ref : int or None
        Seq of the host frame answered.
    reason : str
        NAK reason, or the framing reason for DROP; "" otherwise.
    execute : Command or None
        The command to carry out now (None for duplicates, refusals and drops).
    """

    kind: str
    ref: int | None = None
    reason: str = ""
    execute: Command | None = None

    @property
    def expect(self) -> str:
        """The vectors' notation: ``ACK``, ``NAK RANGE``, ``VER``, ``NONE``, ``DROP``."""
        return f"NAK {self.reason}" if self.kind == "NAK" else self.kind


_FAULT_OK_VERBS = frozenset({"HELLO", "HB", "CLOSE", "ESTOP", "RESET", "RATE"})


class CommandGate:
    """The firmware's decision for each received host line (no valves, no clock).

    Implements framing drops, the sequence window (duplicates answered again, not executed),
    refusal order UNKNOWN, SYNTAX, RANGE, FAULT, LIMIT, the ESTOP latch and RESET. The
    caller executes ``answer.execute``, feeds the watchdog when ``answer.kind != "DROP"``, and
    sends the answer. Used by the firmware emulator and the shared session vectors.

    Parameters
    ----------
    limits : RobotLimits
    fill_ms : callable (module, actuator) -> float, optional
        Current cumulative inflation of an actuator [ms] (default: always 0).
    estop_input : callable () -> bool, optional
        Whether the emergency-stop input is pressed now (default: never).

    Attributes
    ----------
    rx_bad : int
        Lines dropped (framing).
    latched : Fault
        Latched faults (ESTOP).
    """

    def __init__(
        self,
        limits: RobotLimits | None = None,
        fill_ms: Callable[[int, int], float] | None = None,
        estop_input: Callable[[], bool] | None = None,
    ) -> None:
        self.limits = limits or RobotLimits()
        self.window = SeqWindow()
        self._fill_ms = fill_ms or (lambda m, a: 0)
        self._estop_input = estop_input or (lambda: False)
        self._last_answer: Answer | None = None
        self.rx_bad = 0
        self.latched = Fault(0)

    def latch_estop(self) -> None:
        """Latch the ESTOP fault (ESTOP command or emergency-stop input)."""
        self.latched |= Fault.ESTOP

    def handle_line(self, line: bytes) -> Answer:
        """Frame-check ``line`` then :meth:`handle`; framing errors give ``DROP``.

        Parameters
        ----------
        line : bytes
            one received line, with its LF.
        """
        try:
            frame = parse_line(line)
        except FrameError as e:
            self.rx_bad += 1
            return Answer("DROP", None, e.reason)
        return self.handle(frame)

    def handle(self, frame: Frame) -> Answer:
        """Decide the answer to a valid frame.

        Parameters
        ----------
        frame : Frame
            a frame that passed the framing checks.
        """
        if frame.verb == "HB":
            return Answer("NONE", frame.seq)
        if frame.verb == "HELLO":
            cmd = decode_command(frame, self.limits)
            if isinstance(cmd, Refusal):
                return Answer("NAK", frame.seq, cmd.reason)
            self.window.reset(frame.seq)
            self._last_answer = None
            return Answer("VER", frame.seq, "", cmd)
        state = self.window.classify(frame.seq)
        if state == STALE:
            return Answer("NAK", frame.seq, STALE)
        if state == DUPLICATE:
            prev = self._last_answer
            if prev is None:  # the last one was HELLO: nothing to repeat
                return Answer("NAK", frame.seq, STALE)
            return Answer(prev.kind, frame.seq, prev.reason)
        answer = self._decide(frame)
        self.window.accept(frame.seq)
        self._last_answer = answer
        return answer

    def _decide(self, frame: Frame) -> Answer:
        cmd = decode_command(frame, self.limits)
        if isinstance(cmd, Refusal):
            return Answer("NAK", frame.seq, cmd.reason)
        if self.latched & Fault.ESTOP and frame.verb not in _FAULT_OK_VERBS:
            return Answer("NAK", frame.seq, FAULT)
        if isinstance(cmd, InfFrame):
            if self._fill_ms(cmd.module, cmd.actuator) + cmd.ms > self.limits.fill_max_ms:
                return Answer("NAK", frame.seq, LIMIT)
        elif isinstance(cmd, EstopFrame):
            self.latched |= Fault.ESTOP
        elif isinstance(cmd, ResetFrame):
            if self._estop_input():
                return Answer("NAK", frame.seq, FAULT)
            self.latched = Fault(0)
        return Answer("ACK", frame.seq, "", cmd)
