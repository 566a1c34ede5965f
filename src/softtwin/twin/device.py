"""An in-process robot on virtual time, with the host API of :class:`softtwin.serial.link.SerialLink`.

:class:`VirtualDevice` pairs a :class:`~softtwin.twin.robot.SimulatedRobot` with a
:class:`~softtwin.twin.firmware.FirmwareEmulator` on a
:class:`~softtwin.twin.clock.VirtualClock`, and drives the same host side as ``SerialLink``:
a :class:`softtwin.serial.HostSession` (handshake and its checks, ``HB`` every heartbeat
period, sequence numbers, answers, time-outs, losses), fed the firmware's bytes and the
virtual time. Real encoded protocol lines go both ways, so every firmware rule applies
(sequence window, limits, watchdog, latched faults) and every host rule too; telemetry comes
as the same typed samples, in SI (:class:`softtwin.serial.link.TofSample`,
:class:`~softtwin.serial.link.ImuSample`, :class:`~softtwin.serial.link.StatusSample`), delivered to a
callback and to a bounded queue.

Time passes only when the device is driven: :meth:`VirtualDevice.advance` (or
``clock.sleep(dt)``: the device installs itself as the clock's driver), and while a command
waits for its answer (as ``SerialLink``'s commands take real time, these take virtual time:
the answer's transmission at 115200 baud, about a millisecond). A 60 s session runs in a few
seconds and is exactly reproducible for a seed.

Differences from ``SerialLink`` (the same session and command methods, no common driver):

- single-threaded: callbacks run inside :meth:`~VirtualDevice.advance` and the command calls;
- ``host_t_s`` of the samples and ``latency_s`` of the results are virtual time;
- no unplugging (use the pseudo-terminal twin, :mod:`softtwin.twin.pty`, for that); a board
  reset (:meth:`VirtualDevice.reset_board`) is recovered by the session as on ``SerialLink``:
  pending commands fail with ``"link lost"``, then a fresh handshake; after another loss
  (silence, no handshake) the device connects again at once (no port to reopen);
- extra: :meth:`~VirtualDevice.advance`, :attr:`~VirtualDevice.sim`,
  :attr:`~VirtualDevice.firmware`, :attr:`~VirtualDevice.faults` (frame drop, corruption,
  delay on either direction).
"""

from __future__ import annotations

import heapq
import math
from collections.abc import Callable

import numpy as np

from softtwin.model.robot import Robot
from softtwin.serial import (
    READY,
    REASON_TIMEOUT,
    STATE_CHANGES,
    CommandResult,
    DeviceCommands,
    HostSession,
    ImuSample,
    LinkCounters,
    LinkError,
    Lost,
    Sample,
    StatusSample,
    TelemetryQueue,
    TofSample,
)
from softtwin.serial.driver import session_attribute
from softtwin.twin.clock import VirtualClock
from softtwin.twin.firmware import FirmwareEmulator
from softtwin.twin.robot import SimulatedRobot

__all__ = ["VirtualDevice", "LineFaults"]


class LineFaults:
    """Frame faults of one direction of a serial line: drop, corrupt (flip a bit), delay.

    Parameters
    ----------
    seed : int
        Seeds the random choices (reproducible faults).

    Attributes
    ----------
    drop : float
        Probability that a line is lost.
    corrupt : float
        Probability that one bit of a line (not its LF) is flipped.
    delay_s : float [s]
        Every line arrives this much later (order kept).
    dropped, corrupted, delayed : int
        Counters.
    """

    def __init__(self, seed: int = 0) -> None:
        self.rng = np.random.default_rng(seed)
        self.drop = 0.0
        self.corrupt = 0.0
        self.delay_s = 0.0
        self.dropped = self.corrupted = self.delayed = 0

    def configure(self, drop: float | None = None, corrupt: float | None = None, delay_s: float | None = None) -> None:
        """Change any of the faults; None keeps one as it is.

        Parameters
        ----------
        drop, corrupt : float or None
            probabilities, 0..1.
        delay_s : float or None [s]
            delay of every line, >= 0.
        """
        for name, v, hi in (("drop", drop, 1.0), ("corrupt", corrupt, 1.0), ("delay_s", delay_s, math.inf)):
            if v is None:
                continue
            if not (isinstance(v, (int, float)) and math.isfinite(v) and 0.0 <= v <= hi):
                raise ValueError(f"LineFaults.{name} = {v!r} must be within 0..{hi:g}")
            setattr(self, name, float(v))

    @property
    def active(self) -> bool:
        return self.drop > 0 or self.corrupt > 0 or self.delay_s > 0

    def apply(self, line: bytes, now_s: float) -> tuple[float, bytes] | None:
        """What becomes of ``line`` sent at ``now_s``: (arrival time [s], bytes) or None (dropped).

        Parameters
        ----------
        line : bytes
            one line, with its LF.
        now_s : float [s]
            when it was sent.
        """
        if self.drop > 0 and self.rng.random() < self.drop:
            self.dropped += 1
            return None
        if self.corrupt > 0 and self.rng.random() < self.corrupt and len(line) > 1:
            body = len(line) - 1 if line.endswith(b"\n") else len(line)
            i = int(self.rng.integers(0, body))
            bit = 1 << int(self.rng.integers(0, 7))  # stay 7-bit: a flipped bit, not a new LF
            b = bytearray(line)
            b[i] ^= bit
            if b[i] == 0x0A:  # never create a line break: flip another bit instead
                b[i] ^= bit ^ 0x01
            line = bytes(b)
            self.corrupted += 1
        if self.delay_s > 0:
            self.delayed += 1
        return now_s + self.delay_s, line


