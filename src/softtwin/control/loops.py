"""The loops: :class:`ClosedLoop` (model-based, the package docstring and docs/control.md) and
:class:`PIDLoop` (the paper's PID, for comparison), with the same interface (:class:`LoopBase`)."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from softtwin.control.base import Device, LoopBase
from softtwin.control.config import LoopConfig
from softtwin.control.mismatch import GainFilter
from softtwin.control.outcome import Mode, Phase
from softtwin.control.planner import Planner, solve_target
from softtwin.model import kinematics as kin
from softtwin.model.actuator import ActuatorParams, Valve
from softtwin.model.robot import Robot
from softtwin.serial.protocol import VENT_RATIO

__all__ = ["ClosedLoop", "PIDLoop"]


class ClosedLoop(LoopBase):
    """Model-based closed loop to a platform position (see :mod:`softtwin.control`).

    Parameters
    ----------
    robot : Robot
    device : Device
        Gets ``inflate``/``vent``/``close_all`` calls (modules 1-based, actuators 0-based).
    params : ActuatorParams or sequence (N,), optional
        The actuator model (default the robot's ``[actuator]`` table for every actuator).
    clock : callable () -> float [s], or object with ``now()``, optional
        Stamps the commands when they are sent, on the time base of ``now_s`` (see
        :class:`LoopBase`).
    **tunables
        The fields of :mod:`softtwin.control.config` by name (``tolerance_m=3e-3``,
        ``lag_s=0.35``, ...): :class:`Goal` (tolerance, margin, time-out, iteration cap,
        confidence, hold), :class:`Timing`, :class:`Noise`, :class:`Safety`, :class:`Reach`.
        An unknown name is a TypeError, a value that makes no sense a ValueError.

    Attributes
    ----------
    config : LoopConfig
    model : ActuatorModel
    budget : FillBudget
    mismatch : MismatchFilter
        b (``bias``), P (``bias_cov``).
    gains : GainFilter
        g (``gain``), its variance (``gain_var``), ``gain_known``; kept across moves.
    planner : Planner
    """

    #: Process noise of a learned gain per update.
    GAIN_Q = GainFilter.Q
    PIN_SLACK_M = Planner.PIN_SLACK_M

    def __init__(
        self,
        robot: Robot,
        device: Device,
        *,
        params: ActuatorParams | Sequence[ActuatorParams] | None = None,
        clock=None,
        **tunables,
    ):
        super().__init__(robot, device, LoopConfig.from_keywords(type(self).__name__, **tunables), params, clock)
        N = self.geo.n_actuators
        cfg = self.config
        self.gains = GainFilter(N, cfg.noise.gain_sigma_unknown)  # learned per actuator, kept across moves
        self.planner = Planner(
            self.geo, self.limits, self.model, self.mismatch, self.gains, cfg.timing, cfg.noise, cfg.safety, cfg.reach
        )
        self._pending_change = np.zeros(N)  # model change commanded since the last observation [m]
        self._pending_valve = np.zeros(N, int)
        self._reset_move()

    gain = property(lambda self: self.gains.g, doc="Response gain g, fills [0] and vents [1], (2, N).")
    gain_var = property(lambda self: self.gains.V, doc="Its variance, (2, N).")
    gain_known = property(lambda self: self.gains.known, doc="Measured at least once, (2, N) bool.")
    limit_sigmas = property(lambda self: self.config.safety.limit_sigmas)
    _pinned = property(lambda self: self.planner.pinned)
    _capped = property(lambda self: self.planner.capped)

    def _reset_move(self) -> None:
        super()._reset_move()
        self._errors: list[float] = []
        self._extra_windows = 0  # windows looked again before declaring reached
        self._held_windows = 0  # windows waited while the safety bound held every pulse back
        self.planner.new_move()

    def _solve(self, target, platform, l_hat, full: bool = False) -> kin.IKResult:
        """IK from l_hat (:meth:`Planner.solve`); ``full``: the whole length range, nearest
        solution only (the workspace of the description, for :meth:`start`)."""
        if full:
            return super()._solve(target, platform, l_hat)
        return self.planner.solve(target, platform, self.k, self.n_free, l_hat, self.goal.accept_m)

    def _position_sigma(self, lengths: np.ndarray) -> float:
        """Standard deviation [m] of the platform position that the mismatch covariance P implies:
        sigma^2 = trace(J^T P J) (J = dp/dl, (N, 3)); an actuator never observed counts 1 m."""
        N = self.geo.n_actuators
        eps = 1e-6
        batch = lengths[None, :] + np.vstack([np.zeros(N), eps * np.eye(N)])
        pos = kin.fk_lengths(self.geo, batch).platform(self.k)
        J = (pos[1:] - pos[0]) / eps  # (N, 3)
        P = self.mismatch.prior()
        return math.sqrt(max(0.0, float(np.trace(J.T @ P @ J))))

    # --- feedback --------------------------------------------------------------------------------
    def _fuse(self, residual: np.ndarray, duration_s: float, now_s: float) -> bool:
        """Fuse one window's mean residual z into the mismatch filter, and learn the gains.

        R is :func:`observation_covariance` scaled by 0.4 s / duration: it knows that the TOF's
        noise is common to a module's actuators and that their differences (the module's bend,
        from the IMUs) are observed all but exactly, so one window corrects how the actuators of
        a module differ almost fully, where a filter per actuator took about half of it. Stops
        the move on a sensor fault (a residual the commanded pulses cannot explain) and returns
        False then.
        """
        m = self.mismatch
        y = residual - m.x  # innovation
        fault = self.checks.inconsistent(y, self._pending_change) if np.all(np.isfinite(m.var)) else None
        if fault:
            self.suspect = fault.suspect
            self._pending_change[:] = 0.0
            self._pending_valve[:] = 0
            if self._active:
                self._finish(Mode.FAILED, fault.reason, close=True)
            self.reason = fault.reason
            return False
        R = self._obs_R * (0.4 / max(duration_s, 0.05))
        for j in map(int, np.flatnonzero(self._pending_valve)):  # the response gain of each pulse's actuator
            d = self._pending_change[j]
            if abs(d) > 3e-3 and not m.unknown[j]:
                row = GainFilter.row(self._pending_valve[j])
                self.gains.update(row, j, y[j], d, m.P[j, j], R[j, j])
                self.gains.predict(row, j)
        self._pending_change[:] = 0.0
        self._pending_valve[:] = 0
        m.predict(now_s, self.config.noise.drift_sigma_m)
        m.update(residual, R, now_s)
        return True

    # --- one cycle -------------------------------------------------------------------------------
    def _plan(self, now_s: float) -> None:
        """One feed-forward/feedback cycle: decide reached, or send the correcting pulses."""
        l_hat = self.estimated_lengths
        self.error_m = self._error(l_hat)
        if self.mode == Mode.REACHED and self._holds(now_s):
            return
        if self._reached(now_s, l_hat):
            return
        goal = self.config.goal
        if self.iterations >= goal.max_iterations:
            self._finish(
                Mode.TIMEOUT,
                f"iteration cap ({goal.max_iterations}) reached at {self.error_m * 1e3:.1f} mm",
                close=True,
            )
            return
        lengths = self._target_lengths(l_hat)
        if lengths is None:
            return
        valve, T = self.planner.pulses(lengths, self.n_free)
        T, over = self._within_fill_budget(valve, T)
        send = (valve != 0) & (T >= self.config.timing.min_pulse_s)
        if not send.any():
            self._nothing_to_send(now_s, over)
            return
        self._send_pulses(now_s, np.where(send, valve, 0), np.where(send, T, 0.0))

    def _holds(self, now_s: float) -> bool:
        """Holding a reached move: within the tolerance, observe again (True); past it, a new
        correction starts (False)."""
        if self.error_m <= self.tolerance_m:
            self._begin_settle(now_s)
            return True
        self.mode, self.t_end, self.reason = Mode.MOVING, None, ""
        self.t0, self.iterations, self._errors = now_s, 0, []
        return False

    def _reached(self, now_s: float, l_hat: np.ndarray) -> bool:
        """Within the acceptance and surely within the tolerance: reached (True). Within the
        acceptance only: observe one more window (True). Not within it: False."""
        goal = self.config.goal
        if not self.error_m <= goal.accept_m:
            return False
        sigma = self._position_sigma(l_hat)
        if self.error_m + goal.confidence * sigma > goal.tolerance_m and self._extra_windows < goal.max_extra_windows:
            self._extra_windows += 1  # within the acceptance, but not surely within the tolerance: look again
            self._begin_settle(now_s)
            return True
        self._finish(Mode.REACHED, "", close=False)
        if goal.hold:
            self._begin_settle(now_s)
        return True

    def _target_lengths(self, l_hat: np.ndarray) -> np.ndarray | None:
        """The IK lengths (N,) [m] to go to, or None when the move has ended: not reachable now
        (the vent floors), or three cycles in a row gained less than 20 % (held back at a limit
        or a floor, or noise; first the actuators the bound holds are pinned, ``pin_held``)."""
        accept = self.goal.accept_m
        ik = self._solve(self.target, self.platform, l_hat)
        if ik.residual > accept:
            # the actuators cannot reach the target soon (vent floors): go to the closest point
            gap = float(np.linalg.norm(kin.fk_lengths(self.geo, l_hat).platform(self.k) - ik.position))
            if gap <= accept and not self._pinned:  # (pinned: closer is closer; it ends when it stops gaining)
                self._finish(
                    Mode.FAILED,
                    f"not reachable now: the closest point within the vent floors (the first-cycle set of "
                    f"stretched actuators) is {ik.residual * 1e3:.1f} mm from the target; reached that point",
                    close=True,
                )
                return None
        self._errors.append(self.error_m)
        stalled = len(self._errors) >= 4 and self._errors[-1] > 0.8 * self._errors[-4]
        if stalled and self.error_m > accept and self.config.reach.pin_held and self._capped.any() and not self._pinned:
            # held back by the safety bound at a limit: pin the actuators it holds where they
            # are and let the others make up for them (with redundancy they often can)
            self.planner.pin(l_hat)
            self._errors = [self.error_m]
            ik = self._solve(self.target, self.platform, l_hat)
            stalled = False
        if stalled:
            if self.error_m <= self.tolerance_m:
                self._finish(
                    Mode.REACHED,
                    f"within tolerance ({self.error_m * 1e3:.1f} mm); closer is held back "
                    "by the length limits or the vent floors",
                    close=False,
                )
            else:
                self._finish(
                    Mode.FAILED,
                    f"not converging: {self.error_m * 1e3:.1f} mm after {self.iterations} cycles",
                    close=True,
                )
            return None
        return ik.lengths

    def _within_fill_budget(self, valve: np.ndarray, T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Fills cut to the firmware's fill counter less ``fill_margin_s`` (never run into it),
        whole ms rounded down (towards safety): (T (N,) [s], the fills cut (N,) bool)."""
        room = self.budget.room_s() - self.config.safety.fill_margin_s
        over = (valve == Valve.INFLATE) & (T > room)
        T = np.where(over, np.maximum(room, 0.0), T)
        return np.floor(T * 1000.0 + 1e-6) / 1000.0, over

    def _nothing_to_send(self, now_s: float, over: np.ndarray) -> None:
        """No pulse above the valve's resolution: the fill limit, the bound's uncertainty (observe
        again), or nothing left to correct."""
        if over.any():
            j = int(np.flatnonzero(over)[0])
            if self.error_m <= self.tolerance_m and self._pinned:
                self._finish(
                    Mode.REACHED,
                    f"within tolerance ({self.error_m * 1e3:.1f} mm); closer is held back by "
                    "the length limits and the fill limit",
                    close=False,
                )
                return
            self._finish(
                Mode.FAILED,
                f"fill limit: actuator {self.checks.name(j)} has "
                f"{self.budget.fill_s[j]:.2f} s of cumulative inflation (firmware limit {self.budget.fill_max_s:.1f} "
                "s); "
                "vent it to recover",
                close=True,
            )
        elif self._capped.any() and self._held_windows < self.goal.max_extra_windows:
            self._held_windows += 1  # held back by the safety bound's uncertainty: observe again
            self._begin_settle(now_s)
        elif self.error_m <= self.tolerance_m:
            self._finish(Mode.REACHED, "within tolerance; no correction left above the valve resolution", close=False)
        else:
            self._finish(
                Mode.FAILED,
                f"no pulse within the limits can reduce the error ({self.error_m * 1e3:.1f} mm)",
                close=True,
            )

    def _send_pulses(self, now_s: float, valve: np.ndarray, T: np.ndarray) -> None:
        """Open the valves (N,) for T (N,) [s] and predict what that does to the mismatch."""
        self._extra_windows = self._held_windows = 0
        sim = self.model.simulate(valve, T, self.config.timing.aim_horizon_s)
        change = sim["aim"] - sim["free_aim"]  # model change of each pulse
        g = self.gains.of(valve)
        known = self.gains.known_for(valve)
        noise = self.config.noise
        self.iterations += 1
        self.phase = Phase.PULSE
        self._chain = {}
        for j in map(int, np.flatnonzero(valve)):
            res = self._open(j, int(valve[j]), float(T[j]), now_s)
            if not getattr(res, "ok", False):
                reason = getattr(res, "reason", "") or "refused"
                detail = getattr(res, "detail", "")
                self._finish(
                    Mode.FAILED,
                    f"device refused {'INF' if valve[j] > 0 else 'VNT'} on actuator {self.checks.name(j)}: "
                    f"{reason}{(' (' + detail + ')') if detail else ''}",
                    close=True,
                )
                return
            sg = noise.gain_sigma if known[j] else noise.gain_sigma_unknown
            self.mismatch.predict_pulse(j, change[j], g[j], sg)  # the pulse's effect, g times the model's
            self._pending_change[j] += change[j]
            self._pending_valve[j] = valve[j]


