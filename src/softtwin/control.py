"""Closed-loop positioning of a platform (the paper's State 3), model-based.

The paper runs a PID on the observed error until the platform is within 3 mm. On PETER that took
a median 13.6 s per move, and 21 % of the moves hit the 20-iteration cap: a linear gain on a
saturating, creeping, dead-timed pneumatic actuator needs many small corrections. Here the
actuator model does most of the work and the feedback removes what the model gets wrong.
One *cycle* (docs/control.md has the equations and the figures):

1. **Inverse kinematics** (constant curvature, :func:`softtwin.kinematics.inverse_kinematics`)
   from the loop's current length estimate l_hat, so the solution is the nearest one, inside
   the length limits (less ``limit_margin_m``) and above each actuator's *vent floor* (the
   first-cycle set keeps a stretched actuator from venting back to rest). With redundancy (the
   tip of several modules) a few nearby solutions are compared and one that needs clearly less
   valve time is preferred (venting is 2.5 times slower than filling on PETER).
2. **Feed-forward** through the actuator model (:class:`ActuatorModel`: the plant of
   :mod:`softtwin.model.actuator`, the one the twin simulates, with the robot's ``[actuator]``
   table): per actuator the valve and the opening time T that bring the length,
   ``aim_horizon_s`` after the pulse ends (dead time and creep during and after the pulse
   included), to the IK length. First guess from the exponential inverse
   (:func:`softtwin.model.actuator.pulse_for_elongation`), refined on the plant. Openings longer
   than the firmware's ``pulse_max`` are chained.
3. **Settle**: wait ``lag_s`` after the valves close (the TOF filter catches up in 2-3 samples
   at 7 Hz), average the residual r = l_obs - L_model over ``window_s``.
4. **Feedback**: a Kalman filter on the model mismatch b of every actuator (an integral-like
   correction of everything the feed-forward gets wrong: rest length, stroke, creep), with the
   observation's noise as the sensors make it: common to a module's actuators (its TOF), all
   but none in how they differ (its bend, from the IMUs); the response gain g of each actuator
   learned from the innovations (a scalar Kalman filter per actuator and direction);
   l_hat = L_model + b. Reached when |FK(l_hat) - target| <= ``tolerance_m - margin_m`` and the
   estimate is sure enough (error + ``confidence`` sigma <= tolerance, else one more window);
   otherwise the next cycle, until the time-out or the iteration cap.

Safety, before every pulse:

- commanded lengths stay inside [length_min, length_max];
- every pulse is bounded twice (:meth:`ClosedLoop._durations`): its extremum (pulse end, or
  settled after creep) by the best estimate plus ``limit_sigmas`` (3) standard deviations of the
  estimate (mismatch variance) and two of the pulse's effect (gain uncertainty), and by the model
  alone (the commands, without the sensors' correction):
  a suspiciously low height never buys more inflation than the model predicts for the
  commanded lengths;
- observed lengths no actuator can have (a TOF reading 0 or its maximum) and residuals that jump
  by more than the commanded change can explain stop the move (``failed``), valves closed;
- an invalid estimate (a sensor marked invalid, no pose) closes every valve and stops the move;
- the firmware's cumulative-inflation counter (``fill_max``: +1 ms per ms of inflation, -1/3.5
  ms per ms of venting) is mirrored (and synced from ``STA``): a pulse that would pass
  ``fill_max_s - fill_margin_s`` is not sent; the move stops with the reason (vent to recover).

:class:`ClosedLoop` is a state machine the server calls from its loop (:meth:`ClosedLoop.start`,
then :meth:`ClosedLoop.update` at any rate, :meth:`ClosedLoop.stop`); :class:`PIDLoop` is the
paper's PID with the same interface, for comparison (``benchmarks/bench_closed_loop.py``).

Units: SI inside (m, s); device commands take seconds; modules are 1-based and actuators
0-based on the device, as on the wire.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Protocol, Sequence

import numpy as np

from . import kinematics as kin
from .model.actuator import ActuatorParams, Plant, PlantState, Valve, pulse_for_elongation
from .protocol import VENT_RATIO  # the firmware's fill counter drops by 1/VENT_RATIO ms per ms of venting
from .robot import Robot

__all__ = [
    "MODES",
    "Device",
    "StartResult",
    "MoveStatus",
    "ActuatorModel",
    "FillBudget",
    "ClosedLoop",
    "PIDLoop",
    "solve_target",
    "observation_covariance",
]

#: Modes of a move (:attr:`MoveStatus.mode`).
MODES = ("idle", "moving", "reached", "timeout", "stopped", "failed")
#: Firmware defaults (protocol v1): longest pulse, cumulative inflation limit [s].
PULSE_MAX_S = 2.0
FILL_MAX_S = 6.0


class Device(Protocol):
    """What the loop needs of a device: :class:`softtwin.link.SerialLink`, the twin's
    ``VirtualDevice``, or a test double. Results have ``ok`` (bool) and ``reason`` (str)."""

    def inflate(self, module: int, actuator: int, duration_s: float): ...

    def vent(self, module: int, actuator: int, duration_s: float): ...

    def close_all(self): ...


@dataclass(frozen=True)
class StartResult:
    """Outcome of :meth:`ClosedLoop.start`.

    Attributes
    ----------
    ok : bool
        The move has started.
    reason : str
        "" when ok and the target is reachable; otherwise why not (an unreachable target
        names the closest reachable point in mm).
    ik : IKResult or None
        The inverse kinematics of the target (``ik.position`` is the closest reachable point).
    """

    ok: bool
    reason: str
    ik: kin.IKResult | None = None


@dataclass(frozen=True)
class MoveStatus:
    """Where a move stands (:meth:`ClosedLoop.update`).

    Attributes
    ----------
    mode : str
        "idle", "moving", "reached", "timeout", "stopped" or "failed".
    error_m : float [m]
        Observed distance from the platform to the target (the settled-window estimate; NaN
        before the first one).
    pulses : int
        Valve commands sent in this move.
    elapsed_s : float [s]
        Since :meth:`ClosedLoop.start`.
    reason : str
        Why the move ended ("" while moving).
    iterations : int
        Feed-forward/feedback cycles done.
    suspect : tuple (str, int) or None
        The sensor a "failed" move ended on, for the server to mark: ``("imu", m)`` an IMU
        found frozen, ``("module", m)`` module m observed where the commanded pulses cannot
        have put it (its TOF, or its actuators); modules 1-based.
    """

    mode: str
    error_m: float
    pulses: int
    elapsed_s: float
    reason: str = ""
    iterations: int = 0
    suspect: tuple | None = None

    @property
    def done(self) -> bool:
        """The move is over (any mode but "moving")."""
        return self.mode != "moving"


# ---------------------------------------------------------------------------------------------
# actuator model
# ---------------------------------------------------------------------------------------------


class ActuatorModel:
    """The actuator model (:class:`softtwin.model.actuator.Plant`, the one the twin simulates, with
    the robot's ``[actuator]`` table) driven by the pulses the loop commands: the controller's copy of the robot's air.

    It tracks the state (held elongation y, creep c, stretch memory m) from the commands alone,
    with their dead time, and predicts what a pulse will do (:meth:`simulate`) or which pulse
    gives a wanted change (:meth:`durations_for`, through :func:`pulse_for_elongation` refined on
    the plant). The plant's equations, per actuator (SI)::

        inflate: dy/dt = (S - y) / tau_in        vent: dy/dt = (s - y) / tau_out
        creep:   dc/dt = (k y - c) / tau_creep   length: L = rest + y - c

    Parameters
    ----------
    params : sequence (N,) of ActuatorParams
    """

    def __init__(self, params: Sequence[ActuatorParams]):
        self.params = list(params)
        self.n = len(self.params)
        a = lambda name, s=1.0: np.array([getattr(p, name) * s for p in self.params], float)  # noqa: E731
        self.rest = a("rest_length_mm", 1e-3)
        self.S = a("stroke_mm", 1e-3)
        self.k = a("creep_fraction")
        self.O = a("first_cycle_offset_mm", 1e-3)
        self.dead = a("dead_time_s")
        self.tin = a("tau_in_s")
        self.tout = a("tau_out_s")
        self.plant: Plant | None = None
        # commanded pulses (before dead time): actuator -> (valve, t_on, t_off) [s]
        self.pulses: dict[int, tuple[int, float, float]] = {}
        self._busy = -math.inf  # when the last commanded pulse stops acting [s]

    # --- state -----------------------------------------------------------------------------------
    @property
    def initialised(self) -> bool:
        return self.plant is not None

    @property
    def t(self) -> float:
        """Time the model has been advanced to [s] (NaN before :meth:`reset`)."""
        return self.plant.t_s if self.plant is not None else math.nan

    @property
    def elongation(self) -> np.ndarray:
        """Held elongation y (N,) [m]."""
        return self.plant.state.x_m.copy()

    def lengths(self) -> np.ndarray:
        """Model lengths now, (N,) [m]: L = rest + y - c."""
        return self.plant.lengths_m.copy()

    def settled_lengths(self) -> np.ndarray:
        """Lengths once creep has settled with the valves closed, (N,) [m]: rest + (1 - k) y."""
        return self.rest + (1.0 - self.k) * self.plant.state.x_m

    def vent_floor(self) -> np.ndarray:
        """Length a long vent approaches now, (N,) [m]: the first-cycle set s = O m / S holds
        y >= s, settled rest + (1 - k) s (it fades with tau_first_cycle)."""
        return self.rest + (1.0 - self.k) * self.O * self.plant.state.memory_m / self.S

    def opening_times(self, change_m) -> np.ndarray:
        """Rough valve time (N,) [s] for length changes (N,) [m] from now: the exponential
        approaches inverted, creep ignored; inf where a change cannot be reached (saturation,
        vent floor). Fill: tau_in ln((S - y0) / (S - y1)); vent: tau_out ln((y0 - s) / (y1 - s))."""
        y0 = self.plant.state.x_m
        s = self.O * self.plant.state.memory_m / self.S  # the set a vent approaches
        y1 = y0 + np.asarray(change_m, float) / (1.0 - 0.5 * self.k)
        with np.errstate(divide="ignore", invalid="ignore"):
            fill = self.tin * np.log((self.S - y0) / (self.S - y1))
            vent = self.tout * np.log((y0 - s) / (y1 - s))
        T = np.where(y1 > y0, np.where(y1 < self.S, fill, np.inf), np.where(y1 > s, vent, np.inf))
        return np.where(np.isfinite(T), np.maximum(T, 0.0), np.inf)

    def reset(self, t_s: float, lengths_m, mask=None) -> None:
        """(Re)initialise actuators (``mask``, default all) from observed lengths, assumed settled.

        Settled: c = k y, so L = rest + (1 - k) y, y = (L - rest) / (1 - k); m = y. Below the
        rest length y = 0 (the difference is left to the loop's mismatch term). Call it when no
        pulse is in flight.
        """
        L = np.asarray(lengths_m, float)
        mask = np.ones(self.n, bool) if mask is None else np.asarray(mask, bool)
        y = np.clip((L - self.rest) / (1.0 - self.k), 0.0, 0.98 * self.S)
        if self.plant is None:
            st = PlantState.rest(self.n)
        else:
            self.advance_to(t_s)
            st = self.plant.state.copy()
        st = PlantState(np.where(mask, y, st.x_m), np.where(mask, self.k * y, st.creep_m),
                        np.where(mask, y, st.memory_m), np.zeros(self.n, bool))
        self.plant = Plant(self.params, t0_s=float(t_s), state=st)
        for j in np.flatnonzero(mask):
            self.pulses.pop(int(j), None)

    # --- dynamics --------------------------------------------------------------------------------
    def _commanded(self, t: float) -> np.ndarray:
        v = np.zeros(self.n, int)
        for j, (valve, on, off) in self.pulses.items():
            if on <= t < off:
                v[j] = valve
        return v

    def advance_to(self, t_s: float) -> None:
        """Run the plant up to ``t_s`` [s] with the commanded pulses (the plant adds the dead time)."""
        pl = self.plant
        if pl is None or not t_s > pl.t_s:
            return
        cuts = sorted({e for _, on, off in self.pulses.values() for e in (on, off) if pl.t_s < e < t_s})
        for b in [*cuts, float(t_s)]:
            pl.step(self._commanded(pl.t_s + 1e-12), b - pl.t_s)
        self.pulses = {j: q for j, q in self.pulses.items() if q[2] + self.dead[j] > pl.t_s}

    def command(self, j: int, valve: int, t_cmd_s: float, duration_s: float) -> None:
        """Record a pulse sent at ``t_cmd_s`` for ``duration_s`` (it replaces a running one, as in
        the firmware)."""
        self.advance_to(t_cmd_s)
        self.pulses[int(j)] = (int(valve), float(t_cmd_s), float(t_cmd_s) + float(duration_s))
        self._busy = max(self._busy, float(t_cmd_s) + float(duration_s) + float(self.dead[j]))

    def close_all(self, t_s: float) -> None:
        """Every valve commanded closed at ``t_s``."""
        self.advance_to(t_s)
        for j, (valve, on, off) in list(self.pulses.items()):
            if on >= t_s:
                del self.pulses[j]
            elif off > t_s:
                self.pulses[j] = (valve, on, float(t_s))
        if self._busy > t_s:
            self._busy = max((q[2] + self.dead[j] for j, q in self.pulses.items()), default=float(t_s))

    def busy_until(self) -> float:
        """When the last commanded pulse stops (or stopped) acting: its end + dead time, or -inf [s]."""
        return self._busy

    def simulate(self, valve, duration_s, horizon_s: float) -> dict:
        """What pulses sent now (one per actuator) lead to, from the current state.

        Runs two copies of the plant (with and without the pulses) through the pulse ends.
        Only valid when no pulse is in flight.

        Parameters
        ----------
        valve : ndarray (N,) int
        duration_s : ndarray (N,) [s]
        horizon_s : float [s]
            ``L_aim`` is taken this long after each pulse's end (inf: the settled length).

        Returns
        -------
        dict of ndarray (N,) [m]
            ``end``: at the pulse's end (its extremum before creep), ``aim``: ``horizon_s``
            after it, ``inf``: settled, ``free_end``/``free_aim``/``free_inf``: the same
            instants without the pulse, ``y_end``: held elongation at the end.
        """
        valve = np.asarray(valve, int)
        T = np.where(valve != 0, np.asarray(duration_s, float), 0.0)
        st = self.plant.state
        on = Plant(self.params, t0_s=0.0, state=st.copy())
        off = Plant(self.params, t0_s=0.0, state=st.copy())
        ends = T + self.dead
        aims = ends + (0.0 if math.isinf(horizon_s) else horizon_s)
        times = sorted({*T[T > 0].tolist(), *ends.tolist(), *(aims.tolist() if math.isfinite(horizon_s) else [])})
        zeros = np.zeros(self.n, int)
        out = {k: np.empty(self.n) for k in ("end", "aim", "free_end", "free_aim", "y_end")}
        t = 0.0
        for e in times:
            cmd = np.where(T > t + 1e-12, valve, 0)
            on.step(cmd, e - t)
            off.step(zeros, e - t)
            t = e
            hit = np.abs(ends - e) < 1e-12
            if hit.any():
                out["end"][hit] = on.lengths_m[hit]
                out["y_end"][hit] = on.state.x_m[hit]
                out["free_end"][hit] = off.lengths_m[hit]
            hit = np.abs(aims - e) < 1e-12
            if hit.any() and math.isfinite(horizon_s):
                out["aim"][hit] = on.lengths_m[hit]
                out["free_aim"][hit] = off.lengths_m[hit]
        out["inf"] = self.rest + (1.0 - self.k) * out["y_end"]  # settled: c = k y
        out["free_inf"] = self.rest + (1.0 - self.k) * st.x_m
        if math.isinf(horizon_s):
            out["aim"], out["free_aim"] = out["inf"], out["free_inf"]
        return out

    def durations_for(self, valve, effect_m, horizon_s: float, max_s: float, rounds: int = 5):
        """Pulse durations (N,) [s] that change the length at the aim time by ``effect_m`` (N,) [m].

        The change is relative to no pulse (L_aim - L_free_aim, creep included). First guess
        from the exponential inverse (:func:`pulse_for_elongation` on the held elongation),
        then ``rounds`` corrections of the elongation goal by the plant's own prediction.

        Returns
        -------
        T : ndarray (N,) [s]
            0 where ``valve`` is 0; ``max_s`` where the change is beyond one pulse.
        sim : dict
            :meth:`simulate` at ``T``.
        """
        valve = np.asarray(valve, int)
        effect = np.where(valve != 0, np.asarray(effect_m, float), 0.0)
        y0 = self.plant.state.x_m.copy()
        y_goal = y0 + effect
        T = np.zeros(self.n)
        sim = None
        for _ in range(rounds):
            for j in np.flatnonzero(valve):
                p = self.params[j]
                pulse = pulse_for_elongation(p.rest_length_mm + y0[j] * 1e3, p.rest_length_mm + y_goal[j] * 1e3, p,
                                             max_pulse_s=max_s, settled=False, tolerance_mm=1e-6)
                T[j] = pulse.duration_s if int(pulse.valve) == int(valve[j]) else 0.0
            sim = self.simulate(valve, T, horizon_s)
            got = sim["aim"] - sim["free_aim"]
            err = effect - got
            if np.all(np.abs(err[valve != 0]) < 2e-5):
                break
            dy = sim["y_end"] - y0
            slope = np.clip(np.where(np.abs(dy) > 1e-6, got / np.where(np.abs(dy) > 1e-6, dy, 1.0), 1.0), 0.5, 1.2)
            y_goal = np.clip(y_goal + err / slope, 0.0, self.S * (1 - 1e-6))
        return np.where(valve != 0, np.clip(T, 0.0, max_s), 0.0), sim


class FillBudget:
    """Mirror of the firmware's cumulative-inflation counter, per actuator.

    fill += T_inflate; fill -= T_vent / 3.5; fill >= 0 (protocol/serial/README.md). The firmware
    refuses an ``INF`` that would take the counter past ``fill_max_s``.

    Parameters
    ----------
    n : int
    fill_max_s : float [s]
    """

    def __init__(self, n: int, fill_max_s: float = FILL_MAX_S):
        self.fill_s = np.zeros(n)
        self.fill_max_s = float(fill_max_s)

    def room_s(self) -> np.ndarray:
        """Inflation time left per actuator (N,) [s]."""
        return self.fill_max_s - self.fill_s

    def add(self, j: int, valve: int, duration_s: float) -> None:
        """Count ``duration_s`` [s] of ``valve`` on actuator j (negative: a pulse cut short)."""
        if valve == Valve.INFLATE:
            self.fill_s[j] = max(0.0, self.fill_s[j] + duration_s)
        elif valve == Valve.VENT:
            self.fill_s[j] = max(0.0, self.fill_s[j] - duration_s / VENT_RATIO)

    def sync(self, reported_s) -> None:
        """Take the firmware's reported counters (STA fills) when they are higher."""
        r = np.asarray(reported_s, float)
        if r.shape == self.fill_s.shape:
            self.fill_s = np.maximum(self.fill_s, r)


@dataclass(frozen=True)
class _Box(kin.Geometry):
    """A Geometry whose length limits are per actuator (for the IK inside a tighter box)."""

    lo_flat: np.ndarray | None = None
    hi_flat: np.ndarray | None = None

    def flat_limits(self):
        return self.lo_flat.copy(), self.hi_flat.copy()


def boxed(geo: kin.Geometry, lo_m, hi_m) -> kin.Geometry:
    """``geo`` with per-actuator length limits (N,) [m] (for :func:`solve_target`)."""
    from dataclasses import fields

    base = {f.name: getattr(geo, f.name) for f in fields(kin.Geometry)}
    return _Box(**base, lo_flat=np.asarray(lo_m, float), hi_flat=np.asarray(hi_m, float))


def observation_covariance(geo: kin.Geometry, sigma_m: float, diff_sigma_m: float) -> np.ndarray:
    """Covariance of one window's observed actuator lengths, (N, N) [m^2], block-diagonal by module.

    The observer turns a module's TOF height and IMU angles into constant-curvature lengths
    l_j = s - r (a cos phi_j + b sin phi_j): their errors share the height's (``sigma_m`` on
    every actuator, fully correlated), while how they differ is the bend, which the IMUs
    measure all but exactly (``diff_sigma_m``). A module of more than 3 actuators has length
    modes outside span{1, cos phi, sin phi} that no sensor sees; they get ``sigma_m``, as if
    observed (the commands alone bound them, :meth:`ClosedLoop._durations`)::

        R_m = sigma^2 1 1^T + diff_sigma^2 (Pi - 1 1^T / n) + sigma^2 (I - Pi)

    Pi: the projection onto span{1, cos phi, sin phi} of the module's n actuators.

    Parameters
    ----------
    geo : Geometry
    sigma_m, diff_sigma_m : float [m]
    """
    N = geo.n_actuators
    R = np.zeros((N, N))
    for m in range(geo.n_modules):
        a, b = geo.offsets[m], geo.offsets[m + 1]
        n = b - a
        B = np.column_stack([np.ones(n), geo.cos_a[m], geo.sin_a[m]])
        U, sv, _ = np.linalg.svd(B, full_matrices=False)
        U = U[:, sv > 1e-9 * sv[0]]
        Pi = U @ U.T  # projection onto what the sensors see
        one = np.full((n, n), 1.0 / n)  # projection onto the common mode
        R[a:b, a:b] = (sigma_m ** 2 * n * one + diff_sigma_m ** 2 * (Pi - one)
                       + sigma_m ** 2 * (np.eye(n) - Pi))
    return R


def solve_target(geo: kin.Geometry, target_m, platform: int | None, initial_m, tries: int = 6) -> kin.IKResult:
    """IK of ``target_m`` for upper platform ``platform`` (1..M, None = tip), nearest solution first.

    Starts from ``initial_m`` (the current lengths: least motion); if that does not reach the
    target (a local minimum), retries from mid-range and a few fixed corners of the length box,
    and returns the best.
    """
    M = geo.n_modules
    k = M if platform is None else int(platform) - 1
    best = kin.inverse_kinematics(geo, target_m, k, initial_m)
    if best.success:
        return best
    lo, hi = geo.flat_limits()
    rng = np.random.default_rng(12345)
    starts = [(lo + hi) / 2] + [lo + (hi - lo) * rng.uniform(0.15, 0.85, lo.shape) for _ in range(tries - 1)]
    for s0 in starts:
        # keep the lengths of the modules above the platform (they do not move)
        s0 = np.where(np.arange(geo.n_actuators) < geo.offsets[min(k + 1, M)], s0, np.clip(initial_m, lo, hi))
        r = kin.inverse_kinematics(geo, target_m, k, s0)
        if r.residual < best.residual:
            best = r
        if r.success:
            break
    return best


# ---------------------------------------------------------------------------------------------
# the loop
# ---------------------------------------------------------------------------------------------

_IDLE, _SETTLE, _PULSE = "idle", "settle", "pulse"


class ClosedLoop:
    """Model-based closed loop to a platform position (see the module docstring).

    Parameters
    ----------
    robot : Robot
    device : Device
        Gets ``inflate``/``vent``/``close_all`` calls (modules 1-based, actuators 0-based).
    tolerance_m : float [m]
        The move is reached when the observed error is within ``tolerance_m - margin_m``.
    timeout_s : float [s]
    max_iterations : int
        Feed-forward/feedback cycles per move.
    margin_m : float [m]
        Kept below the tolerance for what the observer cannot see: its model error against the
        real bending (0.5-1.4 mm at PETER's tip on the twin) and the residual noise. Default
        ``tolerance_m / 2``.
    params : ActuatorParams or sequence (N,), optional
        The actuator model (default the robot's ``[actuator]`` table for every actuator).
    pulse_max_s, fill_max_s : float [s]
        The firmware's limits (default protocol v1: 2 s, 6 s; take them from the device's
        ``info`` when connected).
    fill_margin_s : float [s]
        Kept free below ``fill_max_s``.
    max_total_s : float [s]
        Longest opening of one valve per cycle: beyond ``pulse_max_s`` it is sent as a chain of
        pulses, each replacing the one running shortly before it ends (the firmware lets the
        latest command win), so a long vent (tau_out is slow) needs one cycle, not several.
    lag_s : float [s]
        Wait after the valves close before the observation is used (the TOF filter's lag).
    window_s : float [s]
        Averaging window of the residual r = l_obs - L_model.
    aim_horizon_s : float [s]
        The feed-forward targets the length this long after a pulse's end (creep included):
        when the loop looks again (``lag_s + window_s``) plus about half the creep time
        constant, so the creep still to come after "reached" is small; ``inf``: settled.
    obs_sigma_m : float [m]
        Standard deviation of one window's mean residual, common to a module's actuators (TOF
        noise through the filter: about 1 mm on PETER for a 0.4 s window; scaled by
        sqrt(0.4 s / window)). Also the noise of a length mode no sensor sees (a module of more
        than 3 actuators), as if observed.
    obs_diff_sigma_m : float [m]
        The same for how a module's observed lengths differ from their mean (its bend: the
        IMUs' angles through the actuators' radius; 0.01 mm on the twin, 0.1 mm allows for real
        actuators off their nominal radius).
    gain_sigma : float
        Relative uncertainty of a pulse's effect once the actuator's response gain has been
        measured (process noise of the mismatch filter).
    gain_sigma_unknown : float
        The same before it has been measured (the spread of real actuators: strokes +-10 %,
        fill time constants +-30 %).
    limit_gain_sigma : float
        The same for the safety bound once measured (at least ``gain_sigma``): a gain measured
        on a long fill underestimates a short one of a fast-filling actuator (the perturbed
        twin: learned 1.05 where a short fill gives 1.3).
    drift_sigma_m : float [m / sqrt(s)]
        Slow drift of the mismatch (process noise per sqrt(second)).
    rest_band_m : float [m]
        When the model starts, actuators observed shorter than rest + this are taken as vented.
    limit_margin_m : float [m]
        Commanded lengths stay this far inside [length_min, length_max].
    limit_room_m, limit_room_max_m : float [m]
        The IK first looks for lengths this far inside the limits (the safety bound keeps a
        pulse ``limit_sigmas`` standard deviations short of a limit: a solution at the limit
        would end short of its target); the room doubles up to ``limit_room_max_m`` each cycle
        the bound held a pulse back. Without such a solution: the limits (``limit_margin_m``).
    floor_margin_m : float [m]
        The IK first looks for lengths at least this far above each actuator's vent floor
        (the first-cycle set keeps a stretched actuator from venting back to rest; near the
        floor a vent approaches it ever more slowly), then 0.3 mm above it, never below.
    deadband_m : float [m]
        Length changes below it are not commanded.
    min_pulse_s : float [s]
        Shorter pulses are not sent (the valve's resolution).
    bias_allow_m : float [m]
        The commands alone (the model without the sensors' correction) may take an actuator at
        most this far past a limit (see :meth:`_durations`): what the sensors can buy.
    implausible_m : float [m]
        Observed lengths shorter than vented (or length_min) less this, or longer than the
        burst length (``actuator.burst_length_mm``; length_max if higher) plus this, are a
        sensor fault: the move stops, nothing is inflated. (Longer than length_max alone is
        not: an edit may lower the limit below where an actuator is; the loop vents it back.)
    jump_max_m : float [m]
        A mean residual that moves by more than ``jump_max_m + 0.35 |commanded change|`` from
        the prediction is a sensor fault (a TOF reading 0, a loose sensor): the move stops.
    frozen_bend_m : float [m]
        An IMU whose reading stays bit for bit the same while the commanded pulses bend its
        module or one below it by this much (an actuator's length against its module's mean:
        1 mm on PETER's 30 mm radius is 1.9 degrees, 30 steps of the IMU's 1/16 degree, still
        20 if the actuators give only 0.7 of it) is frozen: the move stops.
    limit_sigmas : float
        Every pulse's extremum stays this many standard deviations of the estimate inside the
        length limits (:meth:`_durations`; two of the pulse's effect). The estimate's error is
        close to normal (fault 10: error / sigma with a standard deviation of 0.78-0.97),
        so a pulse that ends at the bound passes the limit with a probability of 2.3 % at 2
        sigma, 0.13 % at 3.
    confidence : float
        A move within the acceptance is only declared reached once error + confidence * sigma
        <= tolerance, sigma the position uncertainty of the estimate (the mismatch filter's
        variance through the kinematics); otherwise the loop observes one more window, at most
        ``max_extra_windows`` times.
    max_extra_windows : int
    pin_held : bool
        When three cycles in a row gained little while the safety bound held pulses back (a
        target next to a limit), pin the actuators it held where they are and solve again with
        the others (with redundancy they often make up for them); False: end there, within
        the tolerance or not converging.
    hold : bool
        After "reached", keep watching (with :meth:`update`) and correct when the error grows
        past the tolerance again (creep, load); the status stays "reached" while it holds.
    clock : callable () -> float [s], or object with ``now()``, optional
        Stamps the commands when they are sent (each command waits for its ACK on a link), on
        the same time base as ``now_s`` (``time.monotonic`` for a real link, the
        ``VirtualClock`` for the twin); default the ``now_s`` of the call.
    """

    def __init__(
        self,
        robot: Robot,
        device: Device,
        *,
        tolerance_m: float = 3e-3,
        timeout_s: float = 30.0,
        max_iterations: int = 12,
        margin_m: float | None = None,
        params: ActuatorParams | Sequence[ActuatorParams] | None = None,
        pulse_max_s: float = PULSE_MAX_S,
        fill_max_s: float = FILL_MAX_S,
        fill_margin_s: float = 0.1,
        max_total_s: float = 6.0,
        lag_s: float = 0.35,
        window_s: float = 0.4,
        aim_horizon_s: float = 1.5,
        obs_sigma_m: float = 1.0e-3,
        obs_diff_sigma_m: float = 0.1e-3,
        gain_sigma: float = 0.08,
        gain_sigma_unknown: float = 0.2,
        limit_gain_sigma: float = 0.12,
        drift_sigma_m: float = 0.05e-3,
        rest_band_m: float = 2.5e-3,
        limit_margin_m: float = 0.2e-3,
        floor_margin_m: float = 1.5e-3,
        limit_room_m: float = 1.5e-3,
        limit_room_max_m: float = 4e-3,
        deadband_m: float = 0.25e-3,
        min_pulse_s: float = 0.005,
        bias_allow_m: float = 0.0,
        implausible_m: float = 8e-3,
        jump_max_m: float = 4e-3,
        frozen_bend_m: float = 1.0e-3,
        limit_sigmas: float = 3.0,
        confidence: float = 3.0,
        max_extra_windows: int = 6,
        pin_held: bool = True,
        hold: bool = False,
        clock=None,
    ):
        if not tolerance_m > 0:
            raise ValueError(f"tolerance_m must be > 0, got {tolerance_m}")
        if not timeout_s > 0:
            raise ValueError(f"timeout_s must be > 0, got {timeout_s}")
        self.robot = robot
        self.device = device
        self.clock = clock
        self.geo = kin.Geometry.of(robot)
        self.tolerance_m = float(tolerance_m)
        self.margin_m = tolerance_m / 2 if margin_m is None else float(margin_m)
        if not 0 <= self.margin_m < self.tolerance_m:
            raise ValueError(f"margin_m must be in [0, tolerance_m), got {self.margin_m}")
        self.timeout_s = float(timeout_s)
        self.max_iterations = int(max_iterations)
        N = self.geo.n_actuators
        if params is None:
            params = ActuatorParams.from_table(robot.table("actuator"))
        if isinstance(params, ActuatorParams):
            params = [params] * N
        self.params = list(params)
        if len(self.params) != N:
            raise ValueError(f"params: {len(self.params)} ActuatorParams for {N} actuators")
        self.model = ActuatorModel(self.params)
        self.budget = FillBudget(N, fill_max_s)
        self.pulse_max_s = float(pulse_max_s)
        self.fill_margin_s = float(fill_margin_s)
        self.max_total_s = max(float(max_total_s), self.pulse_max_s)
        self.floor_margin_m = float(floor_margin_m)
        self.limit_room_m = float(limit_room_m)
        self.limit_room_max_m = max(float(limit_room_max_m), self.limit_room_m)
        self._chain: dict[int, list] = {}  # actuator -> [valve, planned end, next send] of a long opening
        self.lag_s = float(lag_s)
        self.window_s = float(window_s)
        self.aim_horizon_s = float(aim_horizon_s)
        self.obs_sigma_m = float(obs_sigma_m)
        self.obs_diff_sigma_m = float(obs_diff_sigma_m)
        if not (self.obs_sigma_m > 0 and self.obs_diff_sigma_m > 0):
            raise ValueError(f"obs_sigma_m and obs_diff_sigma_m must be > 0, got {obs_sigma_m}, {obs_diff_sigma_m}")
        self.gain_sigma = float(gain_sigma)
        self.gain_sigma_unknown = float(gain_sigma_unknown)
        self.limit_gain_sigma = float(limit_gain_sigma)
        self.drift_sigma_m = float(drift_sigma_m)
        self.rest_band_m = float(rest_band_m)
        self.deadband_m = float(deadband_m)
        self.min_pulse_s = float(min_pulse_s)
        self.jump_max_m = float(jump_max_m)
        self.implausible_m = float(implausible_m)
        self.frozen_bend_m = float(frozen_bend_m)
        self.limit_sigmas = float(limit_sigmas)
        if not self.limit_sigmas >= 0:
            raise ValueError(f"limit_sigmas must be >= 0, got {limit_sigmas}")
        self._imu_ref = None  # (roll, pitch, model bends) when each IMU's reading last changed
        self.bias_allow_m = float(bias_allow_m)
        self.confidence = float(confidence)
        self.max_extra_windows = int(max_extra_windows)
        self.pin_held = bool(pin_held)
        self.hold = bool(hold)
        self.lo, self.hi = self.geo.flat_limits()
        # the longest an actuator can physically be (it bursts beyond): an edit may lower
        # length_max below where an actuator is; that is a robot to vent back, not a bad sensor
        burst = float(robot.table("actuator").get("burst_length_mm", 90.0)) * 1e-3
        self.hi_physical = np.maximum(self.hi, burst)
        margin = float(limit_margin_m)
        # IK inside the limits less the margin (Geometry is frozen: a shrunk copy)
        self.geo_ik = replace(self.geo, length_min=self.geo.length_min + margin, length_max=self.geo.length_max - margin)
        self.lo_cmd, self.hi_cmd = self.geo_ik.flat_limits()
        self.module_of = np.repeat(np.arange(self.geo.n_modules), self.geo.counts)  # 0-based
        # room inside the limits only for modules of 3 actuators: with more, lengths have a mode
        # no sensor sees (4 on a square: l0 + l2 - l1 - l3 leaves height and bend alone); a room
        # found along it is commanded, not observed, and the loop inflates it again and again
        self._room_ok = np.repeat(np.asarray(self.geo.counts) == 3, self.geo.counts)
        self.index_in_module = np.concatenate([np.arange(n) for n in self.geo.counts])
        # learned per actuator, kept across moves: response gain of fills [0] and vents [1]
        self.gain = np.ones((2, N))
        self.gain_known = np.zeros((2, N), bool)
        self.gain_var = np.full((2, N), self.gain_sigma_unknown ** 2)  # its variance
        # mismatch filter: b = l - L_model (mean), its covariance P (block-diagonal by module;
        # an actuator never observed is unknown), when last observed
        self.bias = np.zeros(N)
        self.bias_cov = np.zeros((N, N))
        self._bias_unknown = np.ones(N, bool)
        self.bias_t = -math.inf
        self._obs_R = observation_covariance(self.geo, self.obs_sigma_m, self.obs_diff_sigma_m)
        self._pending_change = np.zeros(N)  # model change commanded since the last observation
        self._pending_valve = np.zeros(N, int)
        self._idle_reset()
        self._reset_move()
        self.mode = "idle"
        self.now = math.nan

    # --- public API ------------------------------------------------------------------------------
    def start(self, target_m, platform: int | None, now_s: float, estimate) -> StartResult:
        """Start a move of upper platform ``platform`` (1..M; None = the tip) to ``target_m``.

        Parameters
        ----------
        target_m : array_like (3,) [m]
            World position.
        platform : int or None
        now_s : float [s]
            Current time on the device's clock.
        estimate : softtwin.observers.Estimate
            The current observation.

        Returns
        -------
        StartResult
            Not ok (and nothing moves) when the estimate is invalid, the platform does not
            exist, or the target is farther than ``tolerance_m - margin_m`` from every point
            the loop may command (lengths within the limits less ``limit_margin_m``):
            ``ik.position`` is then the closest one.
        """
        M = self.geo.n_modules
        if platform is not None and (isinstance(platform, bool) or not isinstance(platform, (int, np.integer))
                                     or not 1 <= platform <= M):
            return StartResult(False, f"platform {platform!r} outside 1..{M} (None = the tip)")
        target = np.asarray(target_m, float).reshape(-1)
        if target.size != 3 or not np.all(np.isfinite(target)):
            return StartResult(False, f"target must be 3 finite coordinates [m], got {np.asarray(target_m).tolist()}")
        why = self._invalid(estimate)
        if why:
            return StartResult(False, why)
        if self._active:
            self.stop("replaced by a new move")
        self.now = float(now_s)
        self._sync_model(now_s, np.asarray(estimate.pose.lengths, float))
        l_hat = self.estimated_lengths
        ik = self._solve(target, platform, l_hat, full=True)
        accept = self.tolerance_m - self.margin_m
        if ik.residual > accept:
            p = ik.position * 1e3
            return StartResult(
                False,
                f"unreachable: the closest reachable point is ({p[0]:.1f}, {p[1]:.1f}, {p[2]:.1f}) mm, "
                f"{ik.residual * 1e3:.1f} mm from the target",
                ik,
            )
        self._reset_move()
        self.mode = "moving"
        self.target = target
        self.platform = platform
        self.k = M if platform is None else int(platform) - 1
        self.n_free = self.geo.offsets[min(self.k + 1, M)]
        self.t0 = float(now_s)
        self._idle_reset()
        observed = math.isfinite(self.bias_t) and self.bias_t >= self.model.busy_until() + self.lag_s - 1e-9
        if observed and self._still(now_s):
            self._plan(now_s)  # observed since the last motion: plan now (the model carries the creep)
        else:
            self._begin_settle(max(now_s, self.model.busy_until() + self.lag_s))
        return StartResult(True, "" if ik.success else f"within tolerance of the workspace: {ik.reason}", ik)

    def update(self, now_s: float, estimate) -> MoveStatus:
        """Advance the loop: observe, and send the commands that are due.

        Call it at any rate (a few times per TOF period at least), also between moves: at rest it
        keeps observing, so that the next move can be planned at once.

        Parameters
        ----------
        now_s : float [s]
        estimate : softtwin.observers.Estimate

        Returns
        -------
        MoveStatus
        """
        self.now = float(now_s)
        why = self._invalid(estimate)
        if why:
            self._idle_reset()
            if self._active:
                self._finish("failed", why, close=True)
            return self.status()
        l_obs = np.asarray(estimate.pose.lengths, float)
        if not self.model.initialised:
            self._sync_model(now_s, l_obs)
        self.model.advance_to(now_s)
        r = l_obs - self.model.lengths()
        why = self._frozen_imu(estimate)
        if why:
            if self._active:
                self._finish("failed", why, close=True)
            return self.status()
        if not self._active:
            self._idle_observe(now_s, r)
            return self.status()
        if self.phase == _PULSE and self._chain:
            self._continue_chains(now_s)
        if self.phase == _PULSE and not self._chain and now_s >= self.model.busy_until():
            self._begin_settle(self.model.busy_until() + self.lag_s)
        if self.phase == _SETTLE and now_s >= self.window_t0:
            dt = now_s - self._acc_last if self._acc_n else 0.0
            if self._acc_n == 0 or dt > 0:
                w = dt if self._acc_n else 1e-3
                self._acc += r * w
                self._acc_w += w
                self._acc_n += 1
                self._acc_last = now_s
            if now_s - self.window_t0 >= self.window_s - 1e-9 and self._acc_n >= 2:
                if self._fuse(self._acc / self._acc_w, now_s - self.window_t0, now_s):
                    self._plan(now_s)
        if self.mode == "moving" and now_s - self.t0 > self.timeout_s:
            self._finish("timeout", f"not within {self.tolerance_m * 1e3:.1f} mm after {self.timeout_s:.1f} s", close=True)
        return self.status()

    def stop(self, reason: str = "stopped") -> MoveStatus:
        """Stop now: every valve closed (``device.close_all()``), mode "stopped"."""
        if self._active:
            self._finish("stopped", reason, close=True)
        else:
            self._close()
        return self.status()

    def status(self) -> MoveStatus:
        """The current :class:`MoveStatus`."""
        if math.isfinite(self.t0):
            elapsed = (self.t_end if self.t_end is not None else self.now) - self.t0
        else:
            elapsed = 0.0
        return MoveStatus(self.mode, self.error_m, self.n_pulses, max(0.0, elapsed), self.reason, self.iterations,
                          self.suspect)

    @property
    def _pinned(self) -> bool:
        """Some actuator is pinned where the safety bound held it back (this move)."""
        return bool(np.isfinite(self._pin_lo).any() or np.isfinite(self._pin_hi).any())

    def _prior_cov(self) -> np.ndarray:
        """P, (N, N) [m^2], with every actuator never observed an independent 1 m^2 prior
        (far wider than any observation)."""
        P = self.bias_cov.copy()
        u = self._bias_unknown
        if u.any():
            P[u, :] = 0.0
            P[:, u] = 0.0
            P[u, u] = 1.0
        return P

    @property
    def bias_var(self) -> np.ndarray:
        """Variance of each actuator's mismatch, diag(P), (N,) [m^2]; inf if never observed."""
        return np.where(self._bias_unknown, np.inf, np.diag(self.bias_cov))

    @property
    def estimated_lengths(self) -> np.ndarray:
        """The loop's corrected actuator lengths now, l_hat = L_model + b, (N,) [m]."""
        return self.model.lengths() + self.bias

    # --- internals: observation ------------------------------------------------------------------
    @property
    def _active(self) -> bool:
        return self.mode == "moving" or (self.mode == "reached" and self.hold)

    def _reset_move(self) -> None:
        self.phase = _IDLE
        self.target = None
        self.platform = None
        self.k = self.geo.n_modules
        self.n_free = self.geo.n_actuators
        self.t0 = math.nan
        self.t_end = None
        self.error_m = math.nan
        self.n_pulses = 0
        self.iterations = 0
        self.reason = ""
        self.suspect = None
        self._errors: list[float] = []
        self._room_m = self.limit_room_m  # IK room inside the limits (grows when pulses are held back)
        self._extra_windows = 0  # windows looked again before declaring reached
        self._held_windows = 0  # windows waited while the safety bound held every pulse back
        N = self.geo.n_actuators
        # where the IK may put each actuator this move: pinned where the bound held it back
        self._pin_lo, self._pin_hi = np.full(N, -np.inf), np.full(N, np.inf)
        self._capped = np.zeros(N, bool)
        self._capped_valve = np.zeros(N, int)

    def _idle_reset(self) -> None:
        self._idle_acc = np.zeros(self.geo.n_actuators)
        self._idle_w = 0.0
        self._idle_last = math.nan

    def _idle_observe(self, now_s: float, r: np.ndarray) -> None:
        """Between moves: fuse a window of residuals every ``window_s`` while nothing moves."""
        if not self._still(now_s):
            self._idle_reset()
            return
        if not math.isfinite(self._idle_last):
            self._idle_last = now_s
            self._idle_t0 = now_s
            self._idle_acc = r * 1e-3
            self._idle_w = 1e-3
            return
        dt = now_s - self._idle_last
        if dt <= 0:
            return
        self._idle_acc = self._idle_acc + r * dt
        self._idle_w += dt
        self._idle_last = now_s
        if now_s - self._idle_t0 >= self.window_s:
            self._fuse(self._idle_acc / self._idle_w, now_s - self._idle_t0, now_s)
            self._idle_reset()

    def _invalid(self, estimate) -> str:
        """Why the estimate cannot be used ("" when it can): not valid, not finite, or lengths
        no actuator can have (shorter than vented less ``implausible_m``, or longer than
        length_max plus it: a TOF reading 0 or its maximum)."""
        if estimate is None or not getattr(estimate, "valid", False):
            return "sensor invalid: the estimate is not valid (a sensor is marked invalid)"
        L = np.asarray(estimate.pose.lengths, float)
        p = np.asarray(estimate.pose.p_tip, float)
        if L.shape != (self.geo.n_actuators,) or not (np.all(np.isfinite(L)) and np.all(np.isfinite(p))):
            return "sensor invalid: the estimate has no finite pose"
        low = L < np.minimum(self.model.rest, self.lo) - self.implausible_m
        high = L > self.hi_physical + self.implausible_m
        if low.any() or high.any():
            j = int(np.flatnonzero(low | high)[0])
            return (f"sensor implausible: actuator {self.module_of[j] + 1}.{self.index_in_module[j]} observed "
                    f"{L[j] * 1e3:.1f} mm long, outside what it can be "
                    f"({(min(self.model.rest[j], self.lo[j]) - self.implausible_m) * 1e3:.1f}.."
                    f"{(self.hi_physical[j] + self.implausible_m) * 1e3:.1f} mm)")
        return ""

    def _bends(self) -> np.ndarray:
        """The model's actuator lengths less their module's mean, (N,) [m]: what bends it."""
        L = self.model.lengths()
        out = np.empty_like(L)
        for i in range(self.geo.n_modules):
            a, b = self.geo.offsets[i], self.geo.offsets[i + 1]
            out[a:b] = L[a:b] - L[a:b].mean()
        return out

    def _frozen_imu(self, estimate) -> str:
        """Why an IMU counts as frozen ("" when none does): its reading has not changed at all
        while the commanded pulses bent its module, or one below it (the IMUs measure in the
        world), by ``frozen_bend_m``. Watched while moving; an estimate without angles is not."""
        roll = getattr(estimate, "roll", None)
        pitch = getattr(estimate, "pitch", None)
        M = self.geo.n_modules
        if roll is None or pitch is None or np.shape(roll) != (M,) or not self.model.initialised:
            return ""
        roll, pitch = np.asarray(roll, float), np.asarray(pitch, float)
        bends = self._bends()
        ref = self._imu_ref
        if ref is None or not self._active:
            self._imu_ref = (roll.copy(), pitch.copy(), np.tile(bends, (M, 1)))
            return ""
        r0, p0, B0 = ref
        changed = (roll != r0) | (pitch != p0)
        r0[changed], p0[changed] = roll[changed], pitch[changed]
        B0[changed] = bends
        for i in np.flatnonzero(~changed):
            n = self.geo.offsets[i + 1]  # actuators of modules 0..i
            bent = float(np.max(np.abs(bends[:n] - B0[i, :n]))) if n else 0.0
            if bent >= self.frozen_bend_m:
                self.suspect = ("imu", i + 1)
                return (f"sensor frozen: IMU {i + 1} gave the same reading while the pulses bent "
                        f"the robot below it by {bent * 1e3:.1f} mm")
        return ""

    def _still(self, now_s: float) -> bool:
        """No valve has acted for ``lag_s``."""
        return now_s >= self.model.busy_until() + self.lag_s

    def _stamp(self, now_s: float) -> float:
        """The time to record a command at: the clock's now (it may have moved during earlier
        commands of the same cycle), or ``now_s``."""
        if self.clock is None:
            return float(now_s)
        return float(self.clock() if callable(self.clock) else self.clock.now())

    def _anchor(self, now_s: float, l_obs: np.ndarray, mask: np.ndarray) -> None:
        """Start the model of actuators ``mask`` from one observation: vented when it reads
        below rest + ``rest_band_m`` (where every actuator starts after a boot), settled otherwise."""
        lengths = np.where(l_obs < self.model.rest + self.rest_band_m, self.model.rest, l_obs)
        self.model.reset(now_s, lengths, mask)
        r = l_obs - self.model.lengths()
        # one instantaneous estimate is noisier than a window mean (1.5 x), with the same
        # structure (a module's TOF error is common to its actuators); plus the residual itself
        self.bias = np.where(mask, r, self.bias)
        P = self.bias_cov
        P[mask, :] = 0.0
        P[:, mask] = 0.0
        sub = np.ix_(mask, mask)
        P[sub] = 1.5 ** 2 * self._obs_R[sub] + np.diag(r[mask] ** 2)
        self._bias_unknown &= ~mask
        self.bias_t = -math.inf
        self._idle_reset()

    def _sync_model(self, now_s: float, l_obs: np.ndarray) -> None:
        """Bring the model to now; start it (or the actuators it has lost) from the observation."""
        N = self.geo.n_actuators
        if not self.model.initialised:
            self._anchor(now_s, l_obs, np.ones(N, bool))
            return
        self.model.advance_to(now_s)
        r = l_obs - (self.model.lengths() + self.bias)
        lost = np.abs(r) > self.jump_max_m + 3.0 * self.obs_sigma_m  # moved by someone else
        if lost.any() and self._still(now_s):
            self._anchor(now_s, l_obs, lost)

    def _begin_settle(self, window_t0: float) -> None:
        self.phase = _SETTLE
        self.window_t0 = float(window_t0)
        self._acc = np.zeros(self.geo.n_actuators)
        self._acc_w = 0.0
        self._acc_n = 0
        self._acc_last = math.nan

    def _fuse(self, residual: np.ndarray, duration_s: float, now_s: float) -> bool:
        """Fuse one window's mean residual into the mismatch filter.

        b is predicted at each pulse (b_j += (g_j - 1) dL_j, P_jj += (gain_sigma dL_j)^2) and
        drifts (P += drift^2 dt I); a window of mean r with covariance R (0.4 s / duration)
        (:func:`observation_covariance`) updates it: K = P (P + R)^-1, b += K (r - b),
        P = (I - K) P (I - K)^T + K R K^T. R knows that the TOF's noise is common to a module's
        actuators and that their differences (the module's bend, from the IMUs) are observed
        all but exactly: one window corrects how the actuators of a module differ almost
        fully, where a filter per actuator took about half of it (and left the bend, which the
        lever of the modules above multiplies, up to 1.2 mm wrong at the tip). Also learns the
        response gain from the innovation, and stops the move on a sensor fault. Returns False
        then.
        """
        nu = residual - self.bias  # innovation
        allowed = self.jump_max_m + 0.35 * np.abs(self._pending_change)
        if np.all(np.isfinite(self.bias_var)) and np.any(np.abs(nu) > allowed):
            j = int(np.argmax(np.abs(nu) - allowed))
            reason = (f"sensor inconsistent with the model: actuator {self.module_of[j] + 1}.{self.index_in_module[j]} "
                      f"observed {nu[j] * 1e3:+.1f} mm from where the commanded pulses put it")
            self.suspect = ("module", int(self.module_of[j]) + 1)
            self._pending_change[:] = 0.0
            self._pending_valve[:] = 0
            if self._active:
                self._finish("failed", reason, close=True)
            self.reason = reason
            return False
        R = self._obs_R * (0.4 / max(duration_s, 0.05))
        # the response gain, a scalar Kalman filter per actuator and direction: the innovation
        # is nu_j = (g_true - g) d + noise (P_jj + R_jj, the pulse's share in P counted again,
        # on the safe side): K = V d / (V d^2 + P_jj + R_jj), g += K nu_j, V = (1 - K d) V + q
        for j in np.flatnonzero(self._pending_valve):
            d = self._pending_change[j]
            if abs(d) > 3e-3 and not self._bias_unknown[j]:
                row = 0 if self._pending_valve[j] == Valve.INFLATE else 1
                V = self.gain_var[row, j]
                Kg = V * d / (V * d * d + self.bias_cov[j, j] + R[j, j])
                self.gain[row, j] = float(np.clip(self.gain[row, j] + Kg * nu[j], 0.7, 1.4))
                self.gain_var[row, j] = max(V * (1.0 - Kg * d), 0.0) + self.GAIN_Q
                self.gain_known[row, j] = True
        self._pending_change[:] = 0.0
        self._pending_valve[:] = 0
        if math.isfinite(self.bias_t):
            self.bias_cov[np.diag_indices_from(self.bias_cov)] += self.drift_sigma_m ** 2 * max(0.0, now_s - self.bias_t)
        P = self._prior_cov()
        K = np.linalg.solve(P + R, P).T  # K = P (P + R)^-1 (P, R symmetric)
        IK = np.eye(len(nu)) - K
        self.bias = self.bias + K @ nu
        P = IK @ P @ IK.T + K @ R @ K.T  # Joseph form: stays symmetric, positive
        self.bias_cov = 0.5 * (P + P.T)
        self._bias_unknown[:] = False
        self.bias_t = now_s
        return True

    # --- internals: control ----------------------------------------------------------------------
    def _solve(self, target, platform, l_hat, full: bool = False) -> kin.IKResult:
        """IK from l_hat within what the actuators can reach soon, the quickest of a few nearby
        solutions.

        A vent only approaches an actuator's vent floor (:meth:`ActuatorModel.vent_floor`), ever
        more slowly: the IK looks for lengths ``floor_margin_m`` above it first, then 0.3 mm
        above it (never below: out of reach until the set fades). With redundancy (the tip of
        several modules) it starts from the current lengths (the nearest solution) and from
        them shifted up and down by 3 and 6 mm, and keeps the nearest solution unless another needs
        20 % less valve time (venting is slower than filling). ``full``: the whole length range,
        nearest solution only (the workspace of the description, for :meth:`start`).

        Before all that it looks for lengths that keep room inside the limits: the safety
        bound (:meth:`_durations`) holds every pulse ``limit_sigmas`` standard deviations short
        of a limit, so a solution at the limit ends 1-2 mm short of its target ("held back").
        The room is ``limit_room_m`` and doubles (up to ``limit_room_max_m``) each cycle the bound
        held a pulse back, tried from there down to 0.5 mm in 0.5 mm steps; with redundancy most
        targets have such a solution. One that keeps room may miss the target by 0.3 of the
        acceptance (0.45 mm of 1.5 mm); without one, the limits themselves. Actuators pinned
        where the bound held them (``pin_held``) stay there, unless that leaves no room inside
        the limits.
        """
        start = np.clip(l_hat, self.lo_cmd, self.hi_cmd)
        if full:
            return solve_target(self.geo_ik, target, platform, start)
        accept = 0.1 * (self.tolerance_m - self.margin_m)
        # with room inside the limits a solution may miss by a little more: 0.45 mm of a
        # 1.5 mm acceptance, where the one at the limit would stop 1-2 mm short (held back)
        accept_room = 0.3 * (self.tolerance_m - self.margin_m)
        floor = self.model.vent_floor()
        best = None
        # rooms from the one grown so far down in 0.5 mm steps (below the base room too: 1 mm
        # of room still ends closer than none), then none
        roomy = self._room_ok & (np.arange(self.geo.n_actuators) < self.n_free)
        n = int(round(self._room_m / 0.5e-3))
        rooms = [self._room_m - k * 0.5e-3 for k in range(n)] if self.limit_room_m > 0 and roomy.any() else []
        stages = [(r, m) for r in rooms + [0.0] for m in (self.floor_margin_m, 0.3e-3)]
        for room, margin in stages:
            edge = np.where(roomy, room, 0.0)
            lo_b, hi_b = self.lo_cmd + edge, self.hi_cmd - edge
            if self._pinned:  # where the bound held them back; a pin outside the box yields to it
                lo_p, hi_p = np.maximum(lo_b, self._pin_lo), np.minimum(hi_b, self._pin_hi)
                ok = lo_p <= hi_p
                lo_b, hi_b = np.where(ok, lo_p, lo_b), np.where(ok, hi_p, hi_b)
            lo = np.maximum(lo_b, np.minimum(floor + margin, start))
            if np.any(lo > hi_b):
                continue
            geo = boxed(self.geo, lo, hi_b) if (room > 0 or np.any(lo > self.lo_cmd + 1e-9)
                                                or np.any(hi_b < self.hi_cmd - 1e-9)) else self.geo_ik
            s0 = np.clip(start, lo, hi_b)
            ik = solve_target(geo, target, platform, s0)
            if ik.residual <= (accept_room if room > 0 else accept):
                if self.n_free > 3:  # redundant: try nearby alternatives
                    cost = self._time_cost(ik.lengths, l_hat)
                    for shift in (3e-3, -3e-3, 6e-3, -6e-3):
                        alt = kin.inverse_kinematics(geo, target, self.k, np.clip(start + shift, lo, hi_b))
                        if alt.residual <= max(accept, ik.residual):
                            c = self._time_cost(alt.lengths, l_hat)
                            if c < 0.8 * cost:
                                ik, cost = alt, c
                return ik
            best = ik if best is None or ik.residual < best.residual else best
        if best is None:  # pins and floors left no box: the limits alone
            best = solve_target(self.geo_ik, target, platform, start)
        return best

    def _time_cost(self, goal, l_hat) -> float:
        """Longest valve time to go from l_hat to ``goal`` (+ 5 % of the total) [s]."""
        T = self.model.opening_times(np.where(np.arange(len(goal)) < self.n_free, goal - l_hat, 0.0))
        return float(np.max(T) + 0.05 * np.sum(T))

    def _position_sigma(self, lengths: np.ndarray) -> float:
        """Standard deviation [m] of the platform position that the mismatch covariance P implies:
        sigma^2 = trace(J^T P J) (J = dp/dl, (N, 3)); an actuator never observed counts 1 m."""
        N = self.geo.n_actuators
        eps = 1e-6
        batch = lengths[None, :] + np.vstack([np.zeros(N), eps * np.eye(N)])
        pos = kin.fk_lengths(self.geo, batch).platform(self.k)
        J = (pos[1:] - pos[0]) / eps  # (N, 3)
        P = self._prior_cov()
        return math.sqrt(max(0.0, float(np.trace(J.T @ P @ J))))

    def _error(self, lengths: np.ndarray) -> float:
        pos = kin.fk_lengths(self.geo, lengths).platform(self.k)
        return float(np.linalg.norm(pos - self.target))

    def _plan(self, now_s: float) -> None:
        """One feed-forward/feedback cycle: decide reached, or send the correcting pulses."""
        model = self.model
        l_hat = self.estimated_lengths
        self.error_m = self._error(l_hat)
        if self.mode == "reached":  # holding: correct only past the tolerance
            if self.error_m <= self.tolerance_m:
                self._begin_settle(now_s)
                return
            self.mode, self.t_end, self.reason = "moving", None, ""
            self.t0, self.iterations, self._errors = now_s, 0, []  # a new correction
        if self.error_m <= self.tolerance_m - self.margin_m:
            sigma = self._position_sigma(l_hat)
            if self.error_m + self.confidence * sigma > self.tolerance_m and self._extra_windows < self.max_extra_windows:
                self._extra_windows += 1  # within the acceptance, but not surely within the tolerance: look again
                self._begin_settle(now_s)
                return
            self._finish("reached", "", close=False)
            if self.hold:
                self._begin_settle(now_s)
            return
        if self.iterations >= self.max_iterations:
            self._finish("timeout", f"iteration cap ({self.max_iterations}) reached at {self.error_m * 1e3:.1f} mm", close=True)
            return
        ik = self._solve(self.target, self.platform, l_hat)
        accept = self.tolerance_m - self.margin_m
        if ik.residual > accept:
            # the actuators cannot reach the target soon (vent floors): go to the closest point
            gap = float(np.linalg.norm(kin.fk_lengths(self.geo, l_hat).platform(self.k) - ik.position))
            if gap <= accept and not self._pinned:  # (pinned: closer is closer; it ends when it stops gaining)
                self._finish(
                    "failed",
                    f"not reachable now: the closest point within the vent floors (the first-cycle set of "
                    f"stretched actuators) is {ik.residual * 1e3:.1f} mm from the target; reached that point",
                    close=True,
                )
                return
        self._errors.append(self.error_m)
        # three cycles gained less than 20 %: held back at a limit or a floor, or noise
        stalled = len(self._errors) >= 4 and self._errors[-1] > 0.8 * self._errors[-4]
        if stalled and self.error_m > accept and self.pin_held and self._capped.any() and not self._pinned:
            # held back by the safety bound at a limit: pin the actuators it holds where they
            # are and let the others make up for them (with redundancy they often can)
            held = self._capped & (self._capped_valve == Valve.INFLATE)
            self._pin_hi = np.where(held, l_hat + self.PIN_SLACK_M, self._pin_hi)
            held = self._capped & (self._capped_valve == Valve.VENT)
            self._pin_lo = np.where(held, l_hat - self.PIN_SLACK_M, self._pin_lo)
            self._errors = [self.error_m]
            ik = self._solve(self.target, self.platform, l_hat)
            stalled = False
        if stalled:
            if self.error_m <= self.tolerance_m:
                self._finish("reached", f"within tolerance ({self.error_m * 1e3:.1f} mm); closer is held back "
                             "by the length limits or the vent floors", close=False)
            else:
                self._finish("failed", f"not converging: {self.error_m * 1e3:.1f} mm after {self.iterations} cycles",
                             close=True)
            return
        goal = np.clip(ik.lengths, self.lo_cmd, self.hi_cmd)
        N = self.geo.n_actuators
        free = np.arange(N) < self.n_free
        H = self.aim_horizon_s
        base = model.simulate(np.zeros(N, int), np.zeros(N), H)  # the course without a pulse (creep)
        want = goal - (base["free_aim"] + self.bias)  # true change wanted at the aim time
        valve = np.where(want > self.deadband_m, int(Valve.INFLATE), np.where(want < -self.deadband_m, int(Valve.VENT), 0))
        valve = np.where(free, valve, 0)
        g = np.where(valve == Valve.VENT, self.gain[1], self.gain[0])
        T = self._durations(valve, goal, g, H)
        self._capped_valve = np.where(self._capped, valve, 0)
        if self._capped.any():  # the bound held a pulse back: look for lengths farther inside next cycle
            self._room_m = min(2.0 * self._room_m, self.limit_room_max_m)
        # the firmware's fill counter: never run into it
        room = self.budget.room_s() - self.fill_margin_s
        over = (valve == Valve.INFLATE) & (T > room)
        T = np.where(over, np.maximum(room, 0.0), T)
        T = np.floor(T * 1000.0 + 1e-6) / 1000.0  # whole ms on the wire, rounded down (towards safety)
        send = (valve != 0) & (T >= self.min_pulse_s)
        if over.any() and not send.any():
            j = int(np.flatnonzero(over)[0])
            if self.error_m <= self.tolerance_m and self._pinned:
                self._finish("reached", f"within tolerance ({self.error_m * 1e3:.1f} mm); closer is held back by the "
                             "length limits and the fill limit", close=False)
                return
            self._finish(
                "failed",
                f"fill limit: actuator {self.module_of[j] + 1}.{self.index_in_module[j]} has "
                f"{self.budget.fill_s[j]:.2f} s of cumulative inflation (firmware limit {self.budget.fill_max_s:.1f} s); "
                "vent it to recover",
                close=True,
            )
            return
        if not send.any() and self._capped.any() and self._held_windows < self.max_extra_windows:
            self._held_windows += 1  # held back by the safety bound's uncertainty: observe again
            self._begin_settle(now_s)
            return
        if not send.any():
            if self.error_m <= self.tolerance_m:
                self._finish("reached", "within tolerance; no correction left above the valve resolution", close=False)
            else:
                self._finish("failed", f"no pulse within the limits can reduce the error ({self.error_m * 1e3:.1f} mm)", close=True)
            return
        valve = np.where(send, valve, 0)
        T = np.where(send, T, 0.0)
        self._extra_windows = self._held_windows = 0
        sim = model.simulate(valve, T, H)
        change = sim["aim"] - sim["free_aim"]  # model change of each pulse
        self.iterations += 1
        self.phase = _PULSE
        self._chain = {}
        for j in np.flatnonzero(send):
            t_sent = self._stamp(now_s)
            seg = min(float(T[j]), self.pulse_max_s)
            res = self._send(j, int(valve[j]), seg, now_s)
            if getattr(res, "ok", False) and T[j] > seg + 1e-9:
                # a long opening: continue it shortly before this pulse ends
                self._chain[int(j)] = [int(valve[j]), t_sent + float(T[j]), t_sent + seg - self.CHAIN_LEAD_S, t_sent + seg]
            if not getattr(res, "ok", False):
                reason = getattr(res, "reason", "") or "refused"
                detail = getattr(res, "detail", "")
                self._finish(
                    "failed",
                    f"device refused {'INF' if valve[j] > 0 else 'VNT'} on actuator {self.module_of[j] + 1}."
                    f"{self.index_in_module[j]}: {reason}{(' (' + detail + ')') if detail else ''}",
                    close=True,
                )
                return
            # predicted mismatch after the pulse: b += (g - 1) dL, P += (sigma_g dL)^2
            known = self.gain_known[0 if valve[j] == Valve.INFLATE else 1, j]
            sg = self.gain_sigma if known else self.gain_sigma_unknown
            self.bias[j] += (g[j] - 1.0) * change[j]
            self.bias_cov[j, j] += (sg * change[j]) ** 2
            self._pending_change[j] += change[j]
            self._pending_valve[j] = valve[j]

    #: Process noise of a learned gain per update (it drifts, and depends on the pulse's size).
    GAIN_Q = 0.015 ** 2

    #: An actuator pinned where the safety bound held it back may still go this far [m].
    PIN_SLACK_M = 0.1e-3

    #: A chained pulse is sent this long before the running one ends [s].
    CHAIN_LEAD_S = 0.05

    def _continue_chains(self, now_s: float) -> None:
        """Send the next pulse of each long opening that is due (it replaces the running one)."""
        for j, (valve, end, due, seg_end) in list(self._chain.items()):
            if now_s < due:
                continue
            t_sent = self._stamp(now_s)
            remaining = np.floor((end - t_sent) * 1000.0 + 1e-6) / 1000.0
            seg = min(remaining, self.pulse_max_s)
            unrun = max(0.0, seg_end - t_sent)  # the running pulse is cut short by the new one
            if remaining < self.min_pulse_s or (
                    valve == Valve.INFLATE and seg - unrun > self.budget.room_s()[j] - self.fill_margin_s):
                del self._chain[j]  # done (or the fill budget ends it: the running pulse finishes)
                continue
            res = self._send(j, valve, seg, now_s)
            if not getattr(res, "ok", False):
                self._finish("failed", f"device refused a chained pulse on actuator {self.module_of[j] + 1}."
                             f"{self.index_in_module[j]}: {getattr(res, 'reason', '') or 'refused'}", close=True)
                return
            self.budget.add(j, valve, -unrun)
            if remaining > seg + 1e-9:
                self._chain[j] = [valve, end, t_sent + seg - self.CHAIN_LEAD_S, t_sent + seg]
            else:
                del self._chain[j]

    def _durations(self, valve: np.ndarray, goal: np.ndarray, g: np.ndarray, H: float) -> np.ndarray:
        """Pulse durations (N,) [s] that bring l_hat to ``goal`` at the aim time, within the bounds.

        Solves b + L_free_aim + g (L_aim - L_free_aim) = goal (the model's change scaled by the
        learned gain g). Then two bounds on the extremum d of each pulse (the highest length of a
        fill, the lowest of a vent, at its end or settled after creep; d relative to the course
        without the pulse, L_free_end)::

            estimate: L_free_end + b + g d +- sqrt(k^2 P + (2 sigma_g g d)^2)   within [length_min, length_max]
            model:    L_free_end + d                 within [length_min - allow, length_max + allow]

        The first is the best estimate with its uncertainty: k = ``limit_sigmas`` standard
        deviations of the estimate (the mismatch's variance P: a measured, normal error), two of
        the pulse's effect (the gain's relative uncertainty sigma_g: ``gain_sigma_unknown`` until
        measured, ``gain_sigma`` after; a spread of actuators, bounded, not a normal error). The
        second bounds every pulse by the model, not by the sensor alone: whatever the sensors
        say (a suspiciously low height), the commands alone never take the model more than
        ``bias_allow_m`` past a limit. A pulse that would cross is shortened; the settled
        length is kept inside the limits too.
        """
        model = self.model
        n = np.arange(model.n)
        b = self.bias
        known = self.gain_known[np.where(valve == Valve.VENT, 1, 0), n]
        sg = np.where(known, max(self.gain_sigma, self.limit_gain_sigma), self.gain_sigma_unknown)
        P = np.where(np.isfinite(self.bias_var), self.bias_var, self.obs_sigma_m ** 2)
        fill, vent = valve == Valve.INFLATE, valve == Valve.VENT
        allow = self.bias_allow_m
        k = self.limit_sigmas
        # the bound takes a learned gain below 1 as 1: a gain learned from a few noisy windows
        # can be 25 % low (0.88 for a true 1.10 on a perturbed twin), and a pulse near the limit
        # must not trust it; the aim does (accuracy)
        gb = np.maximum(g, 1.0)
        factor = gb * (1.0 + 2.0 * sg)  # to turn an excess into a smaller goal
        rest = model.rest
        g_model = np.where(self.gain_known[0], self.gain[0], 1.0)
        goal = np.asarray(goal, float)
        self._capped = np.zeros(model.n, bool)

        def solve(target):
            base = model.simulate(np.zeros(model.n, int), np.zeros(model.n), H)
            effect = (target - b - base["free_aim"]) / g  # model change wanted
            v = np.where(np.sign(effect) == np.sign(valve), valve, 0)
            return model.durations_for(v, effect, H, self.max_total_s)

        def excess(sim):
            up = np.maximum(sim["end"], sim["inf"]) - sim["free_end"]  # extremum of a fill
            down = np.minimum(sim["end"], sim["inf"]) - sim["free_end"]  # of a vent
            # k sigma of the estimate, two of the gain (sigma_g is a spread, not a normal error)
            # the model's: its elongation scaled by the measured fill gain (a weaker actuator
            # than the table: the commands alone take it less far; a constant sensor offset
            # does not change the gain, which is learned from changes)
            model_top = rest + g_model * (sim["free_end"] + up - rest)
            top = np.maximum(sim["free_end"] + b + gb * up + np.sqrt(k * k * P + (2.0 * sg * gb * up) ** 2),
                             model_top - allow)
            bottom = np.minimum(sim["free_end"] + b + gb * down - np.sqrt(k * k * P + (2.0 * sg * gb * down) ** 2),
                                sim["free_end"] + down + allow)
            return np.where(fill, top - self.hi, np.where(vent, self.lo - bottom, -1.0))  # > 0: crosses

        target = goal.copy()
        T, sim = solve(target)
        # settled inside the limits (creep after the aim time), for fills near length_min / vents near max
        settled = b + sim["inf"]
        shift = np.where(fill & (settled < self.lo_cmd), self.lo_cmd - settled,
                         np.where(vent & (settled > self.hi_cmd), self.hi_cmd - settled, 0.0))
        if np.any(shift != 0):
            target = target + shift
            T, sim = solve(target)
        for _ in range(4):
            ex = excess(sim)
            bad = ex > 1e-7
            if not bad.any():
                return T
            # lower the goal of the crossing pulses by what crosses, seen through the factor
            self._capped |= bad
            target = np.where(bad, target - np.sign(valve) * (ex + 2e-5) / factor, target)
            T, sim = solve(target)
        bad = excess(sim) > 1e-7
        if not bad.any():
            return T
        self._capped |= bad
        # still crossing (the effect is far from linear near saturation or the vent floor):
        # shorten those pulses by bisection on their duration
        lo_T, hi_T = np.zeros_like(T), T.copy()
        for _ in range(12):
            mid = np.where(bad, 0.5 * (lo_T + hi_T), T)
            crosses = excess(model.simulate(valve, mid, H)) > 1e-7
            hi_T = np.where(bad & crosses, mid, hi_T)
            lo_T = np.where(bad & ~crosses, mid, lo_T)
        return np.where(bad, lo_T, T)

    def _send(self, j: int, valve: int, T: float, now_s: float):
        module, act = int(self.module_of[j]) + 1, int(self.index_in_module[j])
        t_cmd = self._stamp(now_s)
        res = self.device.inflate(module, act, T) if valve == Valve.INFLATE else self.device.vent(module, act, T)
        if getattr(res, "ok", False):
            self.model.command(j, valve, t_cmd, T)
            self.budget.add(j, valve, T)
            self.n_pulses += 1
        return res

    def _close(self) -> None:
        try:
            self.device.close_all()
        finally:
            if self.model.initialised and math.isfinite(self.now):
                self.model.close_all(self._stamp(self.now))

    def _finish(self, mode: str, reason: str, close: bool) -> None:
        self._chain = {}
        if close:
            self._close()
        self.mode = mode
        self.reason = reason
        self.t_end = self.now
        if mode != "reached":
            self.phase = _IDLE


# ---------------------------------------------------------------------------------------------
# the paper's PID, for comparison
# ---------------------------------------------------------------------------------------------


class PIDLoop(ClosedLoop):
    """The paper's State 3: a PID on the observed error until within the tolerance.

    Per actuator, on the length error e_j = l*_j - l_obs,j of the IK solution of the target
    (re-solved from the observed lengths every cycle)::

        u_j = Kp e_j + Ki sum(e_j) + Kd (e_j - e_j,prev)      [m]
        T_j = u_j / rate_in      (inflate, u_j > 0)
        T_j = -u_j / rate_out    (vent, u_j < 0)

    with the upstream simulator's linear actuator (31 mm per 2000 ms of inflation; venting
    3.5 times slower, the firmware's VENT_RATIO), pulses clipped to ``pulse_max_s``, then the same
    observation window as :class:`ClosedLoop` before the next cycle, and a 20-cycle cap as on
    the real robot. No creep, dead time or saturation model; the same limits on the targets and
    the same fill budget.
    """

    def __init__(self, robot: Robot, device: Device, *, kp: float = 1.0, ki: float = 0.2, kd: float = 0.0,
                 rate_in_m_s: float = 15.5e-3, max_iterations: int = 20, **kw):
        kw.setdefault("margin_m", 0.0)
        kw.setdefault("implausible_m", 1.0)  # the paper's loop had no plausibility check
        super().__init__(robot, device, max_iterations=max_iterations, **kw)
        self.kp, self.ki, self.kd = kp, ki, kd
        self.rate_in = rate_in_m_s
        self.rate_out = rate_in_m_s / VENT_RATIO

    def _reset_move(self) -> None:
        super()._reset_move()
        N = self.geo.n_actuators
        self._integral = np.zeros(N)
        self._prev = None

    def _fuse(self, residual, duration_s, now_s) -> bool:
        """The PID uses the window's mean observation as it is (no model, no filter)."""
        self.bias = np.asarray(residual, float).copy()
        self.bias_cov = np.eye(self.geo.n_actuators) * self.obs_sigma_m ** 2
        self._bias_unknown = np.zeros(self.geo.n_actuators, bool)
        self.bias_t = now_s
        return True

    def _plan(self, now_s: float) -> None:
        l_obs = self.model.lengths() + self.bias
        self.error_m = self._error(l_obs)
        if self.error_m <= self.tolerance_m - self.margin_m:
            self._finish("reached", "", close=False)
            return
        if self.iterations >= self.max_iterations:
            self._finish("timeout", f"iteration cap ({self.max_iterations}) reached at {self.error_m * 1e3:.1f} mm", close=True)
            return
        ik = solve_target(self.geo, self.target, self.platform, np.clip(l_obs, self.lo, self.hi))
        e = np.clip(ik.lengths, self.lo, self.hi) - l_obs
        e[self.n_free:] = 0.0
        self._integral += e
        d = np.zeros_like(e) if self._prev is None else e - self._prev
        self._prev = e
        u = self.kp * e + self.ki * self._integral + self.kd * d  # u = Kp e + Ki sum e + Kd de
        valve = np.where(u > self.deadband_m, int(Valve.INFLATE), np.where(u < -self.deadband_m, int(Valve.VENT), 0))
        T = np.where(valve > 0, u / self.rate_in, -u / self.rate_out)  # linear actuator
        T = np.clip(np.where(valve != 0, T, 0.0), 0.0, self.pulse_max_s)
        room = self.budget.room_s() - self.fill_margin_s
        T = np.where(valve > 0, np.minimum(T, np.maximum(room, 0.0)), T)
        T = np.round(T, 3)
        send = (valve != 0) & (T >= self.min_pulse_s)
        self.iterations += 1
        if not send.any():
            self._begin_settle(now_s)
            return
        for j in np.flatnonzero(send):
            res = self._send(j, int(valve[j]), float(T[j]), now_s)
            if not getattr(res, "ok", False):
                self._finish("failed", f"device refused a pulse: {getattr(res, 'reason', '')}", close=True)
                return
        self.phase = _PULSE