def _lines(data: bytes) -> list[bytes]:
    """``data`` cut after each LF (a last piece without LF kept as it is)."""
    parts = data.split(b"\n")
    out = [part + b"\n" for part in parts[:-1]]
    if parts[-1]:
        out.append(parts[-1])
    return out


class VirtualDevice(DeviceCommands):
    """A simulated robot + its firmware on virtual time, used like a ``SerialLink``.

    Parameters
    ----------
    robot : softtwin.model.robot.Robot
    seed : int
        Seeds the simulated robot (sensor noise, timing) and the line faults.
    clock : VirtualClock, optional
        Default: a new one at t = 0. The device becomes its driver.
    sim : SimulatedRobot, optional
        Default ``SimulatedRobot(robot, seed, t0_s=clock.now())``.
    firmware_args : dict, optional
        Extra keyword arguments of :class:`~softtwin.twin.firmware.FirmwareEmulator`
        (``baud``, ``pulse_max_ms``, ...).
    command_timeout_s, heartbeat_period_s, handshake_timeout_s, boot_timeout_s : float [s]
        As for ``SerialLink`` (virtual seconds).
    silence_timeout_s : float [s]
        As for ``SerialLink``: no valid frame for this long while ready -> lost (then the
        device connects again).
    queue_size : int
    on_telemetry : callable (Sample) -> None, optional
    on_state : callable (str) -> None, optional

    Attributes
    ----------
    clock, sim, firmware
    session : softtwin.serial.HostSession
        The host side (the same class under ``SerialLink``).
    telemetry : softtwin.serial.link.TelemetryQueue
    faults : dict {"tx": LineFaults, "rx": LineFaults}
        ``tx`` = host -> firmware, ``rx`` = firmware -> host.
    last_status : softtwin.serial.link.StatusSample or None

    Examples
    --------
    >>> dev = VirtualDevice(robot, seed=0)              # doctest: +SKIP
    >>> dev.open(); dev.inflate(1, 0, 0.5).ok           # doctest: +SKIP
    True
    >>> dev.advance(1.0); dev.sim.lengths()             # doctest: +SKIP
    """

    port_url = "virtual"

    def __init__(
        self,
        robot: Robot,
        seed: int = 0,
        clock: VirtualClock | None = None,
        *,
        sim: SimulatedRobot | None = None,
        firmware_args: dict | None = None,
        command_timeout_s: float = 0.5,
        heartbeat_period_s: float = 0.1,
        handshake_timeout_s: float = 0.5,
        boot_timeout_s: float = 2.0,
        silence_timeout_s: float = 1.0,
        queue_size: int = 1024,
        on_telemetry: Callable[[Sample], None] | None = None,
        on_state: Callable[[str], None] | None = None,
    ) -> None:
        self.clock = clock if clock is not None else VirtualClock()
        if not getattr(self.clock, "virtual", False):
            raise ValueError("VirtualDevice needs a VirtualClock (use SerialLink in real time)")
        self.session = HostSession(
            self.port_url,
            boot_timeout_s=boot_timeout_s,
            handshake_timeout_s=handshake_timeout_s,
            command_timeout_s=command_timeout_s,
            heartbeat_period_s=heartbeat_period_s,
            silence_timeout_s=silence_timeout_s,
        )
        self.robot = robot
        self.seed = int(seed)
        self.sim = sim if sim is not None else SimulatedRobot(robot, seed, t0_s=self.clock.now())
        self.firmware = FirmwareEmulator(robot, self.sim, self.clock, **(firmware_args or {}))
        self.telemetry = TelemetryQueue(queue_size)
        self._on_telemetry = on_telemetry
        self._on_state = on_state
        self.faults = {"tx": LineFaults(seed * 2 + 1), "rx": LineFaults(seed * 2 + 2)}
        self._callback_errors = 0
        self._closed = False
        self._tx_heap: list = []  # (arrival_s, n, bytes) of delayed host lines
        self._rx_heap: list = []  # (arrival_s, n, bytes) of delayed firmware lines
        self._n = 0
        self.clock.driver = self.advance_to

    command_timeout_s = session_attribute("command_timeout_s")
    heartbeat_period_s = session_attribute("heartbeat_period_s")
    handshake_timeout_s = session_attribute("handshake_timeout_s")
    boot_timeout_s = session_attribute("boot_timeout_s")
    state = session_attribute("state", "``connecting``, ``ready``, ``lost`` or ``closed``.")
    info = session_attribute("info", "What the last handshake said (None before the first one).")
    last_status = session_attribute("last_status", "The last STA frame in SI, or None.")
    last_error = session_attribute("last_error", "Why the device was last lost.")

    @property
    def counters(self) -> LinkCounters:
        """A snapshot of the counters."""
        c = self.session.counters.copy()
        c.telemetry_dropped = self.telemetry.dropped
        c.callback_errors = self._callback_errors
        return c

    # ------------------------------------------------------------------ life cycle
    def open(self, wait_s: float | None = None) -> bool:
        """Wait for the board's ``BOOT``, handshake; True when ready (virtual time passes).

        Parameters
        ----------
        wait_s : float or None [s]
            virtual time to wait at most (None: the session's boot and handshake time-outs).

        Raises
        ------
        LinkError
            When the device was closed or the firmware is incompatible.
        """
        if self._closed:
            raise LinkError("virtual: the device is closed")
        s = self.session
        if s.state != READY:
            if wait_s is None:
                wait_s = s.boot_timeout_s + s.handshake_timeout_s * s.handshake_attempts + 1
            self._handle(s.connect(self.clock.now(), fresh=False))
            self.advance_to(self.clock.now() + wait_s, until=lambda: s.state == READY or s.fatal)
        if s.fatal:
            raise LinkError(s.last_error)
        return s.state == READY

    def close(self, timeout_s: float = 1.0) -> None:
        """Send ``CLOSE`` (best effort), stop heartbeats. Idempotent.

        Parameters
        ----------
        timeout_s : float [s]
            unused: kept for the ``SerialLink`` interface (the ``CLOSE`` waits 0.2 s).
        """
        if self._closed:
            return
        if self.session.state == READY:
            self._command("CLOSE", (), 0.2)
        self._closed = True
        self._handle(self.session.close(self.clock.now()))
        if self.clock.driver == self.advance_to:
            self.clock.driver = None

    def __enter__(self) -> VirtualDevice:
        if not self.open():
            self.close()
            raise LinkError(self.last_error or "virtual: no handshake")
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def wait_state(self, state: str, timeout_s: float) -> bool:
        """Run until the device is in ``state`` (True) or ``timeout_s`` passed (False).

        Parameters
        ----------
        state : str
            a session state, e.g. :data:`~softtwin.serial.events.READY`.
        timeout_s : float [s]
            virtual time to wait at most.
        """
        self.advance_to(self.clock.now() + timeout_s, until=lambda: self.session.state == state)
        return self.session.state == state

    def get_telemetry(self, timeout_s: float | None = 0.0) -> Sample | None:
        """Oldest queued sample, running up to ``timeout_s`` for one; None if none came.

        Parameters
        ----------
        timeout_s : float or None [s]
            virtual time to run for a sample (0 or None: only what is queued).
        """
        if not len(self.telemetry) and timeout_s:
            horizon = 3600.0 if timeout_s is None else timeout_s
            self.advance_to(self.clock.now() + horizon, until=lambda: len(self.telemetry) > 0)
        return self.telemetry.get(0.0)

    # ------------------------------------------------------------------ the session's I/O
    def _command(self, verb: str, args: tuple, timeout_s: float | None) -> CommandResult:
        data, cmd = self.session.command(verb, args, self.clock.now(), timeout_s)
        self._send(data)
        if cmd.result is None:  # the session times it out at its deadline, at the latest
            self.advance_to(cmd.deadline_s + 1.0, until=lambda: cmd.result is not None)
        return cmd.result or CommandResult(False, REASON_TIMEOUT, self.clock.now() - cmd.sent_s, cmd.seq, "no result")

    def _handle(self, events: list) -> None:
        """Deliver the samples, report the state changes; connect again after a loss."""
        for ev in events:
            if isinstance(ev, (TofSample, ImuSample, StatusSample)):
                self.telemetry.put(ev)
                if self._on_telemetry is not None:
                    try:
                        self._on_telemetry(ev)
                    except Exception:
                        self._callback_errors += 1
            elif isinstance(ev, STATE_CHANGES):
                if self._on_state is not None:
                    try:
                        self._on_state(ev.state)
                    except Exception:
                        self._callback_errors += 1
                if (
                    isinstance(ev, Lost) and not ev.fatal and not ev.board_reset and not self._closed
                ):  # no port to reopen: listen for the board again
                    self._handle(self.session.connect(self.clock.now()))

    def _send(self, data: bytes) -> None:
        if not data:
            return
        f = self.faults["tx"]
        if not f.active:
            self.firmware.feed(data)
            return
        now = self.clock.now()
        for line in _lines(data):
            out = f.apply(line, now)
            if out is None:
                continue
            t, line = out
            if t > now:
                self._n += 1
                heapq.heappush(self._tx_heap, (t, self._n, line))
            else:
                self.firmware.feed(line)

    # ------------------------------------------------------------------ fault switches
    def reset_board(self, cause: str = "EXT") -> None:
        """Reset the board now (it sends ``BOOT``; its state is lost; the device recovers).

        Parameters
        ----------
        cause : str
            the ``BOOT`` frame's reset cause, one of :data:`~softtwin.serial.protocol.RESET_CAUSES`.
        """
        self.firmware.boot(cause)

    def set_line_faults(self, direction: str = "rx", **kw) -> None:
        """Configure frame faults of one or both directions of the line.

        Parameters
        ----------
        direction : str
            ``"rx"`` (firmware -> host), ``"tx"`` (host -> firmware) or ``"both"``.
        **kw
            ``drop``, ``corrupt``, ``delay_s``: see :meth:`LineFaults.configure`.
        """
        dirs = ("tx", "rx") if direction == "both" else (direction,)
        for d in dirs:
            if d not in self.faults:
                raise ValueError(f"direction {direction!r} is not 'rx', 'tx' or 'both'")
            self.faults[d].configure(**kw)

    # ------------------------------------------------------------------ running
    def advance(self, dt_s: float) -> None:
        """Run robot, firmware and host for ``dt_s`` of virtual time.

        Parameters
        ----------
        dt_s : float [s]
            how long, >= 0.
        """
        if not (isinstance(dt_s, (int, float)) and math.isfinite(dt_s) and dt_s >= 0):
            raise ValueError(f"advance: dt_s {dt_s!r} must be a finite number >= 0 [s]")
        self.advance_to(self.clock.now() + dt_s)

    def advance_to(self, t_end_s: float, until: Callable[[], bool] | None = None) -> None:
        """Run up to clock time ``t_end_s`` (or until ``until()`` is true), event by event.

        Parameters
        ----------
        t_end_s : float [s]
            the virtual clock time to stop at.
        until : callable () -> bool, optional
            checked after each event: True stops early.
        """
        clock, fw, s = self.clock, self.firmware, self.session
        end_ns = int(round(t_end_s * 1e9))
        same = 0
        while True:
            now_ns = clock.now_ns()
            t_ns = min(fw.next_event_ns(), end_ns)
            for t in (
                s.next_deadline_s(),
                self._tx_heap[0][0] if self._tx_heap else math.inf,
                self._rx_heap[0][0] if self._rx_heap else math.inf,
            ):
                if t < math.inf:
                    t_ns = min(t_ns, int(math.ceil(t * 1e9)))
            if t_ns > now_ns:
                clock.advance_to_ns(t_ns)
                same = 0
            else:
                same += 1
                if same > 8:  # nothing moves at this instant: let a microsecond pass
                    clock.advance_ns(1000)
                    same = 0
            self._host_io()
            fw.tick()
            self._pump()
            if until is not None and until():
                return
            if clock.now_ns() >= end_ns:
                return

    def _host_io(self) -> None:
        """Delayed host lines due now; the session's timers (heartbeat, handshake, time-outs)."""
        now = self.clock.now()
        while self._tx_heap and self._tx_heap[0][0] <= now:
            self.firmware.feed(heapq.heappop(self._tx_heap)[2])
        events = self.session.tick(now)
        self._send(self.session.data_to_send())
        self._handle(events)

    def _pump(self) -> None:
        """Hand what the firmware sent (through the line's faults) to the session."""
        data = self.firmware.take_output()
        now = self.clock.now()
        f = self.faults["rx"]
        if data and f.active:
            for line in _lines(data):
                out = f.apply(line, now)
                if out is not None:
                    self._n += 1
                    heapq.heappush(self._rx_heap, (out[0], self._n, out[1]))
            data = b""
        while self._rx_heap and self._rx_heap[0][0] <= now:
            data += heapq.heappop(self._rx_heap)[2]
        if data:
            events = self.session.receive_bytes(data, now)
            self._send(self.session.data_to_send())
            self._handle(events)
