"""What every loop shares: the move's state machine around one cycle, the observation windows,
the model of the commands, the sensor checks, and sending (and chaining) the pulses.

A loop (:class:`softtwin.control.ClosedLoop`, :class:`softtwin.control.PIDLoop`) adds how a
window is fused (``_fuse``) and what a cycle commands (``_plan``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import replace
from typing import Protocol

import numpy as np

from softtwin.control.actuators import ActuatorModel, FillBudget
from softtwin.control.checks import SensorChecks
from softtwin.control.config import LoopConfig
from softtwin.control.mismatch import MismatchFilter, observation_covariance
from softtwin.control.outcome import Mode, MoveStatus, Phase, StartResult
from softtwin.control.planner import Limits, solve_target
from softtwin.model import kinematics as kin
from softtwin.model.actuator import ActuatorParams, Valve
from softtwin.model.robot import Robot

__all__ = ["Device", "Window", "LoopBase"]


class Device(Protocol):
    """What the loop needs of a device: :class:`softtwin.serial.link.SerialLink`, the twin's
    ``VirtualDevice``, or a test double. Results have ``ok`` (bool) and ``reason`` (str)."""

    def inflate(self, module: int, actuator: int, duration_s: float):
        """Open an actuator's inflation valve (the firmware's ``INF``).

        Parameters
        ----------
        module : int
            The module, 1-based.
        actuator : int
            The actuator within the module, 0-based.
        duration_s : float [s]
            How long the valve stays open (a newer command replaces it).
        """
        ...

    def vent(self, module: int, actuator: int, duration_s: float):
        """Open an actuator's vent valve (the firmware's ``VNT``).

        Parameters
        ----------
        module : int
            The module, 1-based.
        actuator : int
            The actuator within the module, 0-based.
        duration_s : float [s]
            How long the valve stays open (a newer command replaces it).
        """
        ...

    def close_all(self): ...


class Window:
    """Time-weighted mean of residuals r (N,) [m]: each sample weighs the time since the one
    before it (the first 1 ms).

    Parameters
    ----------
    n : int
    t0 : float [s], optional
        Where the window starts (default: its first sample).
    """

    def __init__(self, n: int, t0: float = math.nan):
        self.t0 = float(t0)
        self.sum = np.zeros(n)
        self.w = 0.0
        self.n = 0
        self.last = math.nan

    def add(self, r: np.ndarray, t_s: float) -> bool:
        """Add the residual at ``t_s`` [s] (none at or before the last one's time); True if added.

        Parameters
        ----------
        r : ndarray (N,) [m]
            The residual l_obs - L_model.
        t_s : float [s]
            When it was observed.
        """
        if self.n == 0:
            w = 1e-3
            if math.isnan(self.t0):
                self.t0 = float(t_s)
        else:
            w = t_s - self.last
            if not w > 0:
                return False
        self.sum += r * w
        self.w += w
        self.n += 1
        self.last = t_s
        return True

    def mean(self) -> np.ndarray:
        return self.sum / self.w


class LoopBase:
    """A loop's state machine (abstract: :class:`softtwin.control.ClosedLoop`).

    :meth:`start` a move, :meth:`update` at any rate (between moves too: at rest it keeps
    observing), :meth:`stop`. A cycle: valves open (:attr:`Phase.PULSE`, chained where longer
    than the firmware's pulse), closed (:attr:`Phase.SETTLE`: ``lag_s``, then a window of
    ``window_s``), ``_fuse`` the window's mean residual r = l_obs - L_model, ``_plan`` the next
    pulses or end the move. Subclasses finish their ``__init__`` with ``self._reset_move()``.

    Parameters
    ----------
    robot : Robot
    device : Device
        Gets ``inflate``/``vent``/``close_all`` calls (modules 1-based, actuators 0-based).
    config : LoopConfig
    params : ActuatorParams or sequence (N,), optional
        The actuator model (default the robot's ``[actuator]`` table for every actuator).
    clock : callable () -> float [s], or object with ``now()``, optional
        Stamps the commands when they are sent (each command waits for its ACK on a link), on
        the same time base as ``now_s`` (``time.monotonic`` for a real link, the
        ``VirtualClock`` for the twin); default the ``now_s`` of the call.
    """

    #: A chained pulse is sent this long before the running one ends [s].
    CHAIN_LEAD_S = 0.05

    # the move's state (set by _reset_move and start): None between moves / while running
    target: np.ndarray | None  # (3,) [m]
    platform: int | None
    t_end: float | None  # when the move ended [s]
    suspect: tuple | None

    def __init__(
        self,
        robot: Robot,
        device: Device,
        config: LoopConfig,
        params: ActuatorParams | Sequence[ActuatorParams] | None = None,
        clock=None,
    ):
        self.robot = robot
        self.device = device
        self.clock = clock
        self.config = config
        self.geo = kin.Geometry.of(robot)
        N = self.geo.n_actuators
        if params is None:
            params = ActuatorParams.from_table(robot.table("actuator"))
        if isinstance(params, ActuatorParams):
            params = [params] * N
        self.params = list(params)
        if len(self.params) != N:
            raise ValueError(f"params: {len(self.params)} ActuatorParams for {N} actuators")
        safety, noise = config.safety, config.noise
        self.model = ActuatorModel(self.params)
        self.budget = FillBudget(N, safety.fill_max_s)
        burst = float(robot.table("actuator").get("burst_length_mm", 90.0)) * 1e-3
        self.limits = Limits.of(self.geo, safety.limit_margin_m, burst)
        self.checks = SensorChecks(
            self.geo,
            self.model,
            self.limits.lo,
            self.limits.hi_physical,
            implausible_m=safety.implausible_m,
            jump_max_m=safety.jump_max_m,
            frozen_bend_m=safety.frozen_bend_m,
        )
        self.mismatch = MismatchFilter(N)
        self._obs_R = observation_covariance(self.geo, noise.obs_sigma_m, noise.obs_diff_sigma_m)
        self._chain: dict[int, list] = {}  # actuator -> [valve, planned end, next send, segment end] of a long opening
        self._idle_reset()
        self.mode = Mode.IDLE
        self.phase = Phase.IDLE
        self.now = math.nan

    # --- the goal, set per move by a front end (the server) -------------------------------------
    @property
    def goal(self):
        """:class:`softtwin.control.config.Goal`."""
        return self.config.goal

    def _adjust_goal(self, **changes) -> None:
        self.config = replace(self.config, goal=self.config.goal.adjusted(**changes))

    tolerance_m = property(
        lambda self: self.config.goal.tolerance_m, lambda self, v: self._adjust_goal(tolerance_m=v), doc="[m]"
    )
    margin_m = property(
        lambda self: self.config.goal.margin_m, lambda self, v: self._adjust_goal(margin_m=v), doc="[m]"
    )
    timeout_s = property(
        lambda self: self.config.goal.timeout_s, lambda self, v: self._adjust_goal(timeout_s=v), doc="[s]"
    )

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
        estimate : softtwin.estimation.observers.Estimate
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
        if platform is not None and (
            isinstance(platform, bool) or not isinstance(platform, (int, np.integer)) or not 1 <= platform <= M
        ):
            return StartResult(False, f"platform {platform!r} outside 1..{M} (None = the tip)")
        target = np.asarray(target_m, float).reshape(-1)
        if target.size != 3 or not np.all(np.isfinite(target)):
            return StartResult(False, f"target must be 3 finite coordinates [m], got {np.asarray(target_m).tolist()}")
        why = self.checks.invalid(estimate)
        if why:
            return StartResult(False, why)
        if self._active:
            self.stop("replaced by a new move")
        self.now = float(now_s)
        self._sync_model(now_s, np.asarray(estimate.pose.lengths, float))
        ik = self._solve(target, platform, self.estimated_lengths, full=True)
        if ik.residual > self.goal.accept_m:
            p = ik.position * 1e3
            return StartResult(
                False,
                f"unreachable: the closest reachable point is ({p[0]:.1f}, {p[1]:.1f}, {p[2]:.1f}) mm, "
                f"{ik.residual * 1e3:.1f} mm from the target",
                ik,
            )
        self._reset_move()
        self.mode = Mode.MOVING
        self.target = target
        self.platform = platform
        self.k = M if platform is None else int(platform) - 1
        self.n_free = self.geo.offsets[min(self.k + 1, M)]
        self.t0 = float(now_s)
        self._idle_reset()
        lag = self.config.timing.lag_s
        t_obs = self.mismatch.t
        observed = math.isfinite(t_obs) and t_obs >= self.model.busy_until() + lag - 1e-9
        if observed and self._still(now_s):
            self._plan(now_s)  # observed since the last motion: plan now (the model carries the creep)
        else:
            self._begin_settle(max(now_s, self.model.busy_until() + lag))
        return StartResult(True, "" if ik.success else f"within tolerance of the workspace: {ik.reason}", ik)

    def update(self, now_s: float, estimate) -> MoveStatus:
        """Advance the loop: observe, and send the commands that are due.

        Call it at any rate (a few times per TOF period at least), also between moves: at rest it
        keeps observing, so that the next move can be planned at once.

        Parameters
        ----------
        now_s : float [s]
        estimate : softtwin.estimation.observers.Estimate

        Returns
        -------
        MoveStatus
        """
        self.now = float(now_s)
        why = self.checks.invalid(estimate)
        if why:
            self._idle_reset()
            if self._active:
                self._finish(Mode.FAILED, why, close=True)
            return self.status()
        l_obs = np.asarray(estimate.pose.lengths, float)
        if not self.model.initialised:
            self._sync_model(now_s, l_obs)
        self.model.advance_to(now_s)
        r = l_obs - self.model.lengths()
        fault = self.checks.frozen_imu(estimate, self._active)
        if fault:
            self.suspect = fault.suspect
            if self._active:
                self._finish(Mode.FAILED, fault.reason, close=True)
            return self.status()
        if not self._active:
            self._idle_observe(now_s, r)
            return self.status()
        timing = self.config.timing
        if self.phase is Phase.PULSE and self._chain:
            self._continue_chains(now_s)
        if self.phase is Phase.PULSE and not self._chain and now_s >= self.model.busy_until():
            self._begin_settle(self.model.busy_until() + timing.lag_s)
        if self.phase is Phase.SETTLE and now_s >= self._window.t0:
            win = self._window
            win.add(r, now_s)
            if now_s - win.t0 >= timing.window_s - 1e-9 and win.n >= 2:
                if self._fuse(win.mean(), now_s - win.t0, now_s):
                    self._plan(now_s)
        if self.mode == Mode.MOVING and now_s - self.t0 > self.timeout_s:
            self._finish(
                Mode.TIMEOUT, f"not within {self.tolerance_m * 1e3:.1f} mm after {self.timeout_s:.1f} s", close=True
            )
        return self.status()

    def stop(self, reason: str = "stopped") -> MoveStatus:
        """Stop now: every valve closed (``device.close_all()``), mode "stopped".

        Parameters
        ----------
        reason : str
            The stopped move's ``reason``.
        """
        if self._active:
            self._finish(Mode.STOPPED, reason, close=True)
        else:
            self._close()
        return self.status()

    def status(self) -> MoveStatus:
        """The current :class:`MoveStatus`."""
        if math.isfinite(self.t0):
            elapsed = (self.t_end if self.t_end is not None else self.now) - self.t0
        else:
            elapsed = 0.0
        return MoveStatus(
            self.mode, self.error_m, self.n_pulses, max(0.0, elapsed), self.reason, self.iterations, self.suspect
        )

    # --- the estimate ---------------------------------------------------------------------------
    @property
    def estimated_lengths(self) -> np.ndarray:
        """The loop's corrected actuator lengths now, l_hat = L_model + b, (N,) [m]."""
        return self.model.lengths() + self.mismatch.x

    # the mismatch filter's state under the loop's names (b, P; tests and tools read and set them)
    bias = property(
        lambda self: self.mismatch.x,
        lambda self, v: setattr(self.mismatch, "x", v),
        doc="The mismatch b = l - L_model, (N,) [m].",
    )
    bias_cov = property(
        lambda self: self.mismatch.P,
        lambda self, v: setattr(self.mismatch, "P", v),
        doc="Its covariance P, (N, N) [m^2].",
    )
    bias_t = property(
        lambda self: self.mismatch.t,
        lambda self, v: setattr(self.mismatch, "t", v),
        doc="When it was last updated [s].",
    )
    _bias_unknown = property(lambda self: self.mismatch.unknown)

    @property
    def bias_var(self) -> np.ndarray:
        """Variance of each actuator's mismatch, diag(P), (N,) [m^2]; inf if never observed."""
        return self.mismatch.var

    lo = property(lambda self: self.limits.lo, doc="length_min per actuator (N,) [m].")
    hi = property(lambda self: self.limits.hi, doc="length_max per actuator (N,) [m].")
    lo_cmd = property(lambda self: self.limits.lo_cmd, doc="The lowest commanded length (N,) [m].")
    hi_cmd = property(lambda self: self.limits.hi_cmd, doc="The highest commanded length (N,) [m].")

    def _error(self, lengths: np.ndarray) -> float:
        """Distance [m] of the platform at ``lengths`` (N,) [m] to the target."""
        pos = kin.fk_lengths(self.geo, lengths).platform(self.k)
        return float(np.linalg.norm(pos - self.target))

    def _solve(self, target, platform, l_hat, full: bool = True) -> kin.IKResult:
        """IK of the target from l_hat: the nearest solution within the commanded limits."""
        return solve_target(self.limits.geo_ik, target, platform, np.clip(l_hat, self.lo_cmd, self.hi_cmd))

    # --- internals: observation ------------------------------------------------------------------
    @property
    def _active(self) -> bool:
        return self.mode == Mode.MOVING or (self.mode == Mode.REACHED and self.goal.hold)

    def _reset_move(self) -> None:
        self.phase = Phase.IDLE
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

    def _idle_reset(self) -> None:
        self._idle = Window(self.geo.n_actuators)

    def _idle_observe(self, now_s: float, r: np.ndarray) -> None:
        """Between moves: fuse a window of residuals every ``window_s`` while nothing moves."""
        if not self._still(now_s):
            self._idle_reset()
            return
        win = self._idle
        if not win.add(r, now_s) or win.n == 1:
            return
        if now_s - win.t0 >= self.config.timing.window_s:
            self._fuse(win.mean(), now_s - win.t0, now_s)
            self._idle_reset()

    def _begin_settle(self, window_t0: float) -> None:
        self.phase = Phase.SETTLE
        self._window = Window(self.geo.n_actuators, window_t0)

    def _still(self, now_s: float) -> bool:
        """No valve has acted for ``lag_s``."""
        return now_s >= self.model.busy_until() + self.config.timing.lag_s

    def _stamp(self, now_s: float) -> float:
        """The time to record a command at: the clock's now (it may have moved during earlier
        commands of the same cycle), or ``now_s``."""
        if self.clock is None:
            return float(now_s)
        return float(self.clock() if callable(self.clock) else self.clock.now())

    def _anchor(self, now_s: float, l_obs: np.ndarray, mask: np.ndarray) -> None:
        """Start the model of actuators ``mask`` from one observation: vented when it reads
        below rest + ``rest_band_m`` (where every actuator starts after a boot), settled otherwise;
        the mismatch from the residual left."""
        lengths = np.where(l_obs < self.model.rest + self.config.noise.rest_band_m, self.model.rest, l_obs)
        self.model.reset(now_s, lengths, mask)
        self.mismatch.start(mask, l_obs - self.model.lengths(), self._obs_R)
        self._idle_reset()

    def _sync_model(self, now_s: float, l_obs: np.ndarray) -> None:
        """Bring the model to now; start it (or the actuators it has lost) from the observation."""
        if not self.model.initialised:
            self._anchor(now_s, l_obs, np.ones(self.geo.n_actuators, bool))
            return
        self.model.advance_to(now_s)
        r = l_obs - (self.model.lengths() + self.mismatch.x)
        lost = np.abs(r) > self.config.safety.jump_max_m + 3.0 * self.config.noise.obs_sigma_m  # moved by someone else
        if lost.any() and self._still(now_s):
            self._anchor(now_s, l_obs, lost)

    def _fuse(self, residual: np.ndarray, duration_s: float, now_s: float) -> bool:
        """Fuse a window's mean residual (N,) [m] over ``duration_s``; False: a sensor fault ended it."""
        raise NotImplementedError

    def _plan(self, now_s: float) -> None:
        """One cycle after a window: end the move, or send the next pulses."""
        raise NotImplementedError

    # --- internals: commands ---------------------------------------------------------------------
    def _send(self, j: int, valve: int, T: float, now_s: float):
        module, act = int(self.checks.module_of[j]) + 1, int(self.checks.index_in_module[j])
        t_cmd = self._stamp(now_s)
        res = self.device.inflate(module, act, T) if valve == Valve.INFLATE else self.device.vent(module, act, T)
        if getattr(res, "ok", False):
            self.model.command(j, valve, t_cmd, T)
            self.budget.add(j, valve, T)
            self.n_pulses += 1
        return res

    def _open(self, j: int, valve: int, T: float, now_s: float):
        """Open a valve for T [s]: beyond ``pulse_max_s``, a chain of pulses (:meth:`_continue_chains`)."""
        t_sent = self._stamp(now_s)
        seg = min(T, self.config.timing.pulse_max_s)
        res = self._send(j, valve, seg, now_s)
        if getattr(res, "ok", False) and T > seg + 1e-9:
            # a long opening: continue it shortly before this pulse ends
            self._chain[j] = [valve, t_sent + T, t_sent + seg - self.CHAIN_LEAD_S, t_sent + seg]
        return res

    def _continue_chains(self, now_s: float) -> None:
        """Send the next pulse of each long opening that is due (it replaces the running one)."""
        timing, margin = self.config.timing, self.config.safety.fill_margin_s
        for j, (valve, end, due, seg_end) in list(self._chain.items()):
            if now_s < due:
                continue
            t_sent = self._stamp(now_s)
            remaining = np.floor((end - t_sent) * 1000.0 + 1e-6) / 1000.0
            seg = min(remaining, timing.pulse_max_s)
            unrun = max(0.0, seg_end - t_sent)  # the running pulse is cut short by the new one
            if remaining < timing.min_pulse_s or (
                valve == Valve.INFLATE and seg - unrun > self.budget.room_s()[j] - margin
            ):
                del self._chain[j]  # done (or the fill budget ends it: the running pulse finishes)
                continue
            res = self._send(j, valve, seg, now_s)
            if not getattr(res, "ok", False):
                self._finish(
                    Mode.FAILED,
                    f"device refused a chained pulse on actuator {self.checks.name(j)}: "
                    f"{getattr(res, 'reason', '') or 'refused'}",
                    close=True,
                )
                return
            self.budget.add(j, valve, -unrun)
            if remaining > seg + 1e-9:
                self._chain[j] = [valve, end, t_sent + seg - self.CHAIN_LEAD_S, t_sent + seg]
            else:
                del self._chain[j]

    def _close(self) -> None:
        try:
            self.device.close_all()
        finally:
            if self.model.initialised and math.isfinite(self.now):
                self.model.close_all(self._stamp(self.now))

    def _finish(self, mode: Mode, reason: str, close: bool) -> None:
        self._chain = {}
        if close:
            self._close()
        self.mode = mode
        self.reason = reason
        self.t_end = self.now
        if mode != Mode.REACHED:
            self.phase = Phase.IDLE
