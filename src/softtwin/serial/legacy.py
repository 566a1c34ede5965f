"""Adapter for the original PETER firmware (before protocol v1).

The original firmware speaks plain text at 115200 baud, without checksums, sequence numbers,
acknowledgements or watchdog:

- ``f,<valve>,<ms>``: open the inflate (fill) valve ``valve`` for ``ms`` milliseconds,
- ``e,<valve>,<ms>``: open the vent (exhaust) valve for ``ms`` milliseconds,
- ``M``: measure; the board answers with the IMU Euler angles in degrees, as comma-separated
  floats (one line for all modules, or one line per module). There is no TOF on this path.

Valves are numbered 0..5 across the two modules: ``valve = 3 * (module - 1) + actuator``.

:class:`LegacyLink` offers the public methods of :class:`softtwin.serial.link.SerialLink` that make
sense here, so that the server can drive either. What differs, and why:

- **No acknowledgements**: a command that was written returns ``ok=True`` with
  ``confirmed=False`` and reason ``"unconfirmed"``: the adapter cannot know whether the board
  executed it.
- **No watchdog on the board**: every pulse the adapter sends is timed by the board
  (1 .. ``pulse_max_s``, never 0 or open-ended), so a host that dies leaves no valve open for
  longer than one pulse. There is no command that closes a valve: :meth:`LegacyLink.close_all`
  is unsupported (every pulse ends by itself) and :meth:`LegacyLink.estop` vents every actuator
  for ``pulse_max_s`` and latches a host-side ESTOP (inflation refused with ``FAULT`` until
  :meth:`LegacyLink.reset_faults`).
- **Vent pulses must be longer than fill pulses**: venting is about :data:`VENT_RATIO` (3.5)
  times slower than filling on PETER, and the recorded data always vent an actuator for at
  least 3.5 times its last fill. The adapter enforces this: a vent shorter than
  ``min_vent_ratio`` times the last fill pulse of the same actuator (capped at ``pulse_max_s``)
  is refused with reason ``RANGE`` and nothing is sent; once such a vent was sent, the next
  vents of that actuator are free until it is filled again. ``min_vent_ratio=0`` turns it off.
- **Fill accounting on the host**: as the v1 firmware does on the board, the adapter counts the
  cumulative inflation of each actuator (+ms per fill ms, -ms/3.5 per vent ms, never below 0)
  and refuses a fill that would exceed ``fill_max_s`` (reason ``LIMIT``).
- Telemetry: the adapter polls ``M`` at ``poll_hz`` and delivers
  :class:`softtwin.serial.link.ImuSample` objects in radians; ``t_s`` is the host arrival time
  (``time.monotonic``): the board sends no clock. Roll and pitch are taken to follow the
  docs/design.md convention (n = Rx(roll) Ry(pitch) e_z); the field order of the answer is
  ``euler_order`` (default ``yaw,roll,pitch`` per module, the BNO055's Euler order).
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable, Sequence

import serial
from softtwin.serial import protocol as p
from softtwin.serial.link import (
    CLOSED,
    CONNECTING,
    LOST,
    READY,
    REASON_CLOSED,
    REASON_LINK_LOST,
    REASON_NOT_READY,
    REASON_UNCONFIRMED,
    REASON_UNSUPPORTED,
    CommandResult,
    ImuSample,
    LinkError,
    LinkInfo,
    Sample,
    _LinkBase,
    _Lost,
    log,
)
from softtwin.serial.protocol import VENT_RATIO

__all__ = ["LegacyLink", "VENT_RATIO", "LEGACY_MAX_LINE"]

#: Longest answer line the adapter accepts [bytes]; longer ones are dropped whole.
LEGACY_MAX_LINE = 256
_EULER_NAMES = ("yaw", "roll", "pitch", "_")


class LegacyLink(_LinkBase):
    """Drive the original PETER firmware (no checksums, no acknowledgements, no watchdog).

    Parameters
    ----------
    port_url : str
        Device path or pyserial URL.
    baud : int
        Default 115200.
    modules : int
        Number of modules (default 2).
    actuators_per_module : int
        Default 3: valves 0..5 on PETER.
    pulse_max_s : float [s]
        Longest pulse sent (default 2.0).
    fill_max_s : float [s]
        Host-side cumulative inflation limit per actuator (default 6.0).
    min_vent_ratio : float
        A vent must last at least this many times the last fill of the same actuator
        (default :data:`VENT_RATIO` = 3.5; 0 disables the check).
    euler_order : sequence of str
        Names of the floats of one module in the ``M`` answer, among ``yaw``, ``roll``,
        ``pitch`` and ``_`` (ignored). Default ``("yaw", "roll", "pitch")``.
    poll_hz : float [Hz]
        Rate of ``M`` requests (default 20).
    boot_s : float [s]
        Opening the port resets the Arduino: nothing is sent for this long (default 2.0).
    silence_timeout_s : float [s]
        No valid answer for this long -> the link is lost and the port reopened.
    reconnect_delay_s, read_timeout_s, write_timeout_s : float [s]
    queue_size : int
    port_factory, on_telemetry, on_state, reconnect
        As for :class:`softtwin.serial.link.SerialLink`.
    eol : bytes
        Line end of the commands (default LF).
    """

    def __init__(
        self,
        port_url: str,
        baud: int = 115200,
        *,
        modules: int = 2,
        actuators_per_module: int = 3,
        pulse_max_s: float = 2.0,
        fill_max_s: float = 6.0,
        min_vent_ratio: float = VENT_RATIO,
        euler_order: Sequence[str] = ("yaw", "roll", "pitch"),
        poll_hz: float = 20.0,
        boot_s: float = 2.0,
        silence_timeout_s: float = 1.0,
        reconnect_delay_s: float = 0.5,
        read_timeout_s: float = 0.02,
        write_timeout_s: float = 0.5,
        queue_size: int = 1024,
        port_factory: Callable[[], serial.SerialBase] | None = None,
        on_telemetry: Callable[[Sample], None] | None = None,
        on_state: Callable[[str], None] | None = None,
        reconnect: bool = True,
        eol: bytes = b"\n",
    ) -> None:
        super().__init__(
            port_url, baud, port_factory, read_timeout_s, write_timeout_s, queue_size, on_telemetry, on_state
        )
        order = tuple(euler_order)
        if (
            not order
            or any(n not in _EULER_NAMES for n in order)
            or order.count("roll") != 1
            or order.count("pitch") != 1
        ):
            raise ValueError(
                f"LegacyLink: euler_order {order!r} must name 'roll' and 'pitch' once each, from {_EULER_NAMES}"
            )
        if not (math.isfinite(poll_hz) and poll_hz > 0):
            raise ValueError(f"LegacyLink: poll_hz {poll_hz!r} must be > 0 [Hz]")
        if not (math.isfinite(min_vent_ratio) and min_vent_ratio >= 0):
            raise ValueError(f"LegacyLink: min_vent_ratio {min_vent_ratio!r} must be >= 0")
        pulse_max_ms = int(round(pulse_max_s * 1000.0))
        fill_max_ms = int(round(fill_max_s * 1000.0))
        limits = p.RobotLimits(modules, (actuators_per_module,) * modules, pulse_max_ms, fill_max_ms, 1)
        self.limits = limits
        self._info = LinkInfo(
            port_url,
            0,
            "legacy",
            modules,
            limits.actuators,
            pulse_max_ms / 1000.0,
            fill_max_ms / 1000.0,
            0.0,
            None,
            limits,
        )
        self.min_vent_ratio = float(min_vent_ratio)
        self.euler_order = order
        self.poll_hz = float(poll_hz)
        self.boot_s = boot_s
        self.silence_timeout_s = silence_timeout_s
        self.reconnect_delay_s = reconnect_delay_s
        self.reconnect = reconnect
        self.eol = eol
        n = limits.total_actuators
        self._fill_ms = [0.0] * n  # host-side cumulative inflation [ms]
        self._last_fill_ms = [0] * n  # last fill pulse not yet matched by a long vent
        self._estop_latched = False
        self._asm = p.LineAssembler(LEGACY_MAX_LINE)
        self._last_rx = 0.0
        self._answer_index = 0
        self.unconfirmed = 0

    # ----------------------------------------------------------------- public API
    @property
    def info(self) -> LinkInfo:
        """The configured robot (legacy: ``proto`` 0, ``watchdog_s`` 0 = none)."""
        return self._info

    @property
    def fills_s(self) -> tuple[float, ...]:
        """Host-side estimate of the cumulative inflation per actuator [s]."""
        with self._lock:
            return tuple(f / 1000.0 for f in self._fill_ms)

    @staticmethod
    def valve(module: int, actuator: int, actuators_per_module: int = 3) -> int:
        """Legacy valve number (0-based across modules) of an actuator.

        Parameters
        ----------
        module : int
            1-based module index.
        actuator : int
            0-based actuator index within the module.
        actuators_per_module : int
            3 on PETER.
        """
        return (module - 1) * actuators_per_module + actuator

    def open(self, wait_s: float | None = None) -> bool:
        """Start the threads and wait for the boot delay; True when ready.

        Parameters
        ----------
        wait_s : float [s], optional
            Default: ``boot_s`` + 1 s.
        """
        with self._lock:
            if self._closed:
                raise LinkError(f"{self.port_url}: the link is closed")
            if not self._started:
                self._started = True
                t = threading.Thread(target=self._run, name=f"legacy-io {self.port_url}", daemon=True)
                self._threads.append(t)
                t.start()
        return self.wait_state(READY, self.boot_s + 1.0 if wait_s is None else wait_s)

    def close(self, timeout_s: float = 1.0) -> None:
        """Stop the threads and close the port (every pulse ends by itself). Idempotent.

        Parameters
        ----------
        timeout_s : float [s]
            Longest wait for each thread to end.
        """
        with self._lock:
            if self._closed:
                return
            self._closed = True
        self._stop.set()
        for t in self._threads:
            if t is not threading.current_thread():
                t.join(timeout_s)
        self._close_port()
        self._set_state(CLOSED)

    def inflate(self, module: int, actuator: int, duration_s: float, timeout_s: float | None = None) -> CommandResult:
        """Send ``f,<valve>,<ms>``: fill one actuator for ``duration_s`` [s] (unconfirmed).

        Refused without sending: out of range (``RANGE``), past ``fill_max_s`` (``LIMIT``),
        while the host-side ESTOP is latched (``FAULT``).

        Parameters
        ----------
        module : int
            1-based module index.
        actuator : int
            0-based actuator index within the module.
        duration_s : float [s]
            Pulse length, rounded to the nearest ms; up to ``pulse_max_s``.
        timeout_s : float [s], optional
            Ignored (the legacy firmware does not answer).
        """
        ms, idx, err = self._check("f", module, actuator, duration_s)
        if err is not None:
            return err
        with self._lock:
            if self._estop_latched:
                return CommandResult(False, p.FAULT, detail="ESTOP latched on the host: reset_faults() first")
            if self._fill_ms[idx] + ms > self.limits.fill_max_ms:
                return CommandResult(
                    False,
                    p.LIMIT,
                    detail=(
                        f"not sent: fill of module {module} actuator {actuator} would reach "
                        f"{(self._fill_ms[idx] + ms) / 1000.0:.3f} s > {self._info.fill_max_s:g} s"
                    ),
                )
        result = self._send(f"f,{idx},{ms}")
        if result.ok:
            with self._lock:
                self._fill_ms[idx] += ms
                self._last_fill_ms[idx] = ms
        return result

    def vent(self, module: int, actuator: int, duration_s: float, timeout_s: float | None = None) -> CommandResult:
        """Send ``e,<valve>,<ms>``: vent one actuator for ``duration_s`` [s] (unconfirmed).

        Refused without sending when shorter than ``min_vent_ratio`` times the last fill of
        that actuator (reason ``RANGE``), or out of range.

        Parameters
        ----------
        module : int
            1-based module index.
        actuator : int
            0-based actuator index within the module.
        duration_s : float [s]
            Pulse length, rounded to the nearest ms; up to ``pulse_max_s``.
        timeout_s : float [s], optional
            Ignored (the legacy firmware does not answer).
        """
        ms, idx, err = self._check("e", module, actuator, duration_s)
        if err is not None:
            return err
        with self._lock:
            need = min(self.limits.pulse_max_ms, int(math.ceil(self.min_vent_ratio * self._last_fill_ms[idx])))
        if ms < need:
            return CommandResult(
                False,
                p.RANGE,
                detail=(
                    f"not sent: vent of {ms} ms on module {module} actuator {actuator} is shorter "
                    f"than {self.min_vent_ratio:g} x its last fill ({self._last_fill_ms[idx]} ms): "
                    f"venting is slower than filling on PETER, vent at least {need} ms"
                ),
            )
        result = self._send(f"e,{idx},{ms}")
        if result.ok:
            self._vented(idx, ms)
        return result

    def close_all(self, timeout_s: float | None = None) -> CommandResult:
        """Unsupported: the legacy firmware cannot close a valve; pulses end by themselves.

        Parameters
        ----------
        timeout_s : float [s], optional
            Ignored (the legacy firmware does not answer).
        """
        return CommandResult(
            False,
            REASON_UNSUPPORTED,
            detail=(
                "the legacy firmware has no close command; every pulse ends by itself within "
                f"{self._info.pulse_max_s:g} s"
            ),
        )

    def estop(self, timeout_s: float | None = None) -> CommandResult:
        """Vent every actuator for ``pulse_max_s`` and latch a host-side ESTOP (unconfirmed).

        Parameters
        ----------
        timeout_s : float [s], optional
            Ignored (the legacy firmware does not answer).
        """
        with self._lock:
            self._estop_latched = True
        ms = self.limits.pulse_max_ms
        results = [self._send(f"e,{idx},{ms}") for idx in range(self.limits.total_actuators)]
        for idx, r in enumerate(results):
            if r.ok:
                self._vented(idx, ms)
        bad = [r for r in results if not r.ok]
        if bad:
            return CommandResult(
                False,
                bad[0].reason,
                sum(r.latency_s for r in results),
                None,
                f"ESTOP: {len(bad)} of {len(results)} vent commands not sent: {bad[0].detail}",
            )
        return CommandResult(
            True,
            REASON_UNCONFIRMED,
            sum(r.latency_s for r in results),
            None,
            f"vented all {len(results)} actuators for {ms} ms; the legacy firmware sends no acknowledgement",
            confirmed=False,
        )

    def reset_faults(self, timeout_s: float | None = None) -> CommandResult:
        """Clear the host-side ESTOP latch (the board has none).

        Parameters
        ----------
        timeout_s : float [s], optional
            Ignored (the legacy firmware does not answer).
        """
        with self._lock:
            if self._closed:
                return CommandResult(False, REASON_CLOSED, detail="the link is closed")
            self._estop_latched = False
        return CommandResult(True, "", detail="host-side ESTOP latch cleared", confirmed=True)

    def set_rate(self, hz: int, timeout_s: float | None = None) -> CommandResult:
        """Set the ``M`` polling rate (host side).

        Parameters
        ----------
        hz : int [Hz]
            1..100 (else refused, reason ``RANGE``).
        timeout_s : float [s], optional
            Ignored (nothing is sent).
        """
        if not p.RATE_MIN_HZ <= hz <= p.RATE_MAX_HZ:
            return CommandResult(False, p.RANGE, detail=f"rate {hz} Hz outside {p.RATE_MIN_HZ}..{p.RATE_MAX_HZ}")
        self.poll_hz = float(hz)
        return CommandResult(True, "", detail="legacy: host-side polling rate", confirmed=True)

    # ----------------------------------------------------------------- internals
    def _check(self, kind: str, module: int, actuator: int, duration_s: float):
        for name, v in (("module", module), ("actuator", actuator)):
            if isinstance(v, bool) or not isinstance(v, int):
                raise TypeError(f"legacy {kind}: {name} {v!r} must be an int")
        if not isinstance(duration_s, (int, float)) or not math.isfinite(duration_s):
            raise ValueError(f"legacy {kind}: duration_s {duration_s!r} is not a finite number [s]")
        ms = int(round(duration_s * 1000.0))
        why = self.limits.check_pulse(module, actuator, ms)
        if why:
            return ms, 0, CommandResult(False, p.RANGE, detail=f"not sent: {why}")
        return ms, self.limits.index(module, actuator), None

    def _vented(self, idx: int, ms: int) -> None:
        with self._lock:
            self._fill_ms[idx] = max(0.0, self._fill_ms[idx] - ms / VENT_RATIO)
            self._last_fill_ms[idx] = 0

    def _send(self, text: str) -> CommandResult:
        with self._lock:
            if self._closed:
                return CommandResult(False, REASON_CLOSED, detail="the link is closed")
            port = self._port if self._state == READY else None
            state = self._state
        if port is None:
            return CommandResult(False, REASON_NOT_READY, detail=f"link is {state}")
        t0 = time.monotonic()
        try:
            with self._tx_lock:
                self._write(port, text.encode("ascii") + self.eol)
        except _Lost as e:
            self._lost_reason = str(e)
            return CommandResult(False, REASON_LINK_LOST, 0.0, None, str(e))
        with self._lock:
            self.unconfirmed += 1
        return CommandResult(
            True,
            REASON_UNCONFIRMED,
            time.monotonic() - t0,
            None,
            f"sent {text!r}; the legacy firmware sends no acknowledgement",
            confirmed=False,
        )

    _lost_reason: str | None = None

    def _run(self) -> None:
        first = True
        while not self._stop.is_set():
            if not first:
                self._set_state(LOST)
                if not self.reconnect or self._sleep(self.reconnect_delay_s):
                    break
                self._set_state(CONNECTING)
            first = False
            try:
                port = self._open_port()
            except Exception as e:  # noqa: BLE001
                self.last_error = f"cannot open {self.port_url}: {e}"
                continue
            with self._lock:
                self._port = port
            self._lost_reason = None
            self._asm.reset()
            try:
                self._serve(port)
            except _Lost as e:
                self.last_error = str(e)
                log.info("%s: legacy link lost: %s", self.port_url, e)
            finally:
                self._close_port()

    def _serve(self, port: serial.SerialBase) -> None:
        boot_end = time.monotonic() + self.boot_s
        while time.monotonic() < boot_end:  # the Arduino resets: send nothing
            if self._stop.is_set():
                raise _Lost("closed")
            self._lines(port)
        self._set_state(READY)
        self._last_rx = time.monotonic()
        next_poll = time.monotonic()
        while not self._stop.is_set():
            now = time.monotonic()
            if now >= next_poll:
                next_poll = max(next_poll + 1.0 / self.poll_hz, now)
                with self._tx_lock:
                    self._write(port, b"M" + self.eol)
                self._answer_index = 0
            self._lines(port)
            if self._lost_reason:
                raise _Lost(self._lost_reason)
            quiet = time.monotonic() - self._last_rx
            if quiet > max(self.silence_timeout_s, 3.0 / self.poll_hz):
                raise _Lost(f"silence: no answer to M for {quiet:.2f} s")
        raise _Lost("closed")

    def _lines(self, port: serial.SerialBase) -> None:
        data = self._read(port)
        if not data:
            return
        now = time.monotonic()
        before = self._asm.oversized
        lines = self._asm.feed(data)
        corrupt = self._asm.oversized - before
        ok = 0
        samples: list[ImuSample] = []
        for line in lines:
            got = self._parse(line, now)
            if got is None:
                text = line.strip()
                if text:
                    corrupt += 1
                continue
            ok += 1
            samples.extend(got)
        with self._lock:
            self._counters.frames_ok += ok
            self._counters.frames_corrupt += corrupt
            if ok:
                self._last_rx = now
        for s in samples:
            self._deliver(s)

    def _parse(self, line: bytes, now: float) -> list[ImuSample] | None:
        try:
            text = line.decode("ascii").strip()
            values = [float(v) for v in text.split(",")]
        except (UnicodeDecodeError, ValueError):
            return None
        if not values or not all(math.isfinite(v) for v in values):
            return None
        k = len(self.euler_order)
        modules = self.limits.modules
        if len(values) == k * modules:
            first = 1
        elif len(values) == k and self._answer_index < modules:
            first = self._answer_index + 1
        else:
            return None
        self._answer_index = first - 1 + len(values) // k
        out = []
        for i in range(len(values) // k):
            named = dict(zip(self.euler_order, values[i * k : (i + 1) * k]))
            if abs(named["roll"]) > 180.0 or abs(named["pitch"]) > 180.0:
                return None
            out.append(
                ImuSample(
                    first + i,
                    math.radians(named["roll"]),
                    math.radians(named["pitch"]),
                    -1,
                    p.ImuStatus.OK,
                    now,
                    now,
                    None,
                )
            )
        return out
