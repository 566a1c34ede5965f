"""Clocks of the digital twin: real time and virtual time behind one interface.

Everything in the twin (the simulated robot, the firmware emulator, the in-process device, the
pseudo-terminal runner, the experiment) reads time only through a :class:`Clock`:

- :class:`RealClock`: ``time.monotonic``; :meth:`~RealClock.sleep` really sleeps. Used behind
  the pseudo-terminal (``softtwin sim``), where the host runs in real time.
- :class:`VirtualClock`: a counter of integer nanoseconds that moves only when told to. Runs as
  fast as the computer allows and is exactly reproducible. Used by the tests, by
  :class:`~softtwin.twin.device.VirtualDevice` and by ``softtwin experiment``.

Both report seconds as floats (:meth:`Clock.now`) and integer nanoseconds
(:meth:`Clock.now_ns`): the firmware emulator derives its millisecond clock from the integer,
so that "300 ms later" is exactly 300 ms on a virtual clock, whatever the float rounding.

``sleep(dt_s)`` means "let dt_s pass in the world". On a virtual clock the world only moves when
someone moves it: a :class:`VirtualClock` may have one *driver* (a callable ``driver(t_end_s)``
that runs the simulation up to ``t_end_s`` and leaves the clock there; a
:class:`~softtwin.twin.device.VirtualDevice` installs itself), so that code written against the
clock interface (``clock.sleep(period)`` in a control loop) runs unchanged in real and in
virtual time.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import Protocol, runtime_checkable

__all__ = ["Clock", "RealClock", "VirtualClock", "NS_PER_S"]

NS_PER_S = 1_000_000_000


@runtime_checkable
class Clock(Protocol):
    """What the twin needs of a clock (both :class:`RealClock` and :class:`VirtualClock`)."""

    #: True for a clock that moves only when told to (virtual time).
    virtual: bool

    def now(self) -> float:
        """Current time [s] (arbitrary origin, monotonic)."""
        ...

    def now_ns(self) -> int:
        """Current time [ns] as an integer (same origin as :meth:`now`)."""
        ...

    def sleep(self, dt_s: float) -> None:
        """Let ``dt_s`` pass (real sleep, or run the virtual world forward).

        Parameters
        ----------
        dt_s : float [s]
            how long, >= 0.
        """
        ...


def _check_dt(dt_s: float, what: str) -> float:
    if isinstance(dt_s, bool) or not isinstance(dt_s, (int, float)) or not math.isfinite(dt_s):
        raise ValueError(f"{what}: dt_s {dt_s!r} is not a finite number [s]")
    if dt_s < 0:
        raise ValueError(f"{what}: dt_s {dt_s!r} must be >= 0 [s] (time never goes back)")
    return float(dt_s)


class RealClock:
    """Real time: :func:`time.monotonic` (seconds) and :func:`time.monotonic_ns`.

    Examples
    --------
    >>> clock = RealClock()
    >>> t0 = clock.now(); clock.sleep(0.001); clock.now() > t0
    True
    """

    virtual = False

    def now(self) -> float:
        """``time.monotonic()`` [s]."""
        return time.monotonic()

    def now_ns(self) -> int:
        """``time.monotonic_ns()`` [ns]."""
        return time.monotonic_ns()

    def sleep(self, dt_s: float) -> None:
        """``time.sleep(dt_s)``.

        Parameters
        ----------
        dt_s : float [s]
            how long, >= 0.
        """
        time.sleep(_check_dt(dt_s, "RealClock.sleep"))

    def __repr__(self) -> str:
        return "RealClock()"


class VirtualClock:
    """Deterministic virtual time, kept as integer nanoseconds.

    Parameters
    ----------
    t0_s : float [s]
        Initial time (default 0).

    Attributes
    ----------
    driver : callable (t_end_s: float) -> None, or None
        What :meth:`sleep` runs (see the module docstring); None: :meth:`sleep` only advances.

    Examples
    --------
    >>> clock = VirtualClock()
    >>> clock.advance(0.3); clock.now(), clock.now_ns()
    (0.3, 300000000)
    """

    virtual = True

    def __init__(self, t0_s: float = 0.0) -> None:
        if not isinstance(t0_s, (int, float)) or not math.isfinite(t0_s):
            raise ValueError(f"VirtualClock: t0_s {t0_s!r} is not a finite number [s]")
        self._ns = int(round(t0_s * NS_PER_S))
        self.driver: Callable[[float], None] | None = None

    def now(self) -> float:
        """Current virtual time [s]."""
        return self._ns / NS_PER_S

    def now_ns(self) -> int:
        """Current virtual time [ns]."""
        return self._ns

    def advance(self, dt_s: float) -> float:
        """Move time forward by ``dt_s`` (rounded to the ns); return the new time [s].

        Only moves the clock: nothing else runs (see :meth:`sleep`).

        Parameters
        ----------
        dt_s : float [s]
            how far, >= 0.
        """
        self._ns += int(round(_check_dt(dt_s, "VirtualClock.advance") * NS_PER_S))
        return self.now()

    def advance_ns(self, dt_ns: int) -> None:
        """Move time forward by ``dt_ns``.

        Parameters
        ----------
        dt_ns : int [ns]
            how far, >= 0.
        """
        if isinstance(dt_ns, bool) or not isinstance(dt_ns, int) or dt_ns < 0:
            raise ValueError(f"VirtualClock.advance_ns: {dt_ns!r} must be an int >= 0 [ns]")
        self._ns += dt_ns

    def advance_to_ns(self, t_ns: int) -> None:
        """Move time forward to ``t_ns``; a time in the past leaves the clock unchanged.

        Parameters
        ----------
        t_ns : int [ns]
            the new time.
        """
        if t_ns > self._ns:
            self._ns = int(t_ns)

    def advance_to(self, t_s: float) -> None:
        """Move time forward to ``t_s``; a time in the past leaves the clock unchanged.

        Parameters
        ----------
        t_s : float [s]
            the new time (rounded to the ns).
        """
        self.advance_to_ns(int(round(t_s * NS_PER_S)))

    def sleep(self, dt_s: float) -> None:
        """Let ``dt_s`` pass: run the driver up to now + dt_s, or just advance.

        Parameters
        ----------
        dt_s : float [s]
            how long, >= 0.
        """
        dt_s = _check_dt(dt_s, "VirtualClock.sleep")
        end_ns = self._ns + int(round(dt_s * NS_PER_S))
        if self.driver is not None:
            self.driver(end_ns / NS_PER_S)
        self.advance_to_ns(end_ns)

    def __repr__(self) -> str:
        return f"VirtualClock(t={self.now():.9f} s)"
