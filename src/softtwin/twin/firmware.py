"""The robot's firmware, in Python: serial protocol v1 exactly as ``firmware/`` answers it.

:class:`FirmwareEmulator` is a line-for-line port of the C++ core (``firmware/src/core``:
``Controller::step``, ``ValveBank``) on top of :mod:`softtwin.serial.protocol` (framing, sequence
window and refusal order through :class:`~softtwin.serial.protocol.CommandGate`, the same gate the
shared vectors check). One loop iteration, :meth:`FirmwareEmulator.tick`, does what
``Controller::step`` does, in the same order:

1. integrate the valve pulses up to now (pulses end on time, fills are current),
2. emergency-stop input: a press vents everything and latches ``ESTOP``,
3. receive: bytes -> bounded line assembler -> frame checks -> sequence window -> command,
   answered with ``VER``/``ACK``/``NAK`` (``HB`` never; dropped lines never, they count in
   ``rx_bad``); every valid frame feeds the watchdog and clears its fault,
4. watchdog: no valid host frame for ``watchdog_ms`` -> every valve closed (but the vents of
   an emergency stop), fault ``WATCHDOG``,
5. sensors: a ``TOF`` frame for each new reading, stamped with its sample time; a module whose
   TOF said nothing for 3 periods gets a ``TIMEOUT`` frame,
6. telemetry at the ``RATE``: ``STA`` first, then one ``IMU`` frame per module (the IMU's
   latest 100 Hz output, stamped with the time it is read, as the board does; ``NO_SENSOR``
   before its first sample, ``TIMEOUT`` when it has been silent for ``IMU_STALE_MS``).

Times on the wire are firmware milliseconds since boot (``t_ms``, unsigned 32 bit), derived
from the clock's integer nanoseconds, so a virtual clock gives exact, reproducible ms.

The serial line is modelled at ``baud`` (default 115200, 10 bits a byte): frames leave one
after the other, :meth:`FirmwareEmulator.take_output` returns the bytes that are through by
now, and a telemetry frame is only queued when ``TX_ANSWER_RESERVE`` bytes stay free in the
transmit buffer afterwards (as on the board: an answer always fits, telemetry is dropped whole
under congestion and the host sees the gap in the sequence numbers). ``baud=None`` gives an
infinitely fast line. Host -> firmware bytes arrive when :meth:`FirmwareEmulator.feed` is
called (their transmission time is not modelled).

The robot behind the firmware is any object with ``step(t_s)``, ``set_valves(inflate, vent)``,
``readings_due(t_s, imu: bool)`` (TOF readings always, IMU samples when ``imu``: the firmware
asks at its telemetry ticks only) and, optionally, ``next_sample_s()`` (the
:class:`~softtwin.twin.robot.SimulatedRobot`); ``sim=None`` is a board with no robot
attached (sensors time out, valves drive nothing).
"""

from __future__ import annotations

import collections
from dataclasses import dataclass
from fractions import Fraction
from typing import Any

import numpy as np

from softtwin.model.robot import Robot
from softtwin.serial import protocol as p
from softtwin.twin.clock import Clock, RealClock
from softtwin.twin.robot import ImuReading, TofReading

__all__ = [
    "FirmwareEmulator",
    "FW_VERSION",
    "TOF_PERIOD_MS",
    "TOF_STALE_MS",
    "TOF_MAX_MM",
    "IMU_STALE_MS",
    "TX_ANSWER_RESERVE",
    "TX_BUFFER_BYTES",
    "RX_BUFFER_BYTES",
    "DEFAULT_BAUD",
    "CLOSED",
    "INFLATE",
    "VENT",
]

