"""Hand-written validation of the client messages of the WebSocket API (protocol/ws/schema.json).

Fast (no schema engine on the hot path) and precise: every refusal names the field, e.g.
``position_mm[2]: must be a number, got str``. The tests check that these checks agree with
``schema.json`` on every example of ``examples.json`` and on systematic mutations of them: a
message the schema refuses is always refused here. The server then applies checks the schema
cannot express (finite, sane ranges, the robot's own platform count, ``robot_from_dict``).

Refusals are :class:`MessageError` with the API's error code:

- ``bad_json``: not JSON text (NaN and Infinity literals are not JSON either);
- ``bad_message``: not an object, no ``type``, a field of the wrong form, an unknown field;
- ``unknown_type``: a ``type`` that is not a client message;
- ``invalid_target``: a ``platform`` or ``position_mm`` of the wrong form (``set_target``,
  ``move``);
- ``invalid_geometry``: the ``robot`` of ``set_geometry`` does not follow the schema.
"""

from __future__ import annotations

import json
import math
from typing import Any

from softtwin.model.robot import SANE_MM

__all__ = [
    "CLIENT_TYPES",
    "SERVER_TYPES",
    "OPERATOR_TYPES",
    "MessageError",
    "parse_json",
    "validate_client_message",
]

#: Client -> server message types.
CLIENT_TYPES = (
    "hello",
    "heartbeat",
    "lease",
    "set_geometry",
    "set_target",
    "move",
    "stop",
    "estop",
    "reset",
    "set_observer",
    "ping",
)
#: Server -> client message types (a client sending one gets ``unknown_type``).
SERVER_TYPES = ("welcome", "robot", "state", "event", "lease_state", "error", "pong")
#: Messages only the lease holder may send.
OPERATOR_TYPES = frozenset({"set_geometry", "set_target", "move", "stop", "reset", "set_observer"})

_MODULE_REQUIRED = ("actuators", "radius_mm", "platform_height_mm", "length_min_mm", "length_max_mm")
_MODULE_KEYS = _MODULE_REQUIRED + ("tof_offset_mm", "imu_frame")


class MessageError(ValueError):
    """A refused client message.

    The parameters are kept as attributes of the same names.

    Parameters
    ----------
    code : str
        The API's error code (``bad_json``, ``bad_message``, ``unknown_type``, ...).
    message : str
        Names the field and what is wrong.
    ref : str or None
        The ``type`` of the refused message, when known.
    """

    def __init__(self, code: str, message: str, ref: str | None = None) -> None:
        super().__init__(message)
        self.code = code
        self.message = message
        self.ref = ref

    def as_message(self) -> dict[str, Any]:
        """The ``error`` message to send."""
        out: dict[str, Any] = {"type": "error", "code": self.code, "message": self.message}
        if self.ref is not None:
            out["ref"] = self.ref
        return out


def _no_constant(name: str):
    raise ValueError(f"{name} is not valid JSON")


def parse_json(text: str | bytes) -> Any:
    """Parse JSON text strictly (no NaN / Infinity); MessageError ``bad_json`` otherwise.

    Parameters
    ----------
    text : str or bytes
        a client's message.
    """
    try:
        return json.loads(text, parse_constant=_no_constant)
    except (ValueError, RecursionError) as exc:
        raise MessageError("bad_json", f"not valid JSON: {exc}") from None


# --- primitive checks (JSON Schema semantics: bool is neither a number nor an integer) ---------


def _kind(v: Any) -> str:
    if v is None:
        return "null"
    if isinstance(v, bool):
        return "boolean"
    if isinstance(v, (int, float)):
        return "number"
    if isinstance(v, str):
        return "string"
    if isinstance(v, list):
        return "array"
    if isinstance(v, dict):
        return "object"
    return type(v).__name__


def is_number(v: Any) -> bool:
    """A JSON Schema ``number`` (not a bool).

    Parameters
    ----------
    v : Any
        a decoded JSON value.
    """
    return isinstance(v, (int, float)) and not isinstance(v, bool)


#: The schema's bound on coordinates and times (``minimum`` / ``maximum`` of ``vec3`` and
#: ``t_ms``): a 400-digit integer is JSON, but no coordinate, time or tolerance.
NUMBER_MAX = 1e15


def _too_large(v: Any) -> bool:
    try:
        return not abs(float(v)) <= NUMBER_MAX
    except OverflowError:
        return True


def _magnitude(v: Any) -> str:
    """``v`` in a few characters (an integer too long to print whole by its digit count)."""
    if isinstance(v, int) and len(str(v)) > 20:
        return f"an integer of {len(str(v))} digits"
    return f"{float(v):.3g}"


def is_integer(v: Any) -> bool:
    """A JSON Schema ``integer``: an int, or a float with an integral value (2020-12).

    Parameters
    ----------
    v : Any
        a decoded JSON value.
    """
    if isinstance(v, bool):
        return False
    if isinstance(v, int):
        return True
    return isinstance(v, float) and math.isfinite(v) and v.is_integer()


