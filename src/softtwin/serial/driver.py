"""What every driver of a :class:`~softtwin.serial.host.HostSession` offers the same way.

- :class:`DeviceCommands`: the robot's commands in SI (``inflate``, ``vent``, ``close_all``,
  ``estop``, ``reset_faults``, ``set_rate``), so that the controller and the server drive a
  :class:`softtwin.serial.link.SerialLink` and the twin's ``VirtualDevice`` alike. The checks (types,
  the handshake's limits, the rate range) are the session's (:meth:`HostSession.command`).
- :class:`TelemetryQueue`: the bounded queue of samples (oldest dropped first, drops counted).
- :class:`LinkError`: the link cannot be used.
"""

from __future__ import annotations

import collections
import threading

from softtwin.serial.events import CommandResult

__all__ = ["LinkError", "TelemetryQueue", "DeviceCommands", "session_attribute"]


class LinkError(RuntimeError):
    """The link cannot be used: no handshake, incompatible firmware, closed."""


class TelemetryQueue:
    """Bounded FIFO of samples: when full, the oldest is dropped and counted.

    Parameters
    ----------
    maxlen : int
        capacity, >= 1.
    """

    def __init__(self, maxlen: int = 1024) -> None:
        if maxlen < 1:
            raise ValueError(f"TelemetryQueue: maxlen {maxlen} must be >= 1")
        self._q: collections.deque = collections.deque(maxlen=maxlen)
        self._cv = threading.Condition()
        self.dropped = 0

    def put(self, item: object) -> bool:
        """Append; return False when the oldest item had to be dropped.

        Parameters
        ----------
        item : object
            a sample.
        """
        with self._cv:
            full = len(self._q) == self._q.maxlen
            if full:
                self.dropped += 1
            self._q.append(item)
            self._cv.notify()
            return not full

    def get(self, timeout_s: float | None = 0.0):
        """Oldest item, waiting up to ``timeout_s`` for one; None when empty.

        Parameters
        ----------
        timeout_s : float or None [s]
            longest wait (0: none; None: forever).
        """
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


def session_attribute(name: str, doc: str = "") -> property:
    """A read-only property of a driver that reads its session's ``name``.

    Parameters
    ----------
    name : str
        the :class:`~softtwin.serial.host.HostSession` attribute.
    doc : str
        the property's docstring (default "The session's <name>.").
    """
    return property(lambda self: getattr(self.session, name), doc=doc or f"The session's {name}.")


class DeviceCommands:
    """The commands of a robot device, in SI. A subclass provides
    ``_command(verb, args, timeout_s) -> CommandResult`` (over its ``HostSession``)."""

    def inflate(self, module: int, actuator: int, duration_s: float, timeout_s: float | None = None) -> CommandResult:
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
        return self._command("INF", (module, actuator, duration_s), timeout_s)

    def vent(self, module: int, actuator: int, duration_s: float, timeout_s: float | None = None) -> CommandResult:
        """Open the vent valve of one actuator for ``duration_s`` (see :meth:`inflate`).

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
        """
        return self._command("VNT", (module, actuator, duration_s), timeout_s)

    def close_all(self, timeout_s: float | None = None) -> CommandResult:
        """Close every valve now (hold the air): ``CLOSE``.

        Parameters
        ----------
        timeout_s : float [s], optional
            Wait for the answer (default ``command_timeout_s``).
        """
        return self._command("CLOSE", (), timeout_s)

    def estop(self, timeout_s: float | None = None) -> CommandResult:
        """Emergency stop: vent everything for pulse_max and latch fault ESTOP: ``ESTOP``.

        Parameters
        ----------
        timeout_s : float [s], optional
            Wait for the answer (default ``command_timeout_s``).
        """
        return self._command("ESTOP", (), timeout_s)

    def reset_faults(self, timeout_s: float | None = None) -> CommandResult:
        """Clear latched faults whose cause is gone: ``RESET``.

        Parameters
        ----------
        timeout_s : float [s], optional
            Wait for the answer (default ``command_timeout_s``).
        """
        return self._command("RESET", (), timeout_s)

    def set_rate(self, hz: int, timeout_s: float | None = None) -> CommandResult:
        """Set the telemetry rate of STA and IMU frames: ``RATE``.

        Parameters
        ----------
        hz : int [Hz]
            1..100 (else refused locally, reason ``RANGE``).
        timeout_s : float [s], optional
            Wait for the answer (default ``command_timeout_s``).
        """
        return self._command("RATE", (hz,), timeout_s)

    def _command(self, verb: str, args: tuple, timeout_s: float | None) -> CommandResult:
        raise NotImplementedError