FW_VERSION = "1.0.0"
#: VL53L0X continuous timed mode period [ms] (config.h TOF_PERIOD_MS).
TOF_PERIOD_MS = 140
#: No TOF result for this long -> a TIMEOUT frame [ms] (config.h TOF_STALE_MS).
TOF_STALE_MS = 3 * TOF_PERIOD_MS
#: An IMU whose latest sample is older than this is reported as TIMEOUT [ms].
IMU_STALE_MS = 50
#: A reading at or above this is OUT_OF_RANGE (the VL53L0X's "no target" value) [mm].
TOF_MAX_MM = 8190
#: TX room that telemetry must leave for an answer [bytes] (config.h TX_ANSWER_RESERVE).
TX_ANSWER_RESERVE = 56
#: Transmit buffer of the emulated UART [bytes] (the board's: -DSERIAL_TX_BUFFER_SIZE=256).
TX_BUFFER_BYTES = 256
#: Receive buffer of the emulated UART [bytes]; bytes beyond it are lost (counted). Larger
#: than the board's 128: the board drains it every few microseconds, the emulator's loop
#: runs far less often and gets the host's bytes in chunks.
RX_BUFFER_BYTES = 16384
DEFAULT_BAUD = 115200
#: Bytes sent to the host but not yet taken are kept up to this many (oldest lost first).
_OUT_KEEP_BYTES = 1 << 16

CLOSED, INFLATE, VENT = 0, 1, 2
_VALVE_CHAR = {CLOSED: p.VALVE_CLOSED, INFLATE: p.VALVE_INFLATING, VENT: p.VALVE_VENTING}
_U32 = 0xFFFFFFFF
_NS_PER_MS = 1_000_000

# Fill bookkeeping in integer units, as the firmware does: with VENT_RATIO a / b, a ms of
# inflation adds a units and a ms of venting removes b (3.5 = 7 / 2: 7 and 2).
_RATIO = Fraction(p.VENT_RATIO).limit_denominator(100)
FILL_UNITS_PER_INFLATE_MS = _RATIO.numerator
FILL_UNITS_PER_VENT_MS = _RATIO.denominator


@dataclass
class _Channel:
    """One actuator's valve pair (ValveBank::Channel)."""

    remaining_ms: int = 0
    fill: int = 0  # 1/FILL_UNITS_PER_INFLATE_MS ms units
    state: int = CLOSED
    estop: bool = False


