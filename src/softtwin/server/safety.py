"""Safety pieces of the server that run outside its event loop.

:class:`GuardedDevice`
    What the closed loop drives: the link's ``inflate``/``vent`` pass only while the server has
    armed it (a move runs); :meth:`GuardedDevice.halt` disarms and closes every valve, and closes
    them again after a pulse that was already on its way, so that no valve opens after a stop.
    ``close_all``, ``estop`` and ``reset_faults`` always pass. Every command is reported to a
    callback (recording).
:class:`LoopWatchdog`
    A thread that expects a beat from the event loop every few tens of ms; a loop that stalls
    longer than ``stall_s`` (300 ms) while armed gets the valves closed from this thread (the
    loop itself cannot notice that it is stuck).

Blocking link calls (each waits for its ``ACK``) are only ever made from threads: the control
executor (one thread: the closed loop), the safety executor (stop, e-stop, reset) and the
watchdog thread. The event loop never waits for the serial port.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from typing import Any

from softtwin.serial.link import CommandResult

__all__ = ["GuardedDevice", "LoopWatchdog", "REASON_DISARMED"]

log = logging.getLogger("softtwin.server")

#: CommandResult.reason of a pulse refused because no move is running.
REASON_DISARMED = "disarmed"


class GuardedDevice:
    """The link behind an arm switch (see the module docstring).

    Ordering rules, each kept with a flag set *before* the check of the other side (so that
    of two threads racing, one always sees the other):

    - a pulse passes only while armed; :meth:`halt` disarms, sends ``CLOSE``, and sends it
      again after a pulse that had passed the check before (it may have gone out after the
      first ``CLOSE``);
    - after :meth:`estop` no ``CLOSE`` is sent (it would end the e-stop's venting) until
      :meth:`reset_faults` succeeds; an ``ESTOP`` racing a ``CLOSE`` or a pulse is sent again
      after it.

    Parameters
    ----------
    link : SerialLink, LegacyLink or any object with the same methods
    on_command : callable (verb, args, result, t_s) -> None, optional
        Called after each command (from the calling thread).
    """

    def __init__(self, link: Any, on_command: Callable[..., None] | None = None) -> None:
        self.link = link
        self.on_command = on_command
        self._armed = threading.Event()
        self._pulse_lock = threading.Lock()
        self._close_lock = threading.Lock()
        self._pulsing = False
        self._closing = False
        self.refused_disarmed = 0
        self.estopped = False
        self.estop_t = -1e9

    # --- arm switch ------------------------------------------------------------------------
    @property
    def armed(self) -> bool:
        return self._armed.is_set()

    def arm(self) -> None:
        """Allow pulses (a move starts)."""
        self._armed.set()

    def disarm(self) -> None:
        """Refuse pulses from now on (nothing is sent)."""
        self._armed.clear()

    def mark_estopped(self) -> None:
        """The firmware latched ESTOP by itself (its input): its vents must not be closed."""
        self._armed.clear()
        if not self.estopped:
            self.estopped = True
            self.estop_t = time.monotonic()

    def halt(self, reason: str = "stop") -> CommandResult:
        """Disarm and close every valve; again once a pulse already on its way has gone out.

        After an e-stop nothing is sent: ``CLOSE`` would end the e-stop's venting.

        Parameters
        ----------
        reason : str
            why, for the log.
        """
        self._armed.clear()
        in_flight = self._pulsing
        result = self.close_all()
        if in_flight:
            with self._pulse_lock:  # the pulse that passed the check before disarm() is out now
                result = self.close_all()
        log.info("valves closed (%s): %s", reason, result.detail or ("ok" if result.ok else result.reason or "failed"))
        return result

    # --- device API (what the closed loop calls) --------------------------------------------
    def inflate(self, module: int, actuator: int, duration_s: float, timeout_s: float | None = None) -> CommandResult:
        """The link's ``inflate`` while armed; else refused (reason ``disarmed``), nothing sent.

        Parameters
        ----------
        module : int
            1-based module index.
        actuator : int
            0-based actuator index within the module.
        duration_s : float [s]
            pulse length.
        timeout_s : float [s], optional
            wait for the answer (default: the link's).
        """
        return self._pulse("INF", self.link.inflate, module, actuator, duration_s, timeout_s)

    def vent(self, module: int, actuator: int, duration_s: float, timeout_s: float | None = None) -> CommandResult:
        """The link's ``vent`` while armed; else refused (reason ``disarmed``), nothing sent.

        Parameters
        ----------
        module : int
            1-based module index.
        actuator : int
            0-based actuator index within the module.
        duration_s : float [s]
            pulse length.
        timeout_s : float [s], optional
            wait for the answer (default: the link's).
        """
        return self._pulse("VNT", self.link.vent, module, actuator, duration_s, timeout_s)

    def close_all(self, timeout_s: float | None = None) -> CommandResult:
        """``CLOSE``, unless an e-stop is venting (then nothing is sent).

        Parameters
        ----------
        timeout_s : float [s], optional
            wait for the answer (default: the link's).
        """
        with self._close_lock:
            self._closing = True
            try:
                if self.estopped:
                    return CommandResult(True, detail="not sent: the e-stop vents")
                return self._call("CLOSE", (), self.link.close_all, timeout_s)
            finally:
                self._closing = False

    def estop(self, timeout_s: float | None = None) -> CommandResult:
        """``ESTOP`` now; again after a ``CLOSE`` or a pulse that was on its way.

        A pulse that passed the arm check before may reach the firmware after the first
        ``ESTOP``: the firmware refuses it, ``NAK FAULT``, and ``ESTOP`` stays the last word
        either way.

        Parameters
        ----------
        timeout_s : float [s], optional
            wait for the answer (default: the link's).
        """
        self._armed.clear()
        self.estopped = True
        self.estop_t = time.monotonic()
        racing = self._closing
        in_flight = self._pulsing
        result = self._call("ESTOP", (), self.link.estop, timeout_s)
        if racing:
            with self._close_lock:
                result = self._call("ESTOP", (), self.link.estop, timeout_s)
        if in_flight:
            with self._pulse_lock:
                result = self._call("ESTOP", (), self.link.estop, timeout_s)
        return result

    def reset_faults(self, timeout_s: float | None = None) -> CommandResult:
        """``RESET``: clear latched faults; once it succeeds, :meth:`close_all` sends again, and
        after an e-stop it does at once: the rest of the e-stop's venting ends (valves closed).

        Parameters
        ----------
        timeout_s : float [s], optional
            wait for the answer (default: the link's).
        """
        was_estopped = self.estopped
        result = self._call("RESET", (), self.link.reset_faults, timeout_s)
        if result.ok:
            self.estopped = False
            if was_estopped:
                self.halt("reset after an e-stop")
        return result

    @property
    def info(self):
        return self.link.info

    def __getattr__(self, name: str):  # state, counters, ...: the link's
        return getattr(self.link, name)

    # --- internals -------------------------------------------------------------------------
    def _pulse(self, verb, fn, module, actuator, duration_s, timeout_s):
        with self._pulse_lock:
            self._pulsing = True
            try:
                if not self._armed.is_set():
                    self.refused_disarmed += 1
                    return CommandResult(False, REASON_DISARMED, detail="no move is running: not sent")
                return self._call(verb, (module, actuator, duration_s), fn, timeout_s, module, actuator, duration_s)
            finally:
                self._pulsing = False

    def _call(self, verb, args, fn, timeout_s=None, *fargs):
        t = time.monotonic()
        try:
            result = fn(*fargs, timeout_s=timeout_s) if timeout_s is not None else fn(*fargs)
        except Exception as exc:  # a bad argument must not kill the caller's thread
            log.exception("%s failed", verb)
            result = CommandResult(False, "error", detail=str(exc))
        if self.on_command is not None:
            try:
                self.on_command(verb, args, result, t)
            except Exception:
                log.exception("command callback failed")
        return result


class LoopWatchdog:
    """Watch the event loop from a thread; call ``on_stall`` when it stops beating.

    Parameters
    ----------
    on_stall : callable (stalled_s) -> None
        Called from the watchdog thread, once per stall, while armed.
    stall_s : float [s]
        A loop silent this long is stalled (default 0.3).
    period_s : float [s]
        How often the thread looks.
    """

    def __init__(self, on_stall: Callable[[float], None], stall_s: float = 0.3, period_s: float = 0.02) -> None:
        self.on_stall = on_stall
        self.stall_s = float(stall_s)
        self.period_s = float(period_s)
        self.armed = False
        self.last_beat = time.monotonic()
        self.stalls = 0
        self.longest_s = 0.0
        self._tripped = False
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="loop-watchdog", daemon=True)

    def start(self) -> LoopWatchdog:
        self.last_beat = time.monotonic()
        self._thread.start()
        return self

    def beat(self) -> None:
        """Called from the event loop (a periodic task)."""
        now = time.monotonic()
        gap = now - self.last_beat
        if gap > self.longest_s:
            self.longest_s = gap
        self.last_beat = now
        self._tripped = False

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(1.0)

    def _run(self) -> None:
        while not self._stop.wait(self.period_s):
            gap = time.monotonic() - self.last_beat
            if gap > self.stall_s and not self._tripped:
                self._tripped = True
                self.stalls += 1
                log.error("event loop stalled for %.0f ms%s", gap * 1e3, ": closing the valves" if self.armed else "")
                if self.armed:
                    try:
                        self.on_stall(gap)
                    except Exception:
                        log.exception("watchdog action failed")