class PIDLoop(LoopBase):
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
    the same fill budget. Takes the tunables in :attr:`TUNABLES` (``margin_m`` 0 and no
    plausibility check, ``implausible_m`` 1 m, by default: the paper's loop had none).

    Parameters
    ----------
    robot : Robot
    device : Device
        Gets ``inflate``/``vent``/``close_all`` calls (modules 1-based, actuators 0-based).
    kp : float
        Proportional gain (on the length error [m], gives u [m]).
    ki : float
        Integral gain (on the sum of the errors over the cycles of a move).
    kd : float
        Derivative gain (on the change of the error since the last cycle).
    rate_in_m_s : float [m/s]
        The linear actuator's inflation rate (venting is ``VENT_RATIO`` times slower).
    max_iterations : int
        Cycles per move (the real robot's cap: 20).
    params : ActuatorParams or sequence (N,), optional
        The actuator model that tracks the commands (default the robot's ``[actuator]`` table).
    clock : callable () -> float [s], or object with ``now()``, optional
        Stamps the commands when they are sent (see :class:`LoopBase`).
    **tunables
        The fields of :mod:`softtwin.control.config` named in :attr:`TUNABLES`; another name is
        a TypeError.
    """

    #: The tunables the PID uses (a subset of :class:`ClosedLoop`'s).
    TUNABLES = frozenset(
        {
            "tolerance_m",
            "margin_m",
            "timeout_s",
            "max_iterations",  # Goal
            "pulse_max_s",
            "lag_s",
            "window_s",
            "min_pulse_s",  # Timing
            "obs_sigma_m",
            "obs_diff_sigma_m",
            "rest_band_m",  # Noise
            "fill_max_s",
            "fill_margin_s",
            "limit_margin_m",
            "implausible_m",
            "jump_max_m",
            "frozen_bend_m",  # Safety
            "deadband_m",  # Reach
        }
    )

    def __init__(
        self,
        robot: Robot,
        device: Device,
        *,
        kp: float = 1.0,
        ki: float = 0.2,
        kd: float = 0.0,
        rate_in_m_s: float = 15.5e-3,
        max_iterations: int = 20,
        params: ActuatorParams | Sequence[ActuatorParams] | None = None,
        clock=None,
        **tunables,
    ):
        tunables.setdefault("margin_m", 0.0)
        tunables.setdefault("implausible_m", 1.0)  # the paper's loop had no plausibility check
        config = LoopConfig.from_keywords(type(self).__name__, self.TUNABLES, max_iterations=max_iterations, **tunables)
        super().__init__(robot, device, config, params, clock)
        self.kp, self.ki, self.kd = kp, ki, kd
        self.rate_in = rate_in_m_s
        self.rate_out = rate_in_m_s / VENT_RATIO
        self._reset_move()

    def _reset_move(self) -> None:
        super()._reset_move()
        self._integral = np.zeros(self.geo.n_actuators)
        self._prev = None

    def _fuse(self, residual, duration_s, now_s) -> bool:
        """The PID uses the window's mean observation as it is (no model, no filter)."""
        m, N = self.mismatch, self.geo.n_actuators
        m.x = np.asarray(residual, float).copy()
        m.P = np.eye(N) * self.config.noise.obs_sigma_m**2
        m.unknown = np.zeros(N, bool)
        m.t = now_s
        return True

    def _plan(self, now_s: float) -> None:
        goal, timing = self.config.goal, self.config.timing
        l_obs = self.model.lengths() + self.mismatch.x
        self.error_m = self._error(l_obs)
        if self.error_m <= goal.accept_m:
            self._finish(Mode.REACHED, "", close=False)
            return
        if self.iterations >= goal.max_iterations:
            self._finish(
                Mode.TIMEOUT,
                f"iteration cap ({goal.max_iterations}) reached at {self.error_m * 1e3:.1f} mm",
                close=True,
            )
            return
        ik = solve_target(self.geo, self.target, self.platform, np.clip(l_obs, self.lo, self.hi))
        e = np.clip(ik.lengths, self.lo, self.hi) - l_obs
        e[self.n_free :] = 0.0
        self._integral += e
        d = np.zeros_like(e) if self._prev is None else e - self._prev
        self._prev = e
        u = self.kp * e + self.ki * self._integral + self.kd * d  # u = Kp e + Ki sum e + Kd de
        dead = self.config.reach.deadband_m
        valve = np.where(u > dead, int(Valve.INFLATE), np.where(u < -dead, int(Valve.VENT), 0))
        T = np.where(valve > 0, u / self.rate_in, -u / self.rate_out)  # linear actuator
        T = np.clip(np.where(valve != 0, T, 0.0), 0.0, timing.pulse_max_s)
        room = self.budget.room_s() - self.config.safety.fill_margin_s
        T = np.where(valve > 0, np.minimum(T, np.maximum(room, 0.0)), T)
        T = np.round(T, 3)
        send = (valve != 0) & (T >= timing.min_pulse_s)
        self.iterations += 1
        if not send.any():
            self._begin_settle(now_s)
            return
        for j in map(int, np.flatnonzero(send)):
            res = self._send(j, int(valve[j]), float(T[j]), now_s)
            if not getattr(res, "ok", False):
                self._finish(Mode.FAILED, f"device refused a pulse: {getattr(res, 'reason', '')}", close=True)
                return
        self.phase = Phase.PULSE
