"""The simulated robot: pneumatic plant, ground-truth geometry, seeded sensors.

:class:`SimulatedRobot` is what the firmware emulator drives and reads, and what the experiment
compares the observers with (the "motion capture"):

- **plant**: :class:`softtwin.model.actuator.Plant` (table ``[actuator]`` of the robot), one
  actuator per valve pair; the valves are set with :meth:`SimulatedRobot.set_valves` and the
  plant integrates exactly between changes.
- **ground truth**, richer than any observer's assumption:

  - every module bends with *variable* curvature (:func:`softtwin.model.kinematics.arc_position`
    with ``skew``; ``[twin] curvature_skew``, one value per module allowed), so neither the
    rigid nor the constant-curvature model is exact;
  - a tip payload ``payload_g`` sags the robot: module i bends by an extra
    ``sag_deg_per_g * payload_g * (lever_i / L) / M`` degrees towards -Z, where ``lever_i`` is
    the horizontal distance from module i's lower platform centre to the tip, L the robot's
    length (:meth:`softtwin.model.robot.Robot.rest_height`) and M the number of modules: the bend is
    about the horizontal axis perpendicular to the lever arm, in the sense that lowers the tip
    (the total extra bend of the whole robot is ``sag_deg_per_g * payload_g`` at most, when the
    payload is one robot length away from the axis). The sag changes the geometry, not the
    actuator lengths: the sensors and the motion capture see it, the plant does not.

- **sensors**, each with its own sample times (table ``[sensors]``), models from
  :mod:`softtwin.twin.sensors`: a TOF per module at about ``tof_rate_hz`` (7 Hz, each module
  with its own phase, the VL53L0X's two-valued interval jitter), its noise (a share of the
  reading, whole mm) and outliers while moving; an IMU per module on a ``imu_rate_hz`` grid
  (100 Hz: the BNO055's fusion output), its noise, 1/16 deg steps and a constant bias. Every
  sensor draws from its own seeded stream: the same seed gives the same readings, and a fault on
  one sensor does not change another's noise. Readings are computed from the true pose at their
  sample time (:func:`softtwin.model.kinematics.sensor_readings`, or the same formulas in scalar form
  for one sample).
- **logs** for safety tests: every valve change (:attr:`SimulatedRobot.valve_log`), every
  actuator that goes above its module's ``length_max_mm`` or bursts (``burst_length_mm``)
  (:attr:`SimulatedRobot.limit_log`).
- **fault switches** per sensor: freeze it, a TOF that reads 0, reads its maximum, has ten times
  the outliers, reports ``NO_SENSOR``, or goes silent; an IMU frozen, ``NO_SENSOR`` or silent
  (:meth:`SimulatedRobot.set_sensor_fault`).

Times are clock seconds (the clock of whoever steps the robot: virtual or real); lengths in
metres, angles in radians (SI), as everywhere inside softtwin.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, fields, replace

import numpy as np

from softtwin.model import kinematics as kin
from softtwin.model.actuator import ActuatorParams, Plant, Valve
from softtwin.model.robot import Robot
from softtwin.twin.sensors import TOF_OUT_OF_RANGE_MM, ImuModel, SensorParams, TofModel

__all__ = [
    "SimulatedRobot",
    "TofReading",
    "ImuReading",
    "ValveEvent",
    "LimitEvent",
    "TOF_FAULTS",
    "IMU_FAULTS",
    "TOF_MAX_M",
]

#: Distance reported by a TOF that "reads its maximum" [m] (the VL53L0X's 8190 mm: no target).
TOF_MAX_M = TOF_OUT_OF_RANGE_MM / 1000.0
#: Fault switches of a TOF (None: healthy).
TOF_FAULTS = ("freeze", "zero", "max", "outliers", "outliers_x10", "no_sensor", "silent")
#: Fault switches of an IMU (None: healthy).
IMU_FAULTS = ("freeze", "no_sensor", "silent")

_TOF_OK, _TOF_NO_SENSOR = 0, 1
_IMU_OK, _IMU_NO_SENSOR = 0, 1
#: An actuator moving faster than this counts as "moving" for the TOF outlier model [m/s].
MOVING_M_S = 1e-3
# 8-point Gauss-Legendre nodes and weights on [0, 1] (as softtwin.model.kinematics.arc_position).
_GL = [(0.5 * (float(x) + 1.0), 0.5 * float(w)) for x, w in zip(*np.polynomial.legendre.leggauss(8))]


@dataclass(frozen=True, slots=True)
class TofReading:
    """One TOF result.

    Attributes
    ----------
    module : int
        1-based.
    t_s : float [s]
        Sample time (clock seconds).
    distance_m : float or None [m]
        The reading (None when ``status`` is not OK).
    status : int
        :class:`softtwin.serial.protocol.TofStatus` (0 OK, 1 NO_SENSOR).
    true_m : float [m]
        The noise-free distance (for tests).
    """

    module: int
    t_s: float
    distance_m: float | None
    status: int
    true_m: float


@dataclass(frozen=True, slots=True)
class ImuReading:
    """One IMU sample: n = Rx(roll) Ry(pitch) e_z (docs/design.md).

    Attributes
    ----------
    module : int
    t_s : float [s]
    roll_rad, pitch_rad : float [rad]
    calib : int
        BNO055 system calibration 0..3.
    status : int
        :class:`softtwin.serial.protocol.ImuStatus`.
    true_roll_rad, true_pitch_rad : float [rad]
    """

    module: int
    t_s: float
    roll_rad: float
    pitch_rad: float
    calib: int
    status: int
    true_roll_rad: float
    true_pitch_rad: float


@dataclass(frozen=True, slots=True)
class ValveEvent:
    """A valve change.

    Attributes
    ----------
    t_s : float [s]
        when, robot time.
    actuator : int
        flat actuator index, 0-based.
    state : Valve
        the new valve state.
    """

    t_s: float
    actuator: int
    state: Valve


@dataclass(frozen=True, slots=True)
class LimitEvent:
    """An actuator crossed a limit.

    Attributes
    ----------
    t_s : float [s]
        when, robot time.
    actuator : int
        flat actuator index, 0-based.
    kind : str
        ``"over_max"`` (above its module's ``length_max``) or ``"burst"`` (above
        ``burst_length_mm``).
    length_m : float [m]
        its length then.
    """

    t_s: float
    actuator: int
    kind: str
    length_m: float


# ----------------------------------------------------------------------------- sensor models


class _Models:
    """The sensor models of :mod:`softtwin.twin.sensors`, one seeded stream per sensor.

    Each TOF and IMU has its own ``numpy.random.Generator`` (spawned from the seed), so a fault
    switched on one sensor never changes the noise of another.
    """

    #: TOF sample times are drawn this far ahead [s].
    CHUNK_S = 600.0

    def __init__(self, robot: Robot, seed: int) -> None:
        table = robot.table("sensors")
        known = {f.name for f in fields(SensorParams)}
        self.params = SensorParams.from_table({k: v for k, v in table.items() if k in known})
        self.tof_model = TofModel(self.params)
        self.tof_model_outliers = TofModel(
            replace(self.params, tof_outlier_prob=min(1.0, 10.0 * self.params.tof_outlier_prob))
        )
        self.imu_model = ImuModel(self.params)
        self.tof_rate_hz = self.params.tof_rate_hz
        self.imu_rate_hz = self.params.imu_rate_hz
        M = robot.n_modules
        kids = np.random.SeedSequence([int(seed), 0x50F7]).spawn(3 * M + 2)
        self.tof_rng = [np.random.default_rng(k) for k in kids[:M]]
        self.imu_rng = [np.random.default_rng(k) for k in kids[M : 2 * M]]
        self.tof_time_rng = [np.random.default_rng(k) for k in kids[2 * M : 3 * M]]
        self.timing_rng = np.random.default_rng(kids[3 * M])
        self.imu_bias = self.imu_model.draw_bias(M, np.random.default_rng(kids[3 * M + 1]))

    def tof_times(self, m: int, t0_s: float) -> np.ndarray:
        """Sample times of module m's TOF from ``t0_s`` on, ``CHUNK_S`` ahead, ndarray (k,) [s]."""
        return self.tof_model.sample_times(t0_s, t0_s + self.CHUNK_S, self.tof_time_rng[m])

    def tof(self, m: int, true_m: np.ndarray, moving: np.ndarray, outliers: bool) -> np.ndarray:
        """Readings (k,) [m] of module m's TOF for true distances (k,) [m]."""
        model = self.tof_model_outliers if outliers else self.tof_model
        return model.measure(true_m, moving, self.tof_rng[m])

    def imu(self, m: int, roll: np.ndarray, pitch: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Readings roll, pitch (k,) [rad] of module m's IMU (its bias included)."""
        return self.imu_model.measure(roll, pitch, self.imu_rng[m], self.imu_bias[m])


# ----------------------------------------------------------------------------- the robot


class SimulatedRobot:
    """A pneumatic soft robot in simulation: plant + true geometry + sensors.

    Parameters
    ----------
    robot : softtwin.model.robot.Robot
    seed : int or None
        Seeds the sensor noise and timing; None: the robot's ``[twin] seed``.
    skew : float or sequence (M,), optional
        Variable-curvature skew per module (default ``[twin] curvature_skew`` for every module).
    payload_g : float [g], optional
        Tip payload (default ``[twin] payload_g``).
    sag_deg_per_g : float [deg/g], optional
        Default ``[twin] sag_deg_per_g``.
    t0_s : float [s]
        Start time (clock seconds); every actuator starts at rest (vented).
    actuator_params : ActuatorParams or sequence (N,), optional
        Default: ``ActuatorParams.from_table(robot.table("actuator"))`` for every actuator.
    imu_every_sample : bool
        False (default): of the IMU samples within one :meth:`step`, only the newest of each
        module is produced (what a reader that polls at the step rate sees: the BNO055 keeps
        only its latest output). True: every 100 Hz sample is produced (more work).

    Attributes
    ----------
    geo : softtwin.model.kinematics.Geometry
    plant : softtwin.model.actuator.Plant
        Brought up to date lazily: call :meth:`sync` before reading it directly.
    t_s : float [s]
        Time the robot has been stepped to.
    valve_log : list of ValveEvent
    limit_log : list of LimitEvent
    skew : ndarray (M,)
    payload_g, sag_deg_per_g : float

    Examples
    --------
    >>> sim = SimulatedRobot(robot, seed=1)                                   # doctest: +SKIP
    >>> sim.set_valves(np.array([1, 0, 0, 0, 0, 0], bool), np.zeros(6, bool))  # doctest: +SKIP
    >>> sim.step(1.0); sim.truth().p_tip                                       # doctest: +SKIP
    """

    def __init__(
        self,
        robot: Robot,
        seed: int | None = 0,
        *,
        skew: float | Sequence[float] | None = None,
        payload_g: float | None = None,
        sag_deg_per_g: float | None = None,
        t0_s: float = 0.0,
        actuator_params: ActuatorParams | Sequence[ActuatorParams] | None = None,
        imu_every_sample: bool = False,
    ) -> None:
        self.robot = robot
        self.geo = kin.Geometry.of(robot)
        twin = robot.table("twin")
        self.seed = int(twin["seed"] if seed is None else seed)
        M, N = self.geo.n_modules, self.geo.n_actuators
        sk = twin["curvature_skew"] if skew is None else skew
        self.skew = np.broadcast_to(np.asarray(sk, dtype=float), (M,)).copy()
        self.payload_g = float(twin["payload_g"] if payload_g is None else payload_g)
        self.sag_deg_per_g = float(twin["sag_deg_per_g"] if sag_deg_per_g is None else sag_deg_per_g)
        if self.payload_g < 0:
            raise ValueError(f"payload_g {self.payload_g} must be >= 0 [g]")
        self.length_m = robot.rest_height()
        if actuator_params is None:
            actuator_params = ActuatorParams.from_table(robot.table("actuator"))
        if isinstance(actuator_params, ActuatorParams):
            actuator_params = [actuator_params] * N
        self.actuator_params = list(actuator_params)
        self.plant = Plant(self.actuator_params, t0_s=t0_s)
        self.t_s = float(t0_s)
        self._valves = np.zeros(N, int)
        self.valve_log: list[ValveEvent] = []
        self.limit_log: list[LimitEvent] = []
        _, self._len_max = self.geo.flat_limits()
        self._module_of = np.repeat(np.arange(M), self.geo.counts)
        self._over = self.plant.lengths_m > self._len_max
        self._n_burst_events = 0
        # sensors
        self.models = _Models(robot, self.seed)
        rng = self.models.timing_rng
        self.tof_period_s = 1.0 / self.models.tof_rate_hz
        self.imu_period_s = 1.0 / self.models.imu_rate_hz
        self._tof_times = [self.models.tof_times(m, t0_s) for m in range(M)]
        self._tof_i = [0] * M
        self._tof_next = np.array([ts[0] for ts in self._tof_times])
        self._imu_phase = float(rng.uniform(0.0, 1.0)) * self.imu_period_s
        self._imu_k = self._imu_index_after(t0_s)  # index of the next IMU grid sample
        self.imu_every_sample = bool(imu_every_sample)
        self.tof_fault: list[str | None] = [None] * M
        self.imu_fault: list[str | None] = [None] * M
        self._tof_last: list[TofReading | None] = [None] * M
        self._tof_n = [0] * M  # readings since a TOF fault was switched on (outliers_x10)
        self._imu_last: list[ImuReading | None] = [None] * M
        self._due: list[TofReading | ImuReading] = []
        self._imu_raw: list[tuple[float, np.ndarray]] = []  # (sample time, true lengths (N,))
        self._imu_pending: float | None = None  # newest IMU sample time, not captured yet

    # ------------------------------------------------------------------ valves
    def set_valves(self, inflate: np.ndarray, vent: np.ndarray, t_s: float | None = None) -> None:
        """Set every valve from now on (after stepping to ``t_s`` when given).

        Parameters
        ----------
        inflate, vent : ndarray (N,) bool
            Open inflate / vent valves, all modules in order. Both open on one actuator is
            refused (the firmware never does it).
        t_s : float [s], optional
        """
        if t_s is not None:
            self.step(t_s)
        self.sync()
        inflate = np.asarray(inflate, bool).reshape(-1)
        vent = np.asarray(vent, bool).reshape(-1)
        N = self.geo.n_actuators
        if inflate.size != N or vent.size != N:
            raise ValueError(f"set_valves: expected {N} inflate and vent states, got {inflate.size} and {vent.size}")
        both = np.flatnonzero(inflate & vent)
        if both.size:
            raise ValueError(f"set_valves: both valves of actuator(s) {both.tolist()} open")
        v = np.where(inflate, int(Valve.INFLATE), np.where(vent, int(Valve.VENT), int(Valve.CLOSED)))
        for j in np.flatnonzero(v != self._valves):
            self.valve_log.append(ValveEvent(self.t_s, int(j), Valve(int(v[j]))))
        self._valves = v

    @property
    def valves(self) -> np.ndarray:
        """Valve states (N,) int: -1 vent, 0 closed, +1 inflate (:class:`Valve`)."""
        return self._valves.copy()

    # ------------------------------------------------------------------ time
    def _imu_index_after(self, t: float) -> int:
        """Index k of the first IMU grid sample strictly after t."""
        return int(math.floor((t - self._imu_phase) / self.imu_period_s)) + 1

    def _imu_time(self, k: int) -> float:
        return self._imu_phase + k * self.imu_period_s

    def next_sample_s(self) -> float:
        """Time of the next TOF sample [s] (the sensor that pushes its readings).

        IMU samples are not included: the firmware reads the IMU at its telemetry rate and
        takes the latest sample then.
        """
        return float(np.min(self._tof_next))

    def step(self, t_s: float) -> None:
        """Advance the robot to ``t_s`` with the current valves; sample the sensors due.

        TOF readings are made at once; IMU samples are kept as the true lengths at their
        sample times and turned into readings when :meth:`readings_due` asks for them (without
        ``imu_every_sample`` only the newest is kept). A time at or before the current one does
        nothing.

        Parameters
        ----------
        t_s : float [s]
            robot time to advance to.
        """
        t_s = float(t_s)
        if not t_s > self.t_s:
            return
        M = self.geo.n_modules
        tof_events: list[tuple[float, int]] = []
        for m in range(M):
            while self._tof_next[m] <= t_s:
                tof_events.append((float(self._tof_next[m]), m))
                self._next_tof(m)
        k1 = self._imu_index_after(t_s)
        if self.imu_every_sample:
            imu_times = {self._imu_time(k) for k in range(self._imu_k, k1)}
        else:  # only the newest grid sample matters; captured when the plant must pass it
            imu_times = set()
            if k1 > self._imu_k:
                self._imu_pending = self._imu_time(k1 - 1)
        self._imu_k = k1
        tof_times = {t for t, _ in tof_events}
        times = sorted(tof_times | imu_times)
        lengths = np.empty((len(times), self.geo.n_actuators))
        moving = np.zeros((len(times), M), bool)
        for i, t in enumerate(times):
            self._advance_plant(t)
            lengths[i] = self.plant.lengths_m
            if t in tof_times:
                mv = np.abs(self.plant.velocities_m_s) > MOVING_M_S
                moving[i] = np.bincount(self._module_of, weights=mv, minlength=M) > 0
            if t in imu_times:
                self._imu_raw.append((t, lengths[i].copy()))
        self.t_s = t_s  # the plant itself is brought here lazily (:meth:`sync`)
        if tof_events:
            rows = [i for i, t in enumerate(times) if t in tof_times]
            self._sample_tof(tof_events, [times[i] for i in rows], lengths[rows], moving[rows])

    def _next_tof(self, m: int) -> None:
        times = self._tof_times[m]
        i = self._tof_i[m] + 1
        if i >= len(times):  # draw the next chunk, half a period on
            times = self.models.tof_times(m, float(times[-1]) + 0.5 * self.tof_period_s)
            self._tof_times[m], i = times, 0
        self._tof_i[m] = i
        self._tof_next[m] = times[i]

    def _advance_plant(self, t: float) -> None:
        g = self._imu_pending
        if g is not None and g <= t:  # the newest IMU sample is due before t: capture it
            self._imu_pending = None
            if g > self.plant.t_s:
                self._advance_plant(g)
            self._imu_raw[:] = [(g, self.plant.lengths_m.copy())]
        dt = t - self.plant.t_s
        if dt > 0:
            self.plant.step(self._valves, dt)
            self._check_limits()

    def _check_limits(self) -> None:
        ev = self.plant.events
        while self._n_burst_events < len(ev):
            b = ev[self._n_burst_events]
            self.limit_log.append(LimitEvent(b.t_s, b.actuator, "burst", b.length_m))
            self._n_burst_events += 1
        L = self.plant.lengths_m
        over = L > self._len_max
        for j in np.flatnonzero(over & ~self._over):
            self.limit_log.append(LimitEvent(self.plant.t_s, int(j), "over_max", float(L[j])))
        self._over = over

    # ------------------------------------------------------------------ truth
    def sync(self) -> None:
        """Bring the plant to :attr:`t_s` (stepping only integrates up to the last sensor
        sample; the plant is exact for any step, so it catches up when it is looked at)."""
        self._advance_plant(self.t_s)

    def lengths(self) -> np.ndarray:
        """True actuator lengths now (N,) [m]."""
        self.sync()
        return self.plant.lengths_m.copy()

    def truth(self, t_s: float | None = None) -> kin.Pose:
        """The true pose (after stepping to ``t_s`` when given): the motion capture.

        Parameters
        ----------
        t_s : float [s], optional
            step to this robot time first (default: the pose now).

        Returns
        -------
        softtwin.model.kinematics.Pose
            Unbatched: p_upper (M, 3), p_tip (3,) [m], ...; ``lengths`` (N,) are the plant's
            true actuator lengths.
        """
        if t_s is not None:
            self.step(t_s)
        self.sync()
        return self.pose_of(self.plant.lengths_m)

    def pose_of(self, lengths: np.ndarray) -> kin.Pose:
        """True pose (batched over leading axes) of actuator lengths.

        Variable curvature with this robot's skew, plus the payload's sag.

        Parameters
        ----------
        lengths : ndarray (..., N) [m]
            actuator lengths.
        """
        geo = self.geo
        lengths = np.asarray(lengths, dtype=float)
        sag = math.radians(self.sag_deg_per_g * self.payload_g)
        if sag <= 0:
            return kin.fk_lengths(geo, lengths, self.skew)
        s, kx, ky = geo.arcs_from_lengths(lengths)  # (..., M)
        pose = self._chain(s, kx, ky, lengths)
        M = geo.n_modules
        for _ in range(2):  # fixed point: the sag moves the lever arms a little
            lever = pose.p_tip[..., None, :] - pose.p_lower  # (..., M, 3)
            lever[..., 2] = 0.0
            h = np.linalg.norm(lever, axis=-1)  # (..., M)
            u = lever / np.maximum(h, 1e-12)[..., None]
            u_B = np.einsum("...ji,...j->...i", pose.R_lower, u)  # R_B^T u
            d = np.hypot(u_B[..., 0], u_B[..., 1])
            w = np.where(h > 1e-9, sag * (h / self.length_m) / M, 0.0) / np.maximum(d, 1e-12)
            pose = self._chain(s, kx + w * u_B[..., 0], ky + w * u_B[..., 1], lengths)
        return pose

    def _chain(self, s, kx, ky, lengths) -> kin.Pose:
        """Chain the module arcs from the base up (docs/design.md frames)."""
        geo = self.geo
        R_rel = kin.bend_rotation(kx, ky)  # (..., M, 3, 3)
        p_rel = kin.arc_position(s, kx, ky, np.broadcast_to(self.skew, np.shape(s)))
        batch = np.shape(s)[:-1]
        M = geo.n_modules
        p_lower = np.empty(batch + (M, 3))
        R_lower = np.empty(batch + (M, 3, 3))
        p_upper = np.empty(batch + (M, 3))
        R_upper = np.empty(batch + (M, 3, 3))
        R_B = np.broadcast_to(np.eye(3), batch + (3, 3))
        p_B = np.zeros(batch + (3,))
        for i in range(M):
            R_U = R_B @ R_rel[..., i, :, :]
            p_U = p_B + np.einsum("...ij,...j->...i", R_B, p_rel[..., i, :])
            p_lower[..., i, :], R_lower[..., i, :, :] = p_B, R_B
            p_upper[..., i, :], R_upper[..., i, :, :] = p_U, R_U
            R_B = R_U
            p_B = p_U + geo.height[i] * R_U[..., :, 2]  # B_{i+1} = U_i + d_i n_i
        p_tip = p_upper[..., M - 1, :] + geo.tool_offset * R_upper[..., M - 1, :, 2]
        return kin.Pose(p_lower, R_lower, p_upper, R_upper, p_tip, np.array(lengths, dtype=float))

    # ------------------------------------------------------------------ sensors
    def set_sensor_fault(self, sensor: str, module: int, fault: str | None) -> None:
        """Switch a sensor fault on (``fault``) or off (None).

        Parameters
        ----------
        sensor : {"tof", "imu"}
        module : int
            1-based.
        fault : str or None
            TOF: ``freeze`` (repeats its last reading), ``zero`` (reads 0 mm), ``max`` (reads
            8190 mm: the firmware reports OUT_OF_RANGE), ``outliers`` (ten times the outlier
            probability, moving or not), ``outliers_x10`` (every fifth reading ten times the
            distance: a reflection), ``no_sensor`` (status NO_SENSOR), ``silent`` (no
            result at all: the firmware times it out). IMU: ``freeze``, ``no_sensor``,
            ``silent``.
        """
        M = self.geo.n_modules
        if not (isinstance(module, int) and 1 <= module <= M):
            raise ValueError(f"set_sensor_fault: module {module!r} outside 1..{M}")
        allowed: tuple[str, ...]
        if sensor == "tof":
            allowed, table = TOF_FAULTS, self.tof_fault
        elif sensor == "imu":
            allowed, table = IMU_FAULTS, self.imu_fault
        else:
            raise ValueError(f"set_sensor_fault: sensor {sensor!r} is not 'tof' or 'imu'")
        if fault is not None and fault not in allowed:
            raise ValueError(f"set_sensor_fault: {sensor} fault {fault!r} not one of {', '.join(allowed)}")
        table[module - 1] = fault
        if sensor == "tof":
            self._tof_n[module - 1] = 0

    def freeze(self, sensor: str, module: int, on: bool = True) -> None:
        """Freeze (or unfreeze) a sensor: it repeats its last reading.

        Parameters
        ----------
        sensor : {"tof", "imu"}
            which kind.
        module : int
            1-based.
        on : bool
            freeze (True) or unfreeze (False: clears any fault of that sensor).
        """
        self.set_sensor_fault(sensor, module, "freeze" if on else None)

    def clear_sensor_faults(self) -> None:
        """Every sensor healthy again."""
        M = self.geo.n_modules
        self.tof_fault = [None] * M
        self.imu_fault = [None] * M

    def ideal_readings(self, lengths: np.ndarray):
        """Noise-free sensor readings of the true pose of actuator lengths.

        Parameters
        ----------
        lengths : ndarray (K, N) [m]
            K samples of the N actuator lengths.

        Returns
        -------
        tof, roll, pitch : ndarray (K, M) [m, rad, rad]
            :func:`softtwin.model.kinematics.sensor_readings` of :meth:`pose_of` (one sample without
            payload: the same numbers from a scalar path, several times faster).
        """
        lengths = np.asarray(lengths, dtype=float)
        if lengths.shape[0] == 1 and self.payload_g * self.sag_deg_per_g <= 0:
            return tuple(np.array([v]) for v in self._readings_1(lengths[0].tolist()))
        return kin.sensor_readings(self.geo, self.pose_of(lengths))

    def _readings_1(self, lengths: list) -> tuple[list, list, list]:
        """Scalar VC kinematics + ideal sensors for one sample (M modules)."""
        geo = self.geo
        tof, roll, pitch = [], [], []
        R_B = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
        for i in range(geo.n_modules):
            o0, o1 = geo.offsets[i], geo.offsets[i + 1]
            l = lengths[o0:o1]
            n, r = o1 - o0, float(geo.radius[i])
            ca, sa = geo.cos_a[i], geo.sin_a[i]
            s = sum(l) / n
            kx = -2.0 / (n * r) * sum(lj * c for lj, c in zip(l, ca))
            ky = -2.0 / (n * r) * sum(lj * c for lj, c in zip(l, sa))
            th = math.hypot(kx, ky)
            a = 1.0 - th * th / 6.0 if th < 1e-4 else math.sin(th) / th
            h = 0.5 * th
            b = 0.5 * (1.0 - h * h / 6.0 if h < 1e-4 else math.sin(h) / h) ** 2
            wx, wy = -ky, kx
            R = [
                [1 - b * wy * wy, b * wx * wy, a * wy],
                [b * wx * wy, 1 - b * wx * wx, -a * wx],
                [-a * wy, a * wx, 1 - b * (wx * wx + wy * wy)],
            ]
            c = float(self.skew[i])
            if c == 0.0:
                I, J = b, a  # (1 - cos th) / th^2, sin(th) / th
            else:
                I = J = 0.0
                for x, w in _GL:
                    q = x + c * (x * x - x)
                    tq = th * q
                    I += w * q * (1.0 - tq * tq / 6.0 if abs(tq) < 1e-4 else math.sin(tq) / tq)
                    J += w * math.cos(tq)
            p = (s * kx * I, s * ky * I, s * J)  # U_i's centre in B_i
            nz = R[2][2]  # U_i's normal in B_i: the last column of R
            tof.append((R[0][2] * p[0] + R[1][2] * p[1] + nz * p[2]) / nz + float(geo.tof_offset[i]))
            R_U = [[sum(R_B[j][k] * R[k][m] for k in range(3)) for m in range(3)] for j in range(3)]
            nv = (R_U[0][2], R_U[1][2], R_U[2][2]) if geo.imu_world[i] else (R[0][2], R[1][2], nz)
            pitch.append(math.asin(max(-1.0, min(1.0, nv[0]))))
            roll.append(math.atan2(-nv[1], nv[2]))
            R_B = R_U
        return tof, roll, pitch

    def _sample_tof(self, tof_events, times, lengths, moving) -> None:
        tof, _, _ = self.ideal_readings(lengths)  # (K, M)
        index = {t: i for i, t in enumerate(times)}
        out: list[TofReading | ImuReading] = []
        for m in range(self.geo.n_modules):
            tof_t = [t for t, mm in tof_events if mm == m]
            if not tof_t:
                continue
            rows = np.array([index[t] for t in tof_t])
            true = tof[rows, m]
            fault = self.tof_fault[m]
            mov = moving[rows, m]
            if fault == "outliers":
                mov = np.ones_like(mov)
            # always drawn, whatever the fault: a fault does not shift the noise sequence
            z = self.models.tof(m, true, mov, fault == "outliers")
            for t, zt, tt in zip(tof_t, z.tolist(), true.tolist()):
                r = self._tof_reading(m, t, zt, tt, fault)
                if r is not None:
                    out.append(r)
        self._due.extend(out)

    def _sample_imu(self) -> list[ImuReading]:
        if not self._imu_raw:
            return []
        times = [t for t, _ in self._imu_raw]
        _, roll, pitch = self.ideal_readings(np.array([L for _, L in self._imu_raw]))  # (K, M)
        self._imu_raw.clear()
        out: list[ImuReading] = []
        for m in range(self.geo.n_modules):
            tr, tp = roll[:, m], pitch[:, m]
            nr, np_ = self.models.imu(m, tr, tp)
            fault = self.imu_fault[m]
            for t, a, b, ta, tb in zip(times, nr.tolist(), np_.tolist(), tr.tolist(), tp.tolist()):
                r = self._imu_reading(m, t, a, b, ta, tb, fault)
                if r is not None:
                    out.append(r)
        return out

    def _tof_reading(self, m, t, z, true, fault) -> TofReading | None:
        if fault == "silent":
            return None
        last = self._tof_last[m]
        if fault == "freeze" and last is not None:
            r = TofReading(m + 1, t, last.distance_m, last.status, true)
        elif fault == "no_sensor":
            r = TofReading(m + 1, t, None, _TOF_NO_SENSOR, true)
        elif fault == "zero":
            r = TofReading(m + 1, t, 0.0, _TOF_OK, true)
        elif fault == "max":
            r = TofReading(m + 1, t, TOF_MAX_M, _TOF_OK, true)
        elif fault == "outliers_x10" and self._tof_count(m) % 5 == 0:
            r = TofReading(m + 1, t, min(10.0 * z, TOF_MAX_M), _TOF_OK, true)  # a reflection 10x too far
        else:
            r = TofReading(m + 1, t, z, _TOF_OK, true)
        if fault != "freeze":
            self._tof_last[m] = r
        return r

    def _tof_count(self, m: int) -> int:
        """Readings of module m's TOF since its fault was switched on (1, 2, ...)."""
        self._tof_n[m] += 1
        return self._tof_n[m]

    def _imu_reading(self, m, t, roll, pitch, true_r, true_p, fault) -> ImuReading | None:
        if fault == "silent":
            return None
        last = self._imu_last[m]
        if fault == "freeze" and last is not None:
            r = ImuReading(m + 1, t, last.roll_rad, last.pitch_rad, last.calib, last.status, true_r, true_p)
        elif fault == "no_sensor":
            r = ImuReading(m + 1, t, 0.0, 0.0, 0, _IMU_NO_SENSOR, true_r, true_p)
        else:
            r = ImuReading(m + 1, t, roll, pitch, 3, _IMU_OK, true_r, true_p)
        if fault != "freeze":
            self._imu_last[m] = r
        return r

    def readings_due(self, t_s: float | None = None, imu: bool = True) -> list[TofReading | ImuReading]:
        """The sensor readings sampled up to ``t_s`` (stepping there) not returned before, in
        order of sample time.

        Parameters
        ----------
        t_s : float [s], optional
        imu : bool
            Include the IMU samples (False: TOF only; the IMU samples wait, and without
            ``imu_every_sample`` a newer one replaces them: a reader that polls the IMU only
            at its telemetry rate, as the firmware does, costs no more than that).
        """
        if t_s is not None:
            self.step(t_s)
        out, self._due = self._due, []
        if imu:
            if self._imu_pending is not None:
                self._advance_plant(self._imu_pending)
            out.extend(self._sample_imu())
            out.sort(key=lambda r: r.t_s)
        return out
