"""The host side of the serial protocol, once, under every driver.

- :mod:`softtwin.serial.host`: :class:`HostSession`, the sans-I/O protocol core (handshake
  and its checks, heartbeats, sequence numbers, command/answer matching, time-outs, losses,
  telemetry in SI); no threads, no clock, no port;
- :mod:`softtwin.serial.events`: what it reports (states, :class:`CommandResult`,
  :class:`LinkInfo`, samples, state changes);
- :mod:`softtwin.serial.driver`: what the drivers share (the SI command methods, the
  bounded telemetry queue).

Drivers: :class:`softtwin.serial.link.SerialLink` (pyserial, real time) and
:class:`softtwin.twin.device.VirtualDevice` (the twin's firmware, virtual time). Framing and
frames stay in :mod:`softtwin.serial.protocol`.
"""

from softtwin.serial.driver import DeviceCommands, LinkError, TelemetryQueue
from softtwin.serial.events import (
    CLOSED,
    CONNECTING,
    LINK_STATES,
    LOST,
    READY,
    REASON_CLOSED,
    REASON_LINK_LOST,
    REASON_NOT_READY,
    REASON_TIMEOUT,
    REASON_UNCONFIRMED,
    REASON_UNSUPPORTED,
    STATE_CHANGES,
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
    Sample,
    StatusSample,
    TofSample,
)
from softtwin.serial.host import COMMAND_VERBS, HostSession, PendingCommand, TimeUnwrapper

__all__ = [
    "HostSession",
    "PendingCommand",
    "TimeUnwrapper",
    "COMMAND_VERBS",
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
    "Event",
    "STATE_CHANGES",
    "BootSeen",
    "Connecting",
    "Ready",
    "Lost",
    "Closed",
    "CommandDone",
    "DeviceCommands",
    "LinkError",
    "TelemetryQueue",
]
