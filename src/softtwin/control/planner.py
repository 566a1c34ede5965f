"""Where the actuators should go, and how long to open each valve to get them there.

- The inverse kinematics (:func:`solve_target`; :meth:`Planner.solve` with room inside the
  limits, above the vent floors, the quickest of a few nearby solutions, pins).
- The pulses (:meth:`Planner.pulses`): valve and opening time per actuator through the
  actuator model, each bounded twice against the length limits (:meth:`Planner.durations`).

docs/control.md, steps 1 and 2 and "Safety", has the equations and the figures.
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace

import numpy as np

from softtwin.control.actuators import ActuatorModel
from softtwin.control.config import Noise, Reach, Safety, Timing
from softtwin.control.mismatch import GainFilter, MismatchFilter
from softtwin.model import kinematics as kin
from softtwin.model.actuator import Valve

__all__ = ["boxed", "solve_target", "Limits", "Planner"]


@dataclass(frozen=True)
class _Box(kin.Geometry):
    """A Geometry whose length limits are per actuator (for the IK inside a tighter box)."""

    lo_flat: np.ndarray | None = None
    hi_flat: np.ndarray | None = None

    def flat_limits(self):
        return self.lo_flat.copy(), self.hi_flat.copy()


def boxed(geo: kin.Geometry, lo_m, hi_m) -> kin.Geometry:
    """``geo`` with per-actuator length limits (N,) [m] (for :func:`solve_target`).

    Parameters
    ----------
    geo : Geometry
    lo_m, hi_m : array_like (N,) [m]
        The lowest and highest length of each actuator.
    """
    base = {f.name: getattr(geo, f.name) for f in fields(kin.Geometry)}
    return _Box(**base, lo_flat=np.asarray(lo_m, float), hi_flat=np.asarray(hi_m, float))


def solve_target(geo: kin.Geometry, target_m, platform: int | None, initial_m, tries: int = 6) -> kin.IKResult:
    """IK of ``target_m`` for upper platform ``platform`` (1..M, None = tip), nearest solution first.

    Starts from ``initial_m`` (the current lengths: least motion); if that does not reach the
    target (a local minimum), retries from mid-range and a few fixed corners of the length box,
    and returns the best.

    Parameters
    ----------
    geo : Geometry
        The robot, with the length limits the solution stays within.
    target_m : array_like (3,) [m]
        World position.
    platform : int or None
        The upper platform, 1..M (None: the tip).
    initial_m : ndarray (N,) [m]
        The current lengths.
    tries : int
        Starts besides ``initial_m`` (mid-range first, then seeded random points of the box).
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


@dataclass(frozen=True)
class Limits:
    """The length limits a loop works within, per actuator (N,) [m].

    Attributes
    ----------
    lo, hi : ndarray (N,) [m]
        The description's length_min and length_max.
    lo_cmd, hi_cmd : ndarray (N,) [m]
        What may be commanded: the limits less ``limit_margin_m``.
    hi_physical : ndarray (N,) [m]
        The longest an actuator can be (it bursts beyond; length_max if higher): an edit may
        lower length_max below where an actuator is, a robot to vent back, not a bad sensor.
    geo_ik : Geometry
        The geometry with the commanded limits (for the IK).
    """

    lo: np.ndarray
    hi: np.ndarray
    lo_cmd: np.ndarray
    hi_cmd: np.ndarray
    hi_physical: np.ndarray
    geo_ik: kin.Geometry

    @classmethod
    def of(cls, geo: kin.Geometry, margin_m: float, burst_m: float) -> Limits:
        """The limits of a robot.

        Parameters
        ----------
        geo : Geometry
            The robot, with its length_min and length_max.
        margin_m : float [m]
            Commanded lengths stay this far inside them (``limit_margin_m``).
        burst_m : float [m]
            The burst length (``actuator.burst_length_mm``).
        """
        lo, hi = geo.flat_limits()
        # IK inside the limits less the margin (Geometry is frozen: a shrunk copy)
        geo_ik = replace(geo, length_min=geo.length_min + margin_m, length_max=geo.length_max - margin_m)
        lo_cmd, hi_cmd = geo_ik.flat_limits()
        return cls(lo, hi, lo_cmd, hi_cmd, np.maximum(hi, burst_m), geo_ik)