class _Checker:
    """Field checks of one message; raises MessageError(code) naming the field."""

    def __init__(self, msg: dict, mtype: str, code: str = "bad_message") -> None:
        self.msg = msg
        self.mtype = mtype
        self.code = code

    def fail(self, field: str, what: str, code: str | None = None):
        raise MessageError(code or self.code, f"{field}: {what}", self.mtype)

    def fields(self, allowed: tuple[str, ...], required: tuple[str, ...] = ()) -> None:
        for key in self.msg:
            if key not in allowed:
                self.fail(key, f"unknown field (known: {', '.join(allowed)})")
        for key in required:
            if key not in self.msg:
                self.fail(key, "missing")

    def string(self, key: str, max_len: int, min_len: int = 0, code: str | None = None) -> None:
        if key not in self.msg:
            return
        v = self.msg[key]
        if not isinstance(v, str):
            self.fail(key, f"must be a string, got {_kind(v)}", code)
        if len(v) > max_len:
            self.fail(key, f"at most {max_len} characters, got {len(v)}", code)
        if len(v) < min_len:
            self.fail(key, f"at least {min_len} character(s)", code)

    def enum(self, key: str, choices: tuple[str, ...]) -> None:
        if key not in self.msg:
            return
        v = self.msg[key]
        if not isinstance(v, str) or v not in choices:
            self.fail(key, f"must be one of {', '.join(choices)}, got {v!r}"[:200])

    def number(self, key: str, *, gt: float | None = None, le: float | None = None) -> None:
        if key not in self.msg:
            return
        v = self.msg[key]
        if not is_number(v):
            self.fail(key, f"must be a number, got {_kind(v)}")
        if _too_large(v):
            self.fail(key, f"must be within +-{NUMBER_MAX:g}, got {_magnitude(v)}")
        if gt is not None and not v > gt:
            self.fail(key, f"must be > {gt:g}, got {v!r}")
        if le is not None and not v <= le:
            self.fail(key, f"must be <= {le:g}, got {v!r}")


def _platform(c: _Checker) -> None:
    if "platform" not in c.msg:
        return
    v = c.msg["platform"]
    if v is None:
        return
    if not is_integer(v) or not 1 <= v <= 200:
        c.fail("platform", f"must be a platform number 1..200 or null (the tip), got {v!r}", "invalid_target")


def _vec3(c: _Checker, key: str, code: str) -> None:
    if key not in c.msg:
        return
    v = c.msg[key]
    if not isinstance(v, list) or len(v) != 3:
        what = f"{_kind(v)}" if not isinstance(v, list) else f"{len(v)} values"
        c.fail(key, f"must be [x, y, z] (3 numbers), got {what}", code)
    for i, x in enumerate(v):
        if not is_number(x):
            c.fail(f"{key}[{i}]", f"must be a number, got {_kind(x)}", code)
        if _too_large(x):
            c.fail(f"{key}[{i}]", f"must be within +-{NUMBER_MAX:g} mm, got {_magnitude(x)}", code)


def _in_range(c: _Checker, where: str, v: Any, key: str) -> None:
    """The schema's (and robot.py's) sane range of a geometric value [mm]."""
    lo, hi = SANE_MM[key]
    if _too_large(v) or not lo <= v <= hi:
        c.fail(where, f"{_magnitude(v)} mm is outside the sane range {lo:g}..{hi:g} mm", "invalid_geometry")


def _robot(c: _Checker) -> None:
    """The schema's robot_description (robot_from_dict checks the rest, naming the key)."""
    robot = c.msg["robot"]
    g = "invalid_geometry"
    if not isinstance(robot, dict):
        c.fail("robot", f"must be an object, got {_kind(robot)}", g)
    for key in ("name", "modules"):
        if key not in robot:
            c.fail(f"robot.{key}", "missing", g)
    name = robot["name"]
    if not isinstance(name, str):
        c.fail("robot.name", f"must be a string, got {_kind(name)}", g)
    if not 1 <= len(name) <= 80:
        c.fail("robot.name", f"must have 1..80 characters, got {len(name)}", g)
    if "tool_offset_mm" in robot:
        if not is_number(robot["tool_offset_mm"]):
            c.fail("robot.tool_offset_mm", f"must be a number, got {_kind(robot['tool_offset_mm'])}", g)
        _in_range(c, "robot.tool_offset_mm", robot["tool_offset_mm"], "tool_offset_mm")
    for table in ("actuator", "sensors", "twin"):
        if table in robot and not isinstance(robot[table], dict):
            c.fail(f"robot.{table}", f"must be an object, got {_kind(robot[table])}", g)
    modules = robot["modules"]
    if not isinstance(modules, list):
        c.fail("robot.modules", f"must be an array, got {_kind(modules)}", g)
    if not 1 <= len(modules) <= 200:
        c.fail("robot.modules", f"must have 1..200 modules, got {len(modules)}", g)
    for i, m in enumerate(modules):
        where = f"robot.modules[{i}]"
        if not isinstance(m, dict):
            c.fail(where, f"must be an object, got {_kind(m)}", g)
        for key in m:
            if key not in _MODULE_KEYS:
                c.fail(f"{where}.{key}", f"unknown key (known: {', '.join(_MODULE_KEYS)})", g)
        for key in _MODULE_REQUIRED:
            if key not in m:
                c.fail(f"{where}.{key}", "missing", g)
        n = m["actuators"]
        if not is_integer(n) or not 3 <= n <= 32:
            c.fail(f"{where}.actuators", f"must be an integer 3..32, got {n!r}", g)
        for key in ("radius_mm", "platform_height_mm", "length_min_mm", "length_max_mm"):
            v = m[key]
            if not is_number(v):
                c.fail(f"{where}.{key}", f"must be a number, got {_kind(v)}", g)
            _in_range(c, f"{where}.{key}", v, key)
        if "tof_offset_mm" in m:
            if not is_number(m["tof_offset_mm"]):
                c.fail(f"{where}.tof_offset_mm", f"must be a number, got {_kind(m['tof_offset_mm'])}", g)
            _in_range(c, f"{where}.tof_offset_mm", m["tof_offset_mm"], "tof_offset_mm")
        if "imu_frame" in m and m["imu_frame"] not in ("world", "parent"):
            c.fail(f"{where}.imu_frame", f"must be world or parent, got {m['imu_frame']!r}", g)


