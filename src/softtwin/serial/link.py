"""Host side of serial protocol v1 over pyserial: :class:`SerialLink` (firmware or twin).

One :class:`SerialLink` owns one serial port (a real port, a pseudo-terminal such as
``/dev/pts/N`` of a socat pair, or any pyserial URL: ``serial.serial_for_url``). It is a thin
driver of a :class:`softtwin.serial.HostSession`, which holds every rule of the host side
(waiting for the board's boot, the ``HELLO`` -> ``VER`` handshake and its version and watchdog
checks, heartbeats, sequence numbers, command/answer matching, time-outs, losses, telemetry in
SI). The link adds what needs I/O and real time:

- a reader thread (``link-io``) feeding the session the bytes it reads and writing what the
  session queues; it reopens the port after a loss (unplug, silence, no handshake):
  a command sent before the loss is **never** sent again, it fails with ``"link lost"``;
- a timer thread (``link-hb``) ticking the session at its deadlines (heartbeats every
  ``heartbeat_period_s``, even while a telemetry callback is slow);
- commands that block the calling thread until their ``ACK``/``NAK`` (:class:`CommandResult`);
- telemetry (:class:`TofSample`, :class:`ImuSample`, :class:`StatusSample`: metres, radians,
  sample time in seconds on the unwrapped firmware clock, plus the host's ``time.monotonic()``
  arrival time), delivered to a callback and to a bounded queue (oldest dropped first, counted).

States (:attr:`SerialLink.state`): ``connecting`` -> ``ready`` -> ``lost`` -> ``connecting``
-> ... and ``closed`` after :meth:`SerialLink.close`. Every method is thread-safe. Every buffer
is bounded. All times come from ``time.monotonic``.

The data types, states and reasons are defined in :mod:`softtwin.serial` and re-exported here.
"""

from __future__ import annotations

import collections
import logging
import os
import threading
import time
from collections.abc import Callable

import serial
from softtwin.serial.driver import DeviceCommands, LinkError, TelemetryQueue, session_attribute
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
    CommandResult,
    ImuSample,
    LinkCounters,
    LinkInfo,
    Lost,
    Sample,
    StatusSample,
    TofSample,
)
from softtwin.serial.host import HostSession, TimeUnwrapper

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
    "LinkError",
    "CommandResult",
    "LinkInfo",
    "LinkCounters",
    "TofSample",
    "ImuSample",
    "StatusSample",
    "Sample",
    "TimeUnwrapper",
    "TelemetryQueue",
    "SerialLink",
    "DeviceCommands",
]

log = logging.getLogger(__name__)

#: Longest sleep of the timer thread [s]: it re-reads the session's next deadline this often.
_TIMER_MAX_SLEEP_S = 0.05


class _Lost(Exception):
    """Internal: the port failed (reason in args[0])."""


