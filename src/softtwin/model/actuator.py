"""The pneumatic actuator model, fitted to the real PETER step responses.

One model for every user: the digital twin simulates it (:class:`softtwin.twin.robot.SimulatedRobot`
steps a :class:`Plant`), the controller predicts with it (:class:`softtwin.control.ActuatorModel`,
the feed-forward :func:`pulse_for_elongation`) and the calibration fits it (:func:`replay`,
``softtwin calibrate``). Its parameters are the robot's TOML table ``[actuator]``
(:class:`ActuatorParams`).

State-space model (per actuator; arrays shaped ``(n_actuators,)``; SI inside)::

    valve INFLATE: dy/dt = (S - y) / tau_in        first-order approach to saturation
    valve VENT:    dy/dt = (s - y) / tau_out       first-order approach to rest (+ set s)
    valve CLOSED:  dy/dt = 0                       sealed: the actuator holds its air
    creep:         dc/dt = (k y - c) / tau_creep   viscoelastic relaxation (standard linear solid)
    memory:        m = max(y, m decaying as exp(-t / tau_first_cycle))
    set:           s = O m / S
    length:        L = rest + y - c

- ``y`` is the elongation held by the air, ``S`` = ``stroke_mm``. A fill of T s from rest
  rises ``S (1 - exp(-T / tau_in))``; fills and vents from any state compose because each is
  an approach to a fixed length (not an increment).
- ``c`` is creep: after a step of y the length relaxes by ``k = creep_fraction`` of the step
  with ``tau_creep_s``, both ways (down after a fill, back up after a vent).
- ``s`` is the first-cycle offset (a Mullins-like set of the elastomer): once an actuator has
  been stretched to ``m``, venting returns it to ``rest + O m / S`` instead of ``rest``
  (O = ``first_cycle_offset_mm`` for a full stroke; a 1 s fill leaves 0.66 O). It is set by
  the first cycle; the next fill starts from it, so later peaks are a little higher than the
  first and the set grows a little more (by a factor O/S per cycle, converging after two or
  three cycles): both as in the data.
  It fades with ``tau_first_cycle_s`` (as the memory m does); a vented actuator follows it
  down while its vent is open, a sealed one keeps its air.
- Valve changes take effect ``dead_time_s`` after they are commanded.
- The length is never clipped: crossing ``burst_length_mm`` records a :class:`BurstEvent`
  and marks the actuator ``burst``; from then on it cannot hold air (fills do nothing, it
  leaks down as if vented, to its bare rest length).

Between valve changes the model is integrated exactly (sums of exponentials), so
:meth:`Plant.step` is exact for any ``dt`` and :func:`replay` evaluates a whole pulse schedule
in O(number of pulses) numpy operations. (The memory is the larger of its decayed value and
y at the end of an interval; y is monotonic within one, so this is exact as long as a vent
does not outlast the memory, i.e. tau_out < tau_first_cycle.)

Fitted values: see :class:`ActuatorParams` and docs/twin.md (``softtwin calibrate``).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, fields
from enum import IntEnum

import numpy as np

__all__ = [
    "Valve",
    "ActuatorParams",
    "BurstEvent",
    "PlantState",
    "Plant",
    "Pulse",
    "replay",
    "pulse_for_elongation",
    "linear_model_mm",
]

MM = 1e-3


class Valve(IntEnum):
    """Valve state of one actuator. The sign is the direction of the air flow."""

    VENT = -1
    CLOSED = 0
    INFLATE = 1


@dataclass(frozen=True)
class ActuatorParams:
    """Parameters of one pneumatic actuator (robot TOML table ``[actuator]``, same keys).

    Defaults: ``softtwin calibrate`` on the real PETER data (the three responsive
    step-response files 12-37-20, 12-40-28 and 12-58-57 up to the manual push at 131.9 s,
    1597 readings, with ``tau_in_s`` from the camera-tracked fills); "+-" is the standard
    error of the joint fit, "per file" the fits of single files where the file determines
    the value. See docs/twin.md.

    Attributes
    ----------
    rest_length_mm : float [mm]
        vented, unstretched length: 45. Not from the TOF benches: camera-tracked actuators
        start at 40-46 mm and the TOF of the three unresponsive files rests at 48-49 mm. The
        responsive TOF bench reads 76.3-81.7 mm at rest (an offset of its mounting); replays
        use each file's own rest.
    stroke_mm : float [mm]
        S, saturation elongation of a fill: 36.0 +- 3.3 (per file 33.9-43.4; camera 38.6).
    tau_in_s : float [s]
        fill time constant: 0.94 +- 0.02 from the shapes of 10 camera-tracked 2 s fills
        (0.87-1.04). The TOF alone hardly separates it from S (7 Hz, 3 mm noise): 1.4 +- 0.3.
    tau_out_s : float [s]
        vent time constant: 2.4 +- 0.6 (per file 1.35-3.3). A bare exponential fitted to the
        vent segments alone gives 1.7 +- 0.3 (the README's 1.4 is of that kind): it ignores the
        creep recovery that bends every vent's tail up, which the plant models.
    creep_fraction : float
        share of a step that creeps away (or back, after a vent): 0.20 +- 0.08.
    tau_creep_s : float [s]
        creep time constant: 1.6 +- 1.4 (weakly determined: holds last 3-8 s).
    first_cycle_offset_mm : float [mm]
        set left by a full-stroke cycle: 7.6 +- 3.0, i.e. +5 mm after a 1 s fill (the README's
        +3..7 mm).
    tau_first_cycle_s : float [s]
        fading of the set: 120. Not fitted (not identifiable within a file; the offset of
        12-37-20 is gone 148 s later, at the start of 12-40-28).
    dead_time_s : float [s]
        command-to-motion delay, including the sketch's 100 ms loop: 0.075 +- 0.046.
    burst_length_mm : float [mm]
        length at which the actuator would burst: 90. Not fitted (no burst in the data; the
        kinematics data hold 3.9 s fills): above rest + S = 81 mm, so a fill at the measured
        supply pressure cannot reach it.
    """

    rest_length_mm: float = 45.0
    stroke_mm: float = 36.0
    tau_in_s: float = 0.94
    tau_out_s: float = 2.4
    creep_fraction: float = 0.20
    tau_creep_s: float = 1.6
    first_cycle_offset_mm: float = 7.6
    tau_first_cycle_s: float = 120.0
    dead_time_s: float = 0.075
    burst_length_mm: float = 90.0

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ValueError(f"actuator.{f.name}: must be a finite number, got {v!r}")
        positive = ("stroke_mm", "tau_in_s", "tau_out_s", "tau_creep_s", "tau_first_cycle_s")
        for name in positive:
            if getattr(self, name) <= 0:
                raise ValueError(f"actuator.{name}: must be > 0, got {getattr(self, name)}")
        if not 0 <= self.creep_fraction < 1:
            raise ValueError(f"actuator.creep_fraction: must be in [0, 1), got {self.creep_fraction}")
        if self.dead_time_s < 0 or self.first_cycle_offset_mm < 0:
            raise ValueError("actuator.dead_time_s and first_cycle_offset_mm must be >= 0")
        if self.rest_length_mm <= 0 or self.burst_length_mm <= self.rest_length_mm:
            raise ValueError(
                f"actuator.burst_length_mm ({self.burst_length_mm}) must exceed rest_length_mm "
                f"({self.rest_length_mm}) > 0"
            )

    @classmethod
    def from_table(cls, table: Mapping[str, float] | None) -> ActuatorParams:
        """From a robot TOML ``[actuator]`` table (missing keys take the defaults).

        Parameters
        ----------
        table : mapping of str to float, or None
            the table, keys as the attributes (None: all defaults).

        Raises ValueError naming an unknown key or a bad value.
        """
        table = dict(table or {})
        known = {f.name for f in fields(cls)}
        bad = sorted(set(table) - known)
        if bad:
            raise ValueError(f"actuator.{bad[0]}: unknown key (known: {', '.join(sorted(known))})")
        num = lambda v: float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else v  # noqa: E731
        return cls(**{k: num(v) for k, v in table.items()})

    def to_table(self) -> dict[str, float]:
        """The TOML ``[actuator]`` table."""
        return asdict(self)

    # SI views -------------------------------------------------------------------------
    @property
    def rest_length_m(self) -> float:
        return self.rest_length_mm * MM

    @property
    def stroke_m(self) -> float:
        return self.stroke_mm * MM

    @property
    def saturation_length_mm(self) -> float:
        """Length a fill approaches from a fully rested actuator, before creep and set [mm]."""
        return self.rest_length_mm + self.stroke_mm


class _P:
    """Parameters as float arrays (n,) in SI, for vectorised evaluation."""

    __slots__ = ("rest", "S", "tin", "tout", "k", "tc", "O", "tfc", "dead", "burst")

    def __init__(self, params: Sequence[ActuatorParams]):
        a = lambda name, scale=1.0: np.array([getattr(p, name) * scale for p in params], float)  # noqa: E731
        self.rest = a("rest_length_mm", MM)
        self.S = a("stroke_mm", MM)
        self.tin = a("tau_in_s")
        self.tout = a("tau_out_s")
        self.k = a("creep_fraction")
        self.tc = a("tau_creep_s")
        self.O = a("first_cycle_offset_mm", MM)
        self.tfc = a("tau_first_cycle_s")
        self.dead = a("dead_time_s")
        self.burst = a("burst_length_mm", MM)


def _as_param_list(params: ActuatorParams | Sequence[ActuatorParams], n: int | None) -> list[ActuatorParams]:
    if isinstance(params, ActuatorParams):
        return [params] * (1 if n is None else n)
    plist = list(params)
    if n is not None and len(plist) != n:
        raise ValueError(f"got {len(plist)} ActuatorParams for {n} actuators")
    if not plist:
        raise ValueError("need at least one actuator")
    return plist


@dataclass
class PlantState:
    """State of n actuators.

    Attributes
    ----------
    x_m : ndarray (n,) [m]
        held elongation y (the air held, including the set it vents down to).
    creep_m : ndarray (n,) [m]
        creep state c.
    memory_m : ndarray (n,) [m]
        stretch memory m (drives the first-cycle set).
    burst : ndarray (n,) bool
    """

    x_m: np.ndarray
    creep_m: np.ndarray
    memory_m: np.ndarray
    burst: np.ndarray

    @classmethod
    def rest(cls, n: int) -> PlantState:
        """n actuators at rest: no air, no creep, no memory, none burst.

        Parameters
        ----------
        n : int
            number of actuators.
        """
        z = np.zeros(n)
        return cls(z.copy(), z.copy(), z.copy(), np.zeros(n, bool))

    def copy(self) -> PlantState:
        return PlantState(self.x_m.copy(), self.creep_m.copy(), self.memory_m.copy(), self.burst.copy())


def _lengths(p: _P, y: np.ndarray, c: np.ndarray) -> np.ndarray:
    # L = rest + y - c
    return p.rest + y - c


def _apart(tau: np.ndarray, other: np.ndarray) -> np.ndarray:
    """tau nudged by 1e-4 where it (nearly) equals ``other``: keeps the closed form regular."""
    return np.where(np.abs(tau - other) < 1e-4 * other, other * (1 + 1e-4), tau)


def _advance(p: _P, y0, c0, m0, burst, valve, h):
    """Exact state after a horizon h with constant valve states.

    Parameters
    ----------
    y0, c0, m0 : ndarray (n,) [m]
        held elongation, creep, stretch memory.
    burst : ndarray (n,) bool
    valve : ndarray (n,) int
        valve states in effect (after dead time).
    h : float or ndarray (k, 1) [s], >= 0

    Returns
    -------
    y, c, m : ndarray, h broadcast against (n,) [m]
    """
    valve = np.where(burst, Valve.VENT, valve)  # a burst actuator cannot hold air
    inflating = valve == Valve.INFLATE
    venting = valve == Valve.VENT
    s0 = np.where(burst, 0.0, p.O * m0 / p.S)  # set at the start: s = O m / S
    # y(h) = a + b1 exp(-h / t1) + b2 exp(-h / t2)
    t1 = np.where(inflating, p.tin, np.where(venting, p.tout, 1.0))
    t2 = _apart(p.tfc, t1)
    # venting towards a set that decays as s0 exp(-h / tfc): particular part A exp(-h / tfc)
    A = np.where(venting, s0 * t2 / (t2 - t1), 0.0)  # A = s0 tfc / (tfc - tout)
    a = np.where(inflating, p.S, np.where(venting, 0.0, y0))
    b1 = np.where(inflating, y0 - p.S, np.where(venting, y0 - A, 0.0))
    b2 = A
    e1 = np.exp(-h / t1)
    e2 = np.exp(-h / t2)
    y = a + b1 * e1 + b2 * e2
    # creep dc/dt = (k y - c) / tc driven by that y:
    # c(h) = k a + B1 e1 + B2 e2 + (c0 - k a - B1 - B2) exp(-h / tc),  Bi = k bi ti / (ti - tc)
    tc = _apart(_apart(p.tc, t1), t2)
    B1 = p.k * b1 * t1 / (t1 - tc)
    B2 = p.k * b2 * t2 / (t2 - tc)
    c = p.k * a + B1 * e1 + B2 * e2 + (c0 - p.k * a - B1 - B2) * np.exp(-h / tc)
    # memory: the decayed maximum, or y if y went higher (y is monotonic within the interval)
    m = np.maximum(m0 * np.exp(-h / p.tfc), y)
    return y, c, m


@dataclass(frozen=True)
class BurstEvent:
    """An actuator's length crossed its burst length.

    Attributes
    ----------
    t_s : float [s]
        when, plant time.
    actuator : int
        which, 0-based.
    length_m : float [m]
        its length then.
    """

    t_s: float
    actuator: int
    length_m: float


class Plant:
    """n pneumatic actuators driven by valve states, stepped with an explicit dt.

    Parameters
    ----------
    params : ActuatorParams or sequence of n ActuatorParams
    n_actuators : int, optional
        required when ``params`` is a single ActuatorParams (shared by all actuators).
    t0_s : float
        initial time [s].
    state : PlantState, optional
        initial state (default: every actuator at rest, no set).

    Examples
    --------
    >>> plant = Plant(ActuatorParams(), n_actuators=3)
    >>> valves = np.array([Valve.INFLATE, Valve.CLOSED, Valve.VENT])
    >>> for _ in range(100):
    ...     lengths = plant.step(valves, 0.01)   # 1 s: actuator 0 fills
    """

    def __init__(
        self,
        params: ActuatorParams | Sequence[ActuatorParams],
        n_actuators: int | None = None,
        t0_s: float = 0.0,
        state: PlantState | None = None,
    ):
        self.params = _as_param_list(params, n_actuators)
        self.n = len(self.params)
        self._p = _P(self.params)
        self._deads = [float(d) for d in np.unique(self._p.dead)]
        self.state = PlantState.rest(self.n) if state is None else state.copy()
        self.t_s = float(t0_s)
        self.events: list[BurstEvent] = []
        # command history: (time commanded, valves (n,)); the effective valve of actuator j
        # at time t is the latest command issued at or before t - dead_j
        self._hist: list[tuple[float, np.ndarray]] = [(-math.inf, np.zeros(self.n, int))]
        self._over = _lengths(self._p, self.state.x_m, self.state.creep_m) > self._p.burst

    # ----------------------------------------------------------------------------------
    @property
    def lengths_m(self) -> np.ndarray:
        """Actuator lengths, ndarray (n,) [m]."""
        s = self.state
        return _lengths(self._p, s.x_m, s.creep_m)

    @property
    def velocities_m_s(self) -> np.ndarray:
        """dL/dt now, ndarray (n,) [m/s] (with the valve states now in effect)."""
        p, s = self._p, self.state
        v = self._effective(self.t_s)
        v = np.where(s.burst, Valve.VENT, v)
        floor = np.where(s.burst, 0.0, p.O * s.memory_m / p.S)
        # dy/dt = (S - y) / tau_in, (s - y) / tau_out or 0; dc/dt = (k y - c) / tau_creep
        dy = np.where(
            v == Valve.INFLATE, (p.S - s.x_m) / p.tin, np.where(v == Valve.VENT, (floor - s.x_m) / p.tout, 0.0)
        )
        dc = (p.k * s.x_m - s.creep_m) / p.tc
        return dy - dc

    @property
    def burst(self) -> np.ndarray:
        return self.state.burst.copy()

    def moving(self, threshold_m_s: float = 1e-3) -> np.ndarray:
        """Mask (n,) bool: actuators moving faster than ``threshold_m_s``.

        Parameters
        ----------
        threshold_m_s : float [m/s]
            speed limit of "still" (default 1 mm/s).
        """
        return np.abs(self.velocities_m_s) > threshold_m_s

    def _effective(self, t: float) -> np.ndarray:
        """Valve states in effect at time t (commands delayed by each actuator's dead time)."""
        if len(self._hist) == 1:
            return self._hist[0][1].copy()
        times = np.array([h[0] for h in self._hist])
        idx = np.searchsorted(times, t - self._p.dead + 1e-12, side="right") - 1
        return np.stack([h[1] for h in self._hist])[idx, np.arange(self.n)]

    def step(self, valves: Sequence[int] | np.ndarray, dt_s: float) -> np.ndarray:
        """Command ``valves`` now and advance by ``dt_s``.

        Parameters
        ----------
        valves : array_like (n,) int
            commanded valve states (:class:`Valve`: -1 vent, 0 closed, +1 inflate) from now on.
        dt_s : float [s], >= 0

        Returns
        -------
        lengths : ndarray (n,) [m]
        """
        v = np.asarray(valves, int).reshape(-1)
        if v.size != self.n:
            raise ValueError(f"expected {self.n} valve states, got {v.size}")
        if np.any(np.abs(v) > 1):
            raise ValueError(f"valve states must be -1 (vent), 0 (closed) or 1 (inflate), got {v}")
        if not dt_s >= 0:
            raise ValueError(f"dt must be >= 0, got {dt_s}")
        t0, t1 = self.t_s, self.t_s + float(dt_s)
        if not np.array_equal(v, self._hist[-1][1]):
            self._hist.append((t0, v.copy()))
        # split [t0, t1] where any actuator's effective valve changes
        cuts = sorted({tc + d for tc, _ in self._hist[1:] for d in self._deads if t0 < tc + d < t1})
        a = t0
        p, s = self._p, self.state
        for b in [*cuts, t1]:
            if b <= a:
                continue
            eff = self._effective(a)
            x, c, m = _advance(p, s.x_m, s.creep_m, s.memory_m, s.burst, eff, b - a)
            s.x_m, s.creep_m, s.memory_m = x, c, m
            self.t_s = b
            self._check_burst()
            a = b
        self.t_s = t1
        # forget commands no actuator can still be waiting for
        horizon = t1 - float(p.dead.max()) - 1e-9
        while len(self._hist) > 2 and self._hist[1][0] <= horizon:
            self._hist.pop(0)
        return self.lengths_m

    def _check_burst(self) -> None:
        L = self.lengths_m
        over = L > self._p.burst
        for j in np.flatnonzero(over & ~self._over):
            self.events.append(BurstEvent(self.t_s, int(j), float(L[j])))
        self.state.burst |= over
        self._over = over


# ---------------------------------------------------------------------------------------
# batch replay of a pulse schedule (closed form, vectorised over parameter sets)
# ---------------------------------------------------------------------------------------


def _schedule(pulses: Iterable[tuple[float, int, float]], dead: float) -> tuple[np.ndarray, np.ndarray]:
    """Breakpoints and valve states of a pulse list; a new pulse replaces a running one."""
    pts: list[tuple[float, int]] = []
    ev = sorted((float(t), int(v), float(d)) for t, v, d in pulses)
    for i, (t, v, d) in enumerate(ev):
        end = t + d
        if i + 1 < len(ev):
            end = min(end, ev[i + 1][0])
        pts.append((t + dead, v))
        pts.append((end + dead, int(Valve.CLOSED)))
    if not pts:
        return np.zeros(0), np.zeros(0, int)
    times = np.array([q[0] for q in pts])
    states = np.array([q[1] for q in pts], int)
    return times, states


def replay(
    params: ActuatorParams | Sequence[ActuatorParams],
    pulses: Iterable[tuple[float, int, float]],
    t_s: np.ndarray,
    state: PlantState | None = None,
    t0_s: float | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Lengths of one actuator driven by a pulse schedule, at the sample times.

    Vectorised over parameter sets: pass a sequence of p ActuatorParams to evaluate p
    variants of the same actuator at once (used by the fits).

    Parameters
    ----------
    params : ActuatorParams or sequence (p,) of them
    pulses : iterable of (start_s, valve, duration_s)
        commanded pulses; valve +1 inflate, -1 vent. A pulse ends early when the next starts.
    t_s : ndarray (k,) [s]
        sample times, non-decreasing.
    state : PlantState, optional
        state at ``t0_s`` (default rest), arrays (p,).
    t0_s : float, optional
        start time (default: min(t_s[0], first pulse)).

    Returns
    -------
    lengths : ndarray (k, p) [m] (or (k,) for a single ActuatorParams)
    moving : ndarray (k, p) bool
        a valve was open (after dead time) at the sample.
    """
    single = isinstance(params, ActuatorParams)
    plist = _as_param_list(params, None)
    p = _P(plist)
    n = len(plist)
    t_s = np.asarray(t_s, float)
    pulses = list(pulses)
    st = PlantState.rest(n) if state is None else state.copy()
    L = np.empty((t_s.size, n))
    mov = np.zeros((t_s.size, n), bool)
    # one schedule per distinct dead time (usually one)
    for dead in np.unique(p.dead):
        cols = np.flatnonzero(p.dead == dead)
        pc = _P([plist[i] for i in cols])
        bt, bv = _schedule(pulses, float(dead))
        start = t_s[0] if t_s.size else 0.0
        if t0_s is not None:
            start = t0_s
        elif bt.size:
            start = min(start, bt[0])
        edges = np.concatenate([[start], bt[bt > start], [np.inf]])
        vals = np.concatenate([[0], bv[bt > start]])
        x, c, m, burst = st.x_m[cols], st.creep_m[cols], st.memory_m[cols], st.burst[cols]
        over = _lengths(pc, x, c) > pc.burst
        burst = burst | over
        lo = np.searchsorted(t_s, edges[:-1], side="left")
        hi = np.searchsorted(t_s, edges[1:], side="left")
        for i in range(edges.size - 1):
            v = np.full(cols.size, vals[i])
            if hi[i] > lo[i]:
                h = (t_s[lo[i] : hi[i]] - edges[i])[:, None]
                xs, cs, ms = _advance(pc, x, c, m, burst, v, h)
                L[lo[i] : hi[i], cols] = _lengths(pc, xs, cs)
                mov[lo[i] : hi[i], cols] = (v != Valve.CLOSED) | burst
            if np.isfinite(edges[i + 1]):
                x, c, m = _advance(pc, x, c, m, burst, v, edges[i + 1] - edges[i])
                burst = burst | (_lengths(pc, x, c) > pc.burst)
    if single:
        return L[:, 0], mov[:, 0]
    return L, mov


# ---------------------------------------------------------------------------------------
# inverse for feed-forward control
# ---------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Pulse:
    """A feed-forward pulse; unpacks as ``valve, duration_s = pulse``.

    Attributes
    ----------
    valve : Valve
    duration_s : float [s]
        valve opening time, within [0, max_pulse_s].
    expected_length_mm : float [mm]
        where the pulse is expected to leave the actuator (after creep when compensated).
    reachable : bool
        False when the target lies beyond what a fill can reach (saturation) or below the
        rest length, or the pulse was clipped to ``max_pulse_s``: the pulse then goes as far
        as it can, and ``expected_length_mm`` says how far.
    """

    valve: Valve
    duration_s: float
    expected_length_mm: float
    reachable: bool

    def __iter__(self):
        yield self.valve
        yield self.duration_s


def pulse_for_elongation(
    current_length_mm: float,
    target_length_mm: float,
    params: ActuatorParams,
    max_pulse_s: float = 2.0,
    settled: bool = True,
    tolerance_mm: float = 0.1,
) -> Pulse:
    """The valve pulse that takes a settled actuator from its length to a target length.

    Inverts the exponential approaches: a fill from elongation x0 to x1 takes
    ``tau_in ln((S - x0) / (S - x1))``, a vent ``tau_out ln(x0 / x1)``. With ``settled``
    (default) the target is the length after creep has settled: a settled actuator holding
    air x is ``rest + (1 - k) x`` long, so the pneumatic step is the length step / (1 - k).
    The first-cycle set is not known from one length and is ignored (it is a slow offset
    that closed-loop control removes).

    Parameters
    ----------
    current_length_mm, target_length_mm : float [mm]
    params : ActuatorParams
    max_pulse_s : float [s]
        longest pulse (the firmware's ``pulse_max_ms``, 2000 by default).
    settled : bool
        target is the settled length (after creep) rather than the length at pulse end.
    tolerance_mm : float [mm]
        below this difference no pulse is needed (returns CLOSED, 0 s).

    Returns
    -------
    Pulse
        unpacks as ``(valve, duration_s)``; see its ``reachable`` and ``expected_length_mm``.
    """
    rest, S = params.rest_length_mm, params.stroke_mm
    gain = (1.0 - params.creep_fraction) if settled else 1.0  # length per unit of x
    x0 = max(0.0, (current_length_mm - rest) / gain)
    x1 = (target_length_mm - rest) / gain
    if abs(target_length_mm - current_length_mm) < tolerance_mm:
        return Pulse(Valve.CLOSED, 0.0, float(current_length_mm), True)
    to_len = lambda x: rest + gain * x  # noqa: E731
    if x1 > x0:
        reachable = True
        x0 = min(x0, S * (1 - 1e-12))
        if x1 >= S * (1 - 1e-9):  # beyond saturation: a fill never gets there
            reachable = False
            dur = max_pulse_s
        else:
            dur = params.tau_in_s * math.log((S - x0) / (S - x1))  # T = tau_in ln((S - x0)/(S - x1))
        if dur > max_pulse_s:
            reachable, dur = False, max_pulse_s
        x_end = S - (S - x0) * math.exp(-dur / params.tau_in_s)
        return Pulse(Valve.INFLATE, float(dur), float(to_len(x_end)), reachable)
    reachable = True
    if x1 <= 0 or x0 <= 0:  # at or below rest: venting approaches rest, never passes it
        reachable = x1 >= 0 or x0 <= 0
        dur = max_pulse_s if x0 > 0 else 0.0
    else:
        dur = params.tau_out_s * math.log(x0 / x1)  # T = tau_out ln(x0 / x1)
    if dur > max_pulse_s:
        reachable, dur = False, max_pulse_s
    x_end = x0 * math.exp(-dur / params.tau_out_s)
    if target_length_mm < rest:
        reachable = False
    return Pulse(Valve.VENT, float(dur), float(to_len(x_end)), reachable)


def linear_model_mm(
    cumulative_inflation_s: np.ndarray, rest_mm: float = 47.0, mm_per_s: float = 31.0 / 2.0
) -> np.ndarray:
    """The upstream simulator's static model: L = 47 mm + 31 mm per 2000 ms of cumulative inflation.

    Parameters
    ----------
    cumulative_inflation_s : ndarray (k,) [s]
    rest_mm : float [mm]
        47 upstream; the comparisons in docs/twin.md use each file's measured rest instead
        (the charitable reading: the rest offset of the bench is not the model's error).
    mm_per_s : float [mm/s]
        elongation per second of cumulative inflation: 15.5 upstream (31 mm per 2 s).

    Returns
    -------
    ndarray (k,) [mm]
    """
    return rest_mm + mm_per_s * np.asarray(cumulative_inflation_s, float)  # L = L0 + 15.5 mm/s * T_cum