def _move_id(c, key: str) -> None:
    """A client's move id: an integer or a string of at most 64 characters."""
    v = c.msg[key]
    if is_integer(v) and not abs(v) <= 2**53:
        c.fail(key, "an integer move id must be within +-2^53 (what JavaScript's numbers hold exactly)")
    if not (is_integer(v) or (isinstance(v, str) and len(v) <= 64)):
        c.fail(key, f"a move id must be an integer or a string of at most 64 characters, got {_kind(v)}")


def validate_client_message(msg: Any) -> str:
    """Check one parsed client message against the schema; return its ``type``.

    Parameters
    ----------
    msg : object
        The parsed JSON (see :func:`parse_json`).

    Returns
    -------
    str
        The message type (one of :data:`CLIENT_TYPES`).

    Raises
    ------
    MessageError
        With the API's error code and a message naming the field.
    """
    if not isinstance(msg, dict):
        raise MessageError("bad_message", f"a message must be a JSON object, got {_kind(msg)}")
    if "type" not in msg:
        raise MessageError("bad_message", "type: missing")
    mtype = msg["type"]
    if not isinstance(mtype, str):
        raise MessageError("bad_message", f"type: must be a string, got {_kind(mtype)}")
    if mtype not in CLIENT_TYPES:
        known = ", ".join(CLIENT_TYPES)
        hint = " (a server message)" if mtype in SERVER_TYPES else ""
        raise MessageError(
            "unknown_type", f"type: unknown message type {mtype[:40]!r}{hint}; client messages: {known}", mtype[:40]
        )
    c = _Checker(msg, mtype)
    if mtype == "hello":
        c.fields(("type", "token", "role", "client", "protocol"), ("token", "role"))
        c.string("token", 256)
        c.enum("role", ("operator", "viewer"))
        c.string("client", 80)
        if "protocol" in msg and not (is_number(msg["protocol"]) and msg["protocol"] == 1):
            c.fail("protocol", f"this server speaks protocol 1, got {msg['protocol']!r}")
    elif mtype == "heartbeat":
        c.fields(("type", "t_ms", "move"))
        c.number("t_ms")
        if "move" in msg and msg["move"] is not None:
            _move_id(c, "move")
    elif mtype == "lease":
        c.fields(("type", "action"), ("action",))
        c.enum("action", ("acquire", "release"))
    elif mtype == "set_geometry":
        c.fields(("type", "robot"), ("robot",))
        _robot(c)
    elif mtype == "set_target":
        c.fields(("type", "platform", "position_mm"), ("position_mm",))
        _platform(c)
        _vec3(c, "position_mm", "invalid_target")
    elif mtype == "move":
        c.fields(("type", "platform", "position_mm", "tolerance_mm", "id"))
        if "id" in msg:
            _move_id(c, "id")
        _platform(c)
        _vec3(c, "position_mm", "invalid_target")
        c.number("tolerance_mm", gt=0.0, le=50.0)
    elif mtype in ("stop", "estop", "reset"):
        c.fields(("type",))
    elif mtype == "set_observer":
        c.fields(("type", "name"), ("name",))
        c.string("name", 40)
    elif mtype == "ping":
        c.fields(("type", "id"))
        if "id" in msg and not (is_integer(msg["id"]) or isinstance(msg["id"], str)):
            c.fail("id", f"must be an integer or a string, got {_kind(msg['id'])}")
        if "id" in msg and is_integer(msg["id"]) and not abs(msg["id"]) <= 2**53:
            c.fail("id", "an integer id must be within +-2^53")
    return mtype