class _LinkBase:
    """State, callbacks, telemetry queue and counters shared by SerialLink and LegacyLink."""

    def __init__(
        self,
        port_url: str,
        baud: int,
        port_factory,
        read_timeout_s: float,
        write_timeout_s: float,
        queue_size: int,
        on_telemetry,
        on_state,
    ) -> None:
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
        """Wait until the link is in ``state`` (True) or ``timeout_s`` passed (False).

        Parameters
        ----------
        state : str
            ``connecting``, ``ready``, ``lost`` or ``closed``.
        timeout_s : float [s]
            longest wait.
        """
        with self._state_cv:
            return self._state_cv.wait_for(lambda: self._state == state, timeout=timeout_s)

    def get_telemetry(self, timeout_s: float | None = 0.0) -> Sample | None:
        """Oldest queued sample, waiting up to ``timeout_s`` for one; None when none came.

        Parameters
        ----------
        timeout_s : float or None [s]
            longest wait (0: none; None: forever).
        """
        return self.telemetry.get(timeout_s)

    def open(self, wait_s: float | None = None) -> bool:  # pragma: no cover - overridden
        """Start the link and wait until it is ready (each link's own)."""
        raise NotImplementedError

    def close(self, timeout_s: float = 1.0) -> None:  # pragma: no cover - overridden
        """Stop the link and close the port (each link's own)."""
        raise NotImplementedError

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
        self._report_state(state)

    def _report_state(self, state: str) -> None:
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
            port = serial.serial_for_url(
                self.port_url, baudrate=self.baud, timeout=self._read_timeout_s, write_timeout=self._write_timeout_s
            )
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
        ``HB`` period; the firmware's watchdog must be at least twice as long (checked at the
        handshake: a shorter one is refused as incompatible).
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

    Attributes
    ----------
    session : softtwin.serial.HostSession
        The protocol's rules and state; read it under no lock only for diagnostics.

    Examples
    --------
    >>> with SerialLink("/dev/ttyACM0") as link:           # doctest: +SKIP
    ...     print(link.info.modules, link.inflate(1, 0, 0.5))
    """

    def __init__(
        self,
        port_url: str,
        baud: int = 115200,
        *,
        port_factory: Callable[[], serial.SerialBase] | None = None,
        boot_timeout_s: float = 2.0,
        handshake_timeout_s: float = 0.5,
        handshake_attempts: int = 3,
        command_timeout_s: float = 0.5,
        heartbeat_period_s: float = 0.1,
        silence_timeout_s: float = 1.0,
        reconnect_delay_s: float = 0.5,
        read_timeout_s: float = 0.02,
        write_timeout_s: float = 0.5,
        queue_size: int = 1024,
        on_telemetry: Callable[[Sample], None] | None = None,
        on_state: Callable[[str], None] | None = None,
        reconnect: bool = True,
    ) -> None:
        super().__init__(
            port_url, baud, port_factory, read_timeout_s, write_timeout_s, queue_size, on_telemetry, on_state
        )
        self.session = HostSession(
            self.port_url,
            boot_timeout_s=boot_timeout_s,
            handshake_timeout_s=handshake_timeout_s,
            handshake_attempts=handshake_attempts,
            command_timeout_s=command_timeout_s,
            heartbeat_period_s=heartbeat_period_s,
            silence_timeout_s=silence_timeout_s,
        )
        if (
            isinstance(reconnect_delay_s, bool)
            or not isinstance(reconnect_delay_s, (int, float))
            or not 0 <= reconnect_delay_s < float("inf")
        ):
            raise ValueError(f"SerialLink: reconnect_delay_s = {reconnect_delay_s!r} must be a finite number >= 0 [s]")
        self.reconnect_delay_s = reconnect_delay_s
        self.reconnect = reconnect
        self._fatal = False
        self._changes: collections.deque = collections.deque()  # state changes to report
        self._changes_lock = threading.RLock()

    boot_timeout_s = session_attribute("boot_timeout_s")
    handshake_timeout_s = session_attribute("handshake_timeout_s")
    handshake_attempts = session_attribute("handshake_attempts")
    command_timeout_s = session_attribute("command_timeout_s")
    heartbeat_period_s = session_attribute("heartbeat_period_s")
    silence_timeout_s = session_attribute("silence_timeout_s")

    # ----------------------------------------------------------------- public API
    @property
    def info(self) -> LinkInfo | None:
        """Robot description from the last handshake (None before the first one)."""
        with self._lock:
            return self.session.info

    @property
    def last_status(self) -> StatusSample | None:
        """The last STA frame, in SI (None before the first one)."""
        return self.session.last_status

    @property
    def counters(self) -> LinkCounters:
        """A snapshot of the counters."""
        with self._lock:
            c = self.session.counters.copy()
            c.callback_errors = self._counters.callback_errors
        c.telemetry_dropped = self.telemetry.dropped
        return c

    @property
    def _asm(self):
        """The session's line assembler (diagnostics: bytes of a partial line held)."""
        return self.session.assembler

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
                for target, name in ((self._run, "link-io"), (self._timer, "link-hb")):
                    t = threading.Thread(target=target, name=f"{name} {self.port_url}", daemon=True)
                    self._threads.append(t)
                    t.start()
        s = self.session
        if wait_s is None:
            wait_s = s.boot_timeout_s + s.handshake_timeout_s * s.handshake_attempts + 1
        with self._state_cv:
            self._state_cv.wait_for(
                lambda: self._state == READY or self._fatal or self._closed, timeout=max(0.0, wait_s)
            )
            if self._fatal:
                raise LinkError(self.last_error)
            return self._state == READY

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
                self._command("CLOSE", (), 0.2)
            except Exception:
                pass
        with self._lock:
            self._closed = True
        self._stop.set()
        for t in self._threads:
            if t is not threading.current_thread():
                t.join(timeout_s)
        self._close_port()
        self._transact(lambda now: (self.session.close(now), b""))

    # ----------------------------------------------------------------- session calls
    def _command(self, verb: str, args: tuple, timeout_s: float | None) -> CommandResult:
        if self._closed:  # closing: the session closes once the threads have stopped
            return CommandResult(False, REASON_CLOSED, detail="the link is closed")
        sent = []

        def issue(now: float):
            data, cmd = self.session.command(verb, args, now, timeout_s)
            sent.append(cmd)
            return [], data

        self._transact(issue)
        cmd = sent[0]
        if cmd.result is None:
            with self._state_cv:
                self._state_cv.wait_for(
                    lambda: cmd.result is not None, timeout=max(0.0, cmd.deadline_s - time.monotonic())
                )
        if cmd.result is None:  # its deadline passed: the time-out is the session's rule
            self._transact(lambda now: (self.session.tick(now), b""))
            with self._state_cv:
                self._state_cv.wait_for(lambda: cmd.result is not None, timeout=1.0)
        return cmd.result or CommandResult(False, REASON_LINK_LOST, 0.0, cmd.seq, "no result")

    def _transact(self, fn: Callable[[float], tuple[list, bytes]]) -> list:
        """:meth:`_locked` then :meth:`_handle`: one session call, its bytes, its events."""
        return self._handle(self._locked(fn))

    def _locked(self, fn: Callable[[float], tuple[list, bytes]]) -> list:
        """Run ``fn(now) -> (events, bytes)`` on the session and write every byte it queued (in
        sequence order: one writer at a time); return the events, state changes queued."""
        with self._tx_lock:
            with self._lock:
                events, data = fn(time.monotonic())
                data += self.session.data_to_send()
                port = self._port
                self._queue_changes(events)
            if data:
                try:
                    if port is None:
                        raise _Lost("the port is closed")
                    self._write(port, data)
                except _Lost as e:
                    with self._lock:
                        lost = self.session.lose(str(e), time.monotonic())
                        self._queue_changes(lost)
                    events = events + lost
        return events

    def _handle(self, events: list) -> list:
        """Outside the locks: deliver the samples, report the state changes."""
        for ev in events:
            if isinstance(ev, (TofSample, ImuSample, StatusSample)):
                self._deliver(ev)
        self._apply_changes()
        return events

    def _queue_changes(self, events: list) -> None:
        """Under the lock: take the session's state changes now, report them later in order."""
        for ev in events:
            if isinstance(ev, STATE_CHANGES) and self._state != CLOSED:
                self._state = ev.state
                if isinstance(ev, Lost):
                    self.last_error = ev.reason
                    self._fatal = self._fatal or ev.fatal
                self._changes.append(ev)
        self._state_cv.notify_all()  # command results may be in, too

    def _apply_changes(self) -> None:
        """Outside the locks: log and call back the queued state changes, in order."""
        if not self._changes:
            return
        with self._changes_lock:
            while True:
                with self._lock:
                    if not self._changes:
                        return
                    ev = self._changes.popleft()
                if isinstance(ev, Lost):
                    quiet = ev.reason.startswith("cannot open")  # retried every reconnect delay
                    log.log(
                        logging.ERROR if ev.fatal else logging.DEBUG if quiet else logging.INFO,
                        "%s: link lost: %s",
                        self.port_url,
                        ev.reason,
                    )
                self._report_state(ev.state)

    def _frames(self, port: serial.SerialBase) -> list:
        """Read once, feed the session: its events (state changes queued, samples not yet
        delivered; bytes it queued not yet written)."""
        data = self._read(port)
        if not data:
            return []
        now = time.monotonic()
        with self._lock:
            events = self.session.receive_bytes(data, now)
            self._queue_changes(events)
        return events

    # ----------------------------------------------------------------- threads
    def _timer(self) -> None:
        """Tick the session at its deadlines (heartbeats, time-outs) while the link runs."""
        while True:
            with self._lock:
                due = self.session.next_deadline_s()
            if self._sleep(min(max(due - time.monotonic(), 0.001), _TIMER_MAX_SLEEP_S)):
                return
            self._transact(lambda now: (self.session.tick(now), b""))

    def _run(self) -> None:
        """Connection manager and reader: open, connect, serve, reopen after a loss."""
        s = self.session
        first = True
        while not self._stop.is_set():
            if not first and (not self.reconnect or self._sleep(self.reconnect_delay_s)):
                break
            first = False
            self._transact(lambda now: (s.connect(now), b""))
            try:
                port = self._open_port()
            except Exception as e:  # noqa: BLE001 - any failure to open is retried
                self._lose(f"cannot open {self.port_url}: {e}")
                continue
            with self._lock:
                self._port = port
            try:
                while not self._stop.is_set() and s.state != LOST:
                    events = self._frames(port)  # and what they queued (HELLO) goes out:
                    self._handle(events + self._locked(lambda now: (s.tick(now), b"")))
            except _Lost as e:
                self._lose(str(e.args[0]))
            finally:
                self._close_port()
            if s.fatal:
                return

    def _lose(self, reason: str) -> None:
        """The port failed (or would not open): the session decides what that means."""
        self._transact(lambda now: (self.session.lose(reason, now), b""))
