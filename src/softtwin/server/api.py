"""The WebSocket API's vocabulary and encoding, as the server speaks it (protocol/ws).

:class:`Mode`, :class:`LinkApi` and :class:`EventKind` are the values of ``state.mode``,
``state.link`` and ``event.kind`` (``protocol/ws/schema.json``); :func:`dumps` is the one
encoder of every message (compact, never a NaN or Infinity literal).
"""

from __future__ import annotations

import math
from enum import StrEnum

import numpy as np
import orjson

from softtwin.serial.protocol import Fault

__all__ = ["Mode", "LinkApi", "EventKind", "dumps", "printable", "fault_names", "rounded"]


class Mode(StrEnum):
    """``state.mode``: what the robot is doing, as the operator sees it."""

    IDLE = "idle"
    MOVING = "moving"
    STOPPED = "stopped"
    ESTOP = "estop"
    UNKNOWN = "unknown"


class LinkApi(StrEnum):
    """``state.link``: ``connecting`` (never ready yet), ``ready``, ``unknown`` (lost)."""

    CONNECTING = "connecting"
    READY = "ready"
    UNKNOWN = "unknown"


class EventKind(StrEnum):
    """``event.kind``."""

    MOVE_STARTED = "move_started"
    REACHED = "reached"
    TIMEOUT = "timeout"
    STOPPED = "stopped"
    OPERATOR_LOST = "operator_lost"
    ESTOP = "estop"
    RESET = "reset"
    LINK_LOST = "link_lost"
    LINK_READY = "link_ready"
    GEOMETRY = "geometry"
    OBSERVER = "observer"
    SENSOR_INVALID = "sensor_invalid"
    RECORDING_STOPPED = "recording_stopped"


def rounded(values, digits: int = 3) -> list:
    """Rounded Python floats (None for NaN) of an array in mm (or any unit).

    Parameters
    ----------
    values : array_like (k,)
        the numbers, in the unit the message gives (mm, deg, ...).
    digits : int
        decimals kept.
    """
    return [round(v, digits) if math.isfinite(v) else None for v in np.asarray(values, float).tolist()]


def printable(text: str) -> str:
    """``text`` with every non-printable character escaped (``\\n``, ``\\x1b``).

    A name a client chose cannot forge a log line or a terminal escape.

    Parameters
    ----------
    text : str
        e.g. a client's name.
    """
    if text.isprintable():
        return text
    return "".join(ch if ch.isprintable() else ascii(ch)[1:-1] for ch in text)


def dumps(msg: dict) -> str:
    """A message as compact JSON text; never a NaN or Infinity literal (non-finite -> null).

    Parameters
    ----------
    msg : dict
        the message (numpy arrays and scalars allowed).
    """
    return orjson.dumps(msg, option=orjson.OPT_SERIALIZE_NUMPY).decode()


_FAULT_NAMES = [(f, str(f.name)) for f in Fault]


def fault_names(flags: int) -> list[str]:
    """The firmware's fault bits by name.

    Parameters
    ----------
    flags : int
        :class:`~softtwin.serial.protocol.Fault` bit mask (``STA`` faults).
    """
    return [name for f, name in _FAULT_NAMES if flags & f]