class _ValveBank:
    """Port of ``ValveBank``: one timed pulse per actuator, latest command wins."""

    def __init__(self, n: int, fill_max_ms: int) -> None:
        self.n = n
        self.fill_max_units = fill_max_ms * FILL_UNITS_PER_INFLATE_MS
        self.ch = [_Channel() for _ in range(n)]
        self.last_ms = 0
        self.changed = False

    def reset(self, now_ms: int) -> None:
        self.ch = [_Channel() for _ in range(self.n)]
        self.last_ms = now_ms
        self.changed = True

    def _set(self, i: int, state: int, ms: int, estop: bool) -> None:
        c = self.ch[i]
        if c.state != state:
            self.changed = True
        c.state = state
        c.remaining_ms = 0 if state == CLOSED else ms
        c.estop = state != CLOSED and estop

    def update(self, now_ms: int) -> None:
        """Integrate fills up to ``now_ms``, end the pulses that are due."""
        elapsed = now_ms - self.last_ms
        self.last_ms = now_ms
        if elapsed <= 0:
            return
        for i, c in enumerate(self.ch):
            if c.state == CLOSED:
                continue
            dt = min(elapsed, c.remaining_ms)
            if c.state == INFLATE:
                c.fill = min(0xFFFF, c.fill + dt * FILL_UNITS_PER_INFLATE_MS)
            else:
                c.fill = max(0, c.fill - dt * FILL_UNITS_PER_VENT_MS)
            c.remaining_ms -= dt
            if c.remaining_ms == 0:
                self._set(i, CLOSED, 0, False)

    def start(self, i: int, state: int, ms: int, estop: bool = False) -> None:
        self._set(i, CLOSED if ms == 0 else state, ms, estop)

    def close_all(self) -> None:
        for i in range(self.n):
            self._set(i, CLOSED, 0, False)

    def close_all_but_estop(self) -> None:
        for i, c in enumerate(self.ch):
            if not c.estop:
                self._set(i, CLOSED, 0, False)

    def vent_all(self, ms: int) -> None:
        for i in range(self.n):
            self._set(i, VENT, ms, True)

    def inflate_allowed(self, i: int, ms: int) -> bool:
        return self.ch[i].fill + ms * FILL_UNITS_PER_INFLATE_MS <= self.fill_max_units

    def at_limit(self, i: int) -> bool:
        return not self.inflate_allowed(i, 1)

    def fill_ms(self, i: int) -> int:
        """Rounded up: the host never sees room it lacks."""
        f = self.ch[i].fill
        return -(-f // FILL_UNITS_PER_INFLATE_MS)

    def fill_exact_ms(self, i: int) -> float:
        """The fill as a float [ms] (for the gate: exact comparison with the unit count)."""
        return self.ch[i].fill / FILL_UNITS_PER_INFLATE_MS

    def next_end_ms(self) -> int | None:
        ends = [self.last_ms + c.remaining_ms for c in self.ch if c.state != CLOSED]
        return min(ends) if ends else None


class FirmwareEmulator:
    """The firmware's behaviour (protocol, valves, limits, watchdog, telemetry) in Python.

    Parameters
    ----------
    robot : softtwin.model.robot.Robot
        Shape announced in ``VER`` (modules, actuators per module).
    sim : SimulatedRobot or None
        The robot the valves drive and the sensors read (see the module docstring).
    clock : Clock, optional
        Default :class:`~softtwin.twin.clock.RealClock`.
    fw_version : str
    reset_cause : str
        Cause announced by the first ``BOOT`` (``POWER``, ``EXT``, ``WDT``, ``BOD``, ``OTHER``).
    pulse_max_ms, fill_max_ms, watchdog_ms : int [ms]
        Limits (defaults: the protocol's 2000, 6000, 300).
    baud : int or None
        Line speed of the emulated UART [bit/s] (10 bits a byte); None: no transmission time.
    tx_buffer_bytes, rx_buffer_bytes : int [bytes]
        UART buffers.
    ms_offset : int [ms]
        Added to the firmware clock (tests of the 49.7-day wrap of ``t_ms``).

    Attributes
    ----------
    gate : softtwin.serial.protocol.CommandGate
        Sequence window, refusals, ESTOP latch.
    rate_hz : int
    tx_seq : int
        Seq of the next frame sent.
    executed : int
        Commands carried out since boot (HELLO included).
    tx_dropped : int
        Frames dropped whole since boot (telemetry under congestion, over-long frames).
    rx_overflow : int
        Received bytes lost to a full receive buffer since boot.
    boots : int
        How many times the board booted (1 after construction).
    sent : collections.deque of (t_s, bytes)
        The last 4096 frames queued for sending, with the clock time [s] (for tests).

    Examples
    --------
    >>> from softtwin.twin.clock import VirtualClock
    >>> fw = FirmwareEmulator(robot, None, VirtualClock())          # doctest: +SKIP
    >>> fw.feed(b"HELLO 0*2C5A\\n"); fw.tick(); fw.take_output()    # doctest: +SKIP
    b'BOOT 0 1.0.0 POWER*A7E4\\nVER 1 0 1 1.0.0 2 3,3 2000 6000 300*....\\n'
    """

    def __init__(
        self,
        robot: Robot,
        sim: Any = None,
        clock: Clock | None = None,
        *,
        fw_version: str = FW_VERSION,
        reset_cause: str = "POWER",
        pulse_max_ms: int = p.DEFAULT_PULSE_MAX_MS,
        fill_max_ms: int = p.DEFAULT_FILL_MAX_MS,
        watchdog_ms: int = p.DEFAULT_WATCHDOG_MS,
        baud: int | None = DEFAULT_BAUD,
        tx_buffer_bytes: int = TX_BUFFER_BYTES,
        rx_buffer_bytes: int = RX_BUFFER_BYTES,
        ms_offset: int = 0,
    ) -> None:
        self.robot = robot
        self.sim = sim
        self.clock = clock if clock is not None else RealClock()
        self.fw_version = fw_version
        self.limits = p.RobotLimits(
            robot.n_modules, robot.actuator_counts, int(pulse_max_ms), int(fill_max_ms), int(watchdog_ms)
        )
        if baud is not None and baud <= 0:
            raise ValueError(f"FirmwareEmulator: baud {baud} must be > 0 (or None)")
        if tx_buffer_bytes < 2 * TX_ANSWER_RESERVE:
            raise ValueError(
                f"FirmwareEmulator: tx_buffer_bytes {tx_buffer_bytes} must be at least {2 * TX_ANSWER_RESERVE}"
            )
        self.baud = baud
        self.tx_buffer_bytes = int(tx_buffer_bytes)
        self.rx_buffer_bytes = int(rx_buffer_bytes)
        self.ms_offset = int(ms_offset)
        self._byte_ns = None if baud is None else 10 * 10**9 / baud
        self.n_actuators = robot.n_actuators
        self._offsets = np.concatenate([[0], np.cumsum(robot.actuator_counts)]).astype(int)
        self.boots = 0
        self.sent: collections.deque = collections.deque(maxlen=4096)
        self._out = bytearray()
        self.out_lost = 0
        self._estop_pressed = False
        self.boot(reset_cause)

    # ------------------------------------------------------------------ boot / reset
    def boot(self, reset_cause: str = "EXT") -> None:
        """Reset the board: every state lost, valves closed, ``BOOT`` sent.

        Bytes received but not processed and frames not yet transmitted are lost; the
        simulated robot keeps its air (its valves close).

        Parameters
        ----------
        reset_cause : str
            the ``BOOT`` frame's cause, one of :data:`~softtwin.serial.protocol.RESET_CAUSES`.
        """
        if reset_cause not in p.RESET_CAUSES:
            raise ValueError(f"reset_cause {reset_cause!r} not one of {', '.join(p.RESET_CAUSES)}")
        self._boot_ns = self.clock.now_ns()
        now = 0
        self.gate = p.CommandGate(self.limits, fill_ms=self._gate_fill_ms, estop_input=lambda: self._estop_pressed)
        self._asm = p.LineAssembler(max_line=p.MAX_LINE)
        self._rx = bytearray()
        # (done_ns, bytes, is_answer) of the frames not yet through the line
        self._txq: collections.deque = collections.deque()
        self._tx_free_ns = self._boot_ns
        self.valves = _ValveBank(self.n_actuators, self.limits.fill_max_ms)
        self.valves.reset(now)
        self.tx_seq = 0
        self.executed = 0
        self.tx_dropped = 0
        self.rx_overflow = 0
        self.rate_hz = p.DEFAULT_RATE_HZ
        self._next_tel_ms = now + self._period_ms()
        self._last_rx_ms = now
        self._watchdog = False
        self._estop_input = False
        M = self.robot.n_modules
        self._tof_status = [int(p.TofStatus.NO_SENSOR)] * M
        self._imu_status = [int(p.ImuStatus.NO_SENSOR)] * M
        self._tof_last_ms = [now] * M
        self._tof_pending: list[TofReading] = []
        self._imu_latest: list[ImuReading | None] = [None] * M
        self.boots += 1
        self._apply_valves()
        self._send(p.BootFrame(self._next_seq(), self.fw_version, reset_cause), True)

    reset = boot

    # ------------------------------------------------------------------ I/O
    def feed(self, data: bytes) -> None:
        """Bytes from the host arrive in the receive buffer (processed by :meth:`tick`).

        Bytes that do not fit in ``rx_buffer_bytes`` are lost (``rx_overflow``).

        Parameters
        ----------
        data : bytes
            what the host wrote, any cut.
        """
        data = bytes(data)
        room = self.rx_buffer_bytes - len(self._rx)
        if len(data) > room:
            self.rx_overflow += len(data) - max(room, 0)
            data = data[: max(room, 0)]
        self._rx += data

    def take_output(self) -> bytes:
        """The bytes the firmware has put on the wire by now (and not taken yet)."""
        self._drain(self.clock.now_ns())
        out = bytes(self._out)
        self._out.clear()
        return out

    def close_valves(self) -> None:
        """Close every valve now (the board's outputs go low: power loss, shutdown)."""
        self.valves.update(self.millis())
        self.valves.close_all()
        self._apply_valves()

    def set_estop_input(self, pressed: bool) -> None:
        """Press or release the emergency-stop input (acts at the next tick).

        Parameters
        ----------
        pressed : bool
            press (True) or release (False).
        """
        self._estop_pressed = bool(pressed)

    @property
    def estop_input(self) -> bool:
        """Whether the emergency-stop input is pressed."""
        return self._estop_pressed

    # ------------------------------------------------------------------ state
    def millis(self) -> int:
        """Milliseconds since boot (not wrapped; the wire carries ``(millis + ms_offset) mod 2**32``)."""
        return (self.clock.now_ns() - self._boot_ns) // _NS_PER_MS

    def _wire_ms(self, ms: int) -> int:
        return (ms + self.ms_offset) & _U32

    @property
    def faults(self) -> int:
        """The ``STA faults`` bit mask now (:class:`softtwin.serial.protocol.Fault` bits)."""
        f = 0
        if self.gate.latched & p.Fault.ESTOP:
            f |= p.Fault.ESTOP
        if self._estop_input:
            f |= p.Fault.ESTOP_INPUT
        if self._watchdog:
            f |= p.Fault.WATCHDOG
        if any(s != p.TofStatus.OK for s in self._tof_status) or any(s != p.ImuStatus.OK for s in self._imu_status):
            f |= p.Fault.SENSOR
        if any(self.valves.at_limit(i) for i in range(self.n_actuators)):
            f |= p.Fault.FILL_LIMIT
        return int(f)

    @property
    def rx_bad(self) -> int:
        """Host lines dropped since boot (framing, grammar, oversize)."""
        return min(_U32, self.gate.rx_bad + self._asm.oversized)

    @property
    def watchdog_tripped(self) -> bool:
        return self._watchdog

    def valve_states(self) -> str:
        """One of ``-IV`` per actuator, as in ``STA``."""
        return "".join(_VALVE_CHAR[c.state] for c in self.valves.ch)

    def fills_ms(self) -> tuple[int, ...]:
        """Cumulative inflation per actuator [ms], rounded up, as in ``STA``."""
        return tuple(self.valves.fill_ms(i) for i in range(self.n_actuators))

    def remaining_ms(self) -> tuple[int, ...]:
        """Remaining time of each actuator's pulse [ms] (0 when closed)."""
        return tuple(c.remaining_ms for c in self.valves.ch)

    def index(self, module: int, actuator: int) -> int:
        """Flat actuator index (0-based, all modules in order) of an actuator.

        Parameters
        ----------
        module : int
            1-based module index.
        actuator : int
            0-based actuator index within the module.
        """
        return int(self._offsets[module - 1]) + actuator

    # ------------------------------------------------------------------ the loop
    def tick(self) -> None:
        """One loop iteration at the clock's now (``Controller::step``)."""
        now_ns = self.clock.now_ns()
        now = (now_ns - self._boot_ns) // _NS_PER_MS
        self.valves.update(now)
        self._apply_valves()

        pressed = self._estop_pressed
        if pressed and not self._estop_input:
            self._estop(now)
        self._estop_input = pressed

        self._receive(now)

        if not self._watchdog and now - self._last_rx_ms >= self.limits.watchdog_ms:
            self._watchdog = True
            self.valves.close_all_but_estop()
            self._apply_valves()

        self._sensors(now, now_ns)
        self._telemetry(now)
        self._drain(now_ns)

    def next_event_s(self, all_tx: bool = False) -> float:
        """Clock time [s] of the next tick that has something to do.

        Parameters
        ----------
        all_tx : bool
            every frame's end through the line is an event (see :meth:`next_event_ns`).
        """
        return self.next_event_ns(all_tx) / 1e9

    def next_event_ns(self, all_tx: bool = False) -> int:
        """Clock time [ns] of the next tick that has something to do (for virtual time).

        Pending received bytes, the next telemetry frame, the end of a pulse, the watchdog,
        a TOF time-out, the robot's next sensor sample, the next answer (BOOT, VER, ACK,
        NAK) to come through the line (telemetry frames are taken at the next tick after they
        are through, unless ``all_tx``: then every frame's end is an event). Never earlier
        than now.

        Parameters
        ----------
        all_tx : bool
            every frame's end through the line is an event.
        """
        now_ns = self.clock.now_ns()
        if self._rx or self._estop_pressed != self._estop_input:
            return now_ns
        ms = [self._next_tel_ms]
        end = self.valves.next_end_ms()
        if end is not None:
            ms.append(end)
        if not self._watchdog:
            ms.append(self._last_rx_ms + self.limits.watchdog_ms)
        ms.extend(t + TOF_STALE_MS for t in self._tof_last_ms)
        t_ns = self._boot_ns + min(ms) * _NS_PER_MS
        if self.sim is not None and hasattr(self.sim, "next_sample_s"):
            t_ns = min(t_ns, int(np.ceil(self.sim.next_sample_s() * 1e9)))
        for done, _, answer in self._txq:  # answers are through at an exact instant; telemetry
            if answer or all_tx:  # is picked up at the next tick after it is through
                t_ns = min(t_ns, int(done))
                break
        return max(t_ns, now_ns)

    # ------------------------------------------------------------------ internals
    def _period_ms(self) -> int:
        return 1000 // self.rate_hz

    def _next_seq(self) -> int:
        seq = self.tx_seq
        self.tx_seq = (seq + 1) % p.SEQ_MOD
        return seq

    def _gate_fill_ms(self, module: int, actuator: int) -> float:
        return self.valves.fill_exact_ms(self.index(module, actuator))

    def _now_s(self) -> float:
        return self.clock.now()

    def _apply_valves(self) -> None:
        """Drive the robot's valves when any changed (after stepping it to now)."""
        if not self.valves.changed:
            return
        self.valves.changed = False
        if self.sim is None:
            return
        states = [c.state for c in self.valves.ch]
        t = self._now_s()
        self.sim.step(t)
        self.sim.set_valves(np.array([s == INFLATE for s in states]), np.array([s == VENT for s in states]))

    def _estop(self, now: int) -> None:
        self.valves.update(now)
        self.valves.vent_all(self.limits.pulse_max_ms)
        self.gate.latch_estop()
        self._apply_valves()

    def _receive(self, now: int) -> None:
        if not self._rx:
            return
        data, self._rx = bytes(self._rx), bytearray()
        for line in self._asm.feed(data):
            ans = self.gate.handle_line(line)
            if ans.kind == "DROP":
                continue
            self._last_rx_ms = now  # any valid frame, even refused, proves the host is alive
            self._watchdog = False
            cmd = ans.execute
            if cmd is not None:
                self._execute(cmd, now)
            if ans.ref is None:  # never: only a DROP (skipped above) has no ref
                continue
            if ans.kind == "VER":
                L = self.limits
                self._send(
                    p.VerFrame(
                        self._next_seq(),
                        ans.ref,
                        p.PROTOCOL_VERSION,
                        self.fw_version,
                        L.modules,
                        L.actuators,
                        L.pulse_max_ms,
                        L.fill_max_ms,
                        L.watchdog_ms,
                    ),
                    True,
                )
            elif ans.kind == "ACK":
                self._send(p.AckFrame(self._next_seq(), ans.ref), True)
            elif ans.kind == "NAK":
                self._send(p.NakFrame(self._next_seq(), ans.ref, ans.reason), True)

    def _execute(self, cmd, now: int) -> None:
        self.executed += 1
        if isinstance(cmd, (p.InfFrame, p.VntFrame)):
            i = self.index(cmd.module, cmd.actuator)
            self.valves.update(now)
            self.valves.start(i, INFLATE if isinstance(cmd, p.InfFrame) else VENT, cmd.ms)
        elif isinstance(cmd, p.CloseFrame):
            self.valves.update(now)
            self.valves.close_all()
        elif isinstance(cmd, p.EstopFrame):
            self.valves.update(now)
            self.valves.vent_all(self.limits.pulse_max_ms)  # the gate latched ESTOP
        elif isinstance(cmd, p.RateFrame):
            self.rate_hz = cmd.hz
            self._next_tel_ms = now + self._period_ms()
        # HelloFrame: window reset by the gate; ResetFrame: latch cleared by the gate
        self._apply_valves()

    def _sample_ms(self, t_s: float) -> int:
        return max(0, (int(round(t_s * 1e9)) - self._boot_ns) // _NS_PER_MS)

    def _sensors(self, now: int, now_ns: int) -> None:
        if self.sim is not None:
            # the IMU is read at the telemetry rate only (read_imu() in Controller::telemetry)
            for r in self.sim.readings_due(now_ns / 1e9, imu=now >= self._next_tel_ms):
                if isinstance(r, TofReading):
                    self._tof_pending.append(r)
                elif isinstance(r, ImuReading):
                    if 1 <= r.module <= len(self._imu_latest):
                        self._imu_latest[r.module - 1] = r
        fresh: dict[int, list[TofReading]] = {}
        for r in self._tof_pending:
            fresh.setdefault(r.module - 1, []).append(r)
        self._tof_pending = []
        for m in range(self.robot.n_modules):
            if m in fresh:
                for r in fresh[m]:
                    status, mm = int(r.status), 0
                    if status == p.TofStatus.OK:
                        mm = int(round((r.distance_m or 0.0) * 1000.0))
                        if mm >= TOF_MAX_MM:
                            status, mm = int(p.TofStatus.OUT_OF_RANGE), 0
                        mm = max(mm, 0)
                    self._tof_last_ms[m] = now
                    self._tof_status[m] = status
                    self._send(
                        p.TofFrame(self._next_seq(), self._wire_ms(self._sample_ms(r.t_s)), m + 1, mm, status), False
                    )
            elif now - self._tof_last_ms[m] >= TOF_STALE_MS:
                self._tof_last_ms[m] = now
                self._tof_status[m] = int(p.TofStatus.TIMEOUT)
                self._send(p.TofFrame(self._next_seq(), self._wire_ms(now), m + 1, 0, int(p.TofStatus.TIMEOUT)), False)

    def _telemetry(self, now: int) -> None:
        if now < self._next_tel_ms:
            return
        period = self._period_ms()
        self._next_tel_ms += period
        if now >= self._next_tel_ms:  # after a stall: skip the missed ticks, do not burst
            self._next_tel_ms = now + period
        self._send(
            p.StaFrame(
                self._next_seq(), self._wire_ms(now), self.faults, self.valve_states(), self.fills_ms(), self.rx_bad
            ),
            False,
        )
        for m, r in enumerate(self._imu_latest):
            # the board reads every IMU at every telemetry tick (AvrHal::read_imu is always
            # true): one that never answered is NO_SENSOR, one gone quiet TIMEOUT
            if r is None:
                status, calib = int(p.ImuStatus.NO_SENSOR), 0
            elif now - self._sample_ms(r.t_s) > IMU_STALE_MS:
                status, calib = int(p.ImuStatus.TIMEOUT), 0
            else:
                status, calib = int(r.status), int(r.calib)
            roll = pitch = 0
            if status == p.ImuStatus.OK and r is not None:
                roll = int(np.clip(round(np.degrees(r.roll_rad) * 100.0), -18000, 18000))
                pitch = int(np.clip(round(np.degrees(r.pitch_rad) * 100.0), -18000, 18000))
            self._imu_status[m] = status
            # stamped when read, as the board does (its BNO055 output is at most 10 ms old)
            self._send(p.ImuFrame(self._next_seq(), self._wire_ms(now), m + 1, roll, pitch, calib, status), False)

    def _send(self, frame, is_answer: bool) -> bool:
        """Queue a frame whole or drop it whole (its seq is spent: the host sees the gap)."""
        try:
            line = frame.encode()
        except ValueError:  # longer than the line limit: never cut, dropped
            self.tx_dropped = min(_U32, self.tx_dropped + 1)
            return False
        now_ns = self.clock.now_ns()
        if self._byte_ns is None:
            self._put_out(line)
            self.sent.append((now_ns / 1e9, line))
            return True
        self._drain(now_ns)
        queued = sum(len(b) for _, b, _ in self._txq)
        need = len(line) + (0 if is_answer else TX_ANSWER_RESERVE)
        if self.tx_buffer_bytes - queued < need:
            self.tx_dropped = min(_U32, self.tx_dropped + 1)
            return False
        start = max(now_ns, self._tx_free_ns)
        done = start + int(round(len(line) * self._byte_ns))
        self._tx_free_ns = done
        self._txq.append((done, line, is_answer))
        self.sent.append((now_ns / 1e9, line))
        return True

    def _drain(self, now_ns: int) -> None:
        q = self._txq
        while q and q[0][0] <= now_ns:
            self._put_out(q.popleft()[1])

    def _put_out(self, line: bytes) -> None:
        self._out += line
        extra = len(self._out) - _OUT_KEEP_BYTES
        if extra > 0:  # nobody reads the line: the oldest bytes are gone
            del self._out[:extra]
            self.out_lost += extra