class Planner:
    """The IK and the bounded pulses of :class:`softtwin.control.ClosedLoop`, and what it
    learns within a move about the limits (the room it looks for, the actuators it pins,
    the pulses the bound held back).

    Parameters
    ----------
    geo : Geometry
    limits : Limits
    model : ActuatorModel
    mismatch : MismatchFilter
    gains : GainFilter
        The loop's own, read here.
    timing, noise, safety, reach : the loop's configuration groups
    """

    #: An actuator pinned where the safety bound held it back may still go this far [m].
    PIN_SLACK_M = 0.1e-3

    def __init__(
        self,
        geo: kin.Geometry,
        limits: Limits,
        model: ActuatorModel,
        mismatch: MismatchFilter,
        gains: GainFilter,
        timing: Timing,
        noise: Noise,
        safety: Safety,
        reach: Reach,
    ):
        self.geo, self.limits, self.model, self.mismatch, self.gains = geo, limits, model, mismatch, gains
        self.timing, self.noise, self.safety, self.reach = timing, noise, safety, reach
        # room inside the limits only for modules of 3 actuators: with more, lengths have a mode
        # no sensor sees (4 on a square: l0 + l2 - l1 - l3 leaves height and bend alone); a room
        # found along it is commanded, not observed, and the loop inflates it again and again
        self._room_ok = np.repeat(np.asarray(geo.counts) == 3, geo.counts)
        self.new_move()

    def new_move(self) -> None:
        """Forget what the last move learned about the limits."""
        N = self.geo.n_actuators
        self.room_m = self.reach.limit_room_m  # IK room inside the limits (grows when pulses are held back)
        # where the IK may put each actuator this move: pinned where the bound held it back
        self.pin_lo, self.pin_hi = np.full(N, -np.inf), np.full(N, np.inf)
        self.capped = np.zeros(N, bool)  # the bound held the last pulse of this actuator back
        self.capped_valve = np.zeros(N, int)  # ... a fill (1) or a vent (-1)

    @property
    def pinned(self) -> bool:
        """Some actuator is pinned where the safety bound held it back (this move)."""
        return bool(np.isfinite(self.pin_lo).any() or np.isfinite(self.pin_hi).any())

    def pin(self, l_hat: np.ndarray) -> None:
        """Pin the actuators the bound held back where they are, l_hat (N,) [m] (+- ``PIN_SLACK_M``).

        Parameters
        ----------
        l_hat : ndarray (N,) [m]
            The estimated lengths now.
        """
        held = self.capped & (self.capped_valve == Valve.INFLATE)
        self.pin_hi = np.where(held, l_hat + self.PIN_SLACK_M, self.pin_hi)
        held = self.capped & (self.capped_valve == Valve.VENT)
        self.pin_lo = np.where(held, l_hat - self.PIN_SLACK_M, self.pin_lo)

    # --- where to go ----------------------------------------------------------------------------
    def solve(self, target, platform, k: int, n_free: int, l_hat, accept_m: float) -> kin.IKResult:
        """IK from l_hat within what the actuators can reach soon, the quickest of a few nearby
        solutions.

        A vent only approaches an actuator's vent floor (:meth:`ActuatorModel.vent_floor`), ever
        more slowly: the IK looks for lengths ``floor_margin_m`` above it first, then 0.3 mm
        above it (never below: out of reach until the set fades). With redundancy (the tip of
        several modules) it starts from the current lengths (the nearest solution) and from
        them shifted up and down by 3 and 6 mm, and keeps the nearest solution unless another needs
        20 % less valve time (venting is slower than filling).

        Before all that it looks for lengths that keep room inside the limits: the safety
        bound (:meth:`durations`) holds every pulse ``limit_sigmas`` standard deviations short
        of a limit, so a solution at the limit ends 1-2 mm short of its target ("held back").
        The room is ``limit_room_m`` and doubles (up to ``limit_room_max_m``) each cycle the bound
        held a pulse back, tried from there down to 0.5 mm in 0.5 mm steps; with redundancy most
        targets have such a solution. One that keeps room may miss the target by 0.3 of the
        acceptance (0.45 mm of 1.5 mm); without one, the limits themselves. Actuators pinned
        where the bound held them (``pin_held``) stay there, unless that leaves no room inside
        the limits.

        Parameters
        ----------
        target : ndarray (3,) [m]
        platform : int or None
        k : int
            The platform's index (0-based; M: the tip).
        n_free : int
            Actuators that move it (those of modules 1..k+1).
        l_hat : ndarray (N,) [m]
            The lengths now.
        accept_m : float [m]
            The move's acceptance, tolerance - margin.
        """
        lim = self.limits
        start = np.clip(l_hat, lim.lo_cmd, lim.hi_cmd)
        accept = 0.1 * accept_m
        # with room inside the limits a solution may miss by a little more: 0.45 mm of a
        # 1.5 mm acceptance, where the one at the limit would stop 1-2 mm short (held back)
        accept_room = 0.3 * accept_m
        floor = self.model.vent_floor()
        best = None
        # rooms from the one grown so far down in 0.5 mm steps (below the base room too: 1 mm
        # of room still ends closer than none), then none
        roomy = self._room_ok & (np.arange(self.geo.n_actuators) < n_free)
        n = int(round(self.room_m / 0.5e-3))
        rooms = [self.room_m - i * 0.5e-3 for i in range(n)] if self.reach.limit_room_m > 0 and roomy.any() else []
        stages = [(r, m) for r in rooms + [0.0] for m in (self.reach.floor_margin_m, 0.3e-3)]
        for room, margin in stages:
            edge = np.where(roomy, room, 0.0)
            lo_b, hi_b = lim.lo_cmd + edge, lim.hi_cmd - edge
            if self.pinned:  # where the bound held them back; a pin outside the box yields to it
                lo_p, hi_p = np.maximum(lo_b, self.pin_lo), np.minimum(hi_b, self.pin_hi)
                ok = lo_p <= hi_p
                lo_b, hi_b = np.where(ok, lo_p, lo_b), np.where(ok, hi_p, hi_b)
            lo = np.maximum(lo_b, np.minimum(floor + margin, start))
            if np.any(lo > hi_b):
                continue
            geo = (
                boxed(self.geo, lo, hi_b)
                if (room > 0 or np.any(lo > lim.lo_cmd + 1e-9) or np.any(hi_b < lim.hi_cmd - 1e-9))
                else lim.geo_ik
            )
            s0 = np.clip(start, lo, hi_b)
            ik = solve_target(geo, target, platform, s0)
            if ik.residual <= (accept_room if room > 0 else accept):
                if n_free > 3:  # redundant: try nearby alternatives
                    cost = self.time_cost(ik.lengths, l_hat, n_free)
                    for shift in (3e-3, -3e-3, 6e-3, -6e-3):
                        alt = kin.inverse_kinematics(geo, target, k, np.clip(start + shift, lo, hi_b))
                        if alt.residual <= max(accept, ik.residual):
                            c = self.time_cost(alt.lengths, l_hat, n_free)
                            if c < 0.8 * cost:
                                ik, cost = alt, c
                return ik
            best = ik if best is None or ik.residual < best.residual else best
        if best is None:  # pins and floors left no box: the limits alone
            best = solve_target(lim.geo_ik, target, platform, start)
        return best

    def time_cost(self, goal, l_hat, n_free: int) -> float:
        """Longest valve time to go from l_hat to ``goal`` (+ 5 % of the total) [s].

        Parameters
        ----------
        goal : ndarray (N,) [m]
            The lengths to go to.
        l_hat : ndarray (N,) [m]
            The lengths now.
        n_free : int
            Only the first ``n_free`` actuators count.
        """
        T = self.model.opening_times(np.where(np.arange(len(goal)) < n_free, goal - l_hat, 0.0))
        return float(np.max(T) + 0.05 * np.sum(T))

    # --- how long to open -----------------------------------------------------------------------
    def pulses(self, lengths, n_free: int) -> tuple[np.ndarray, np.ndarray]:
        """Valve (N,) int and opening time (N,) [s] per actuator that bring l_hat to ``lengths``
        (N,) [m] (clipped to the commanded limits) ``aim_horizon_s`` after each pulse's end,
        bounded (:meth:`durations`); only the first ``n_free`` actuators move, changes below
        ``deadband_m`` are not commanded. Not yet within the fill budget, nor rounded.

        Parameters
        ----------
        lengths : ndarray (N,) [m]
            The lengths to go to (the IK solution).
        n_free : int
            Actuators that may move (those of modules 1..k+1).
        """
        model, lim = self.model, self.limits
        goal = np.clip(lengths, lim.lo_cmd, lim.hi_cmd)
        N = self.geo.n_actuators
        free = np.arange(N) < n_free
        H = self.timing.aim_horizon_s
        base = model.simulate(np.zeros(N, int), np.zeros(N), H)  # the course without a pulse (creep)
        want = goal - (base["free_aim"] + self.mismatch.x)  # true change wanted at the aim time
        dead = self.reach.deadband_m
        valve = np.where(want > dead, int(Valve.INFLATE), np.where(want < -dead, int(Valve.VENT), 0))
        valve = np.where(free, valve, 0)
        T = self.durations(valve, goal, self.gains.of(valve), H)
        self.capped_valve = np.where(self.capped, valve, 0)
        if self.capped.any():  # the bound held a pulse back: look for lengths farther inside next cycle
            self.room_m = min(2.0 * self.room_m, self.reach.limit_room_max_m)
        return valve, T

    def durations(self, valve: np.ndarray, goal: np.ndarray, g: np.ndarray, H: float) -> np.ndarray:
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
        ``bias_allow_m`` past a limit. A pulse that would cross is shortened (and marked
        :attr:`capped`); the settled length is kept inside the limits too.

        Parameters
        ----------
        valve : ndarray (N,) int
            ``Valve.INFLATE`` (1), ``Valve.VENT`` (-1) or 0 per actuator.
        goal : ndarray (N,) [m]
            The lengths to reach at the aim time.
        g : ndarray (N,)
            The learned response gain of each actuator for its valve (:meth:`GainFilter.of`).
        H : float [s]
            The aim time after each pulse's end (``aim_horizon_s``).
        """
        model, lim, noise = self.model, self.limits, self.noise
        b = self.mismatch.x
        known = self.gains.known_for(valve)
        sg = np.where(known, max(noise.gain_sigma, noise.limit_gain_sigma), noise.gain_sigma_unknown)
        var = self.mismatch.var
        P = np.where(np.isfinite(var), var, noise.obs_sigma_m**2)
        fill, vent = valve == Valve.INFLATE, valve == Valve.VENT
        allow = self.safety.bias_allow_m
        k = self.safety.limit_sigmas
        # the bound takes a learned gain below 1 as 1: a gain learned from a few noisy windows
        # can be 25 % low (0.88 for a true 1.10 on a perturbed twin), and a pulse near the limit
        # must not trust it; the aim does (accuracy)
        gb = np.maximum(g, 1.0)
        factor = gb * (1.0 + 2.0 * sg)  # to turn an excess into a smaller goal
        rest = model.rest
        g_model = self.gains.fill_gain()
        goal = np.asarray(goal, float)
        self.capped = np.zeros(model.n, bool)

        def solve(target):
            base = model.simulate(np.zeros(model.n, int), np.zeros(model.n), H)
            effect = (target - b - base["free_aim"]) / g  # model change wanted
            v = np.where(np.sign(effect) == np.sign(valve), valve, 0)
            return model.durations_for(v, effect, H, self.timing.max_total_s)

        def excess(sim):
            up = np.maximum(sim["end"], sim["inf"]) - sim["free_end"]  # extremum of a fill
            down = np.minimum(sim["end"], sim["inf"]) - sim["free_end"]  # of a vent
            # k sigma of the estimate, two of the gain (sigma_g is a spread, not a normal error)
            # the model's: its elongation scaled by the measured fill gain (a weaker actuator
            # than the table: the commands alone take it less far; a constant sensor offset
            # does not change the gain, which is learned from changes)
            model_top = rest + g_model * (sim["free_end"] + up - rest)
            top = np.maximum(
                sim["free_end"] + b + gb * up + np.sqrt(k * k * P + (2.0 * sg * gb * up) ** 2), model_top - allow
            )
            bottom = np.minimum(
                sim["free_end"] + b + gb * down - np.sqrt(k * k * P + (2.0 * sg * gb * down) ** 2),
                sim["free_end"] + down + allow,
            )
            return np.where(fill, top - lim.hi, np.where(vent, lim.lo - bottom, -1.0))  # > 0: crosses

        target = goal.copy()
        T, sim = solve(target)
        # settled inside the limits (creep after the aim time), for fills near length_min / vents near max
        settled = b + sim["inf"]
        shift = np.where(
            fill & (settled < lim.lo_cmd),
            lim.lo_cmd - settled,
            np.where(vent & (settled > lim.hi_cmd), lim.hi_cmd - settled, 0.0),
        )
        if np.any(shift != 0):
            target = target + shift
            T, sim = solve(target)
        for _ in range(4):
            ex = excess(sim)
            bad = ex > 1e-7
            if not bad.any():
                return T
            # lower the goal of the crossing pulses by what crosses, seen through the factor
            self.capped |= bad
            target = np.where(bad, target - np.sign(valve) * (ex + 2e-5) / factor, target)
            T, sim = solve(target)
        bad = excess(sim) > 1e-7
        if not bad.any():
            return T
        self.capped |= bad
        # still crossing (the effect is far from linear near saturation or the vent floor):
        # shorten those pulses by bisection on their duration
        lo_T, hi_T = np.zeros_like(T), T.copy()
        for _ in range(12):
            mid = np.where(bad, 0.5 * (lo_T + hi_T), T)
            crosses = excess(model.simulate(valve, mid, H)) > 1e-7
            hi_T = np.where(bad & crosses, mid, hi_T)
            lo_T = np.where(bad & ~crosses, mid, lo_T)
        return np.where(bad, lo_T, T)
