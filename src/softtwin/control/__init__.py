"""Closed-loop positioning of a platform (the paper's State 3), model-based.

The paper runs a PID on the observed error until the platform is within 3 mm. On PETER that took
a median 13.6 s per move, and 21 % of the moves hit the 20-iteration cap: a linear gain on a
saturating, creeping, dead-timed pneumatic actuator needs many small corrections. Here the
actuator model does most of the work and the feedback removes what the model gets wrong.
One *cycle* (docs/control.md has the equations and the figures):

1. **Inverse kinematics** (constant curvature, :func:`softtwin.model.kinematics.inverse_kinematics`;
   :meth:`Planner.solve`) from the loop's current length estimate l_hat, so the solution is the
   nearest one, inside the length limits (less ``limit_margin_m``) and above each actuator's
   *vent floor* (the first-cycle set keeps a stretched actuator from venting back to rest). With
   redundancy (the tip of several modules) a few nearby solutions are compared and one that needs
   clearly less valve time is preferred (venting is 2.5 times slower than filling on PETER).
2. **Feed-forward** through the actuator model (:class:`ActuatorModel`: the plant of
   :mod:`softtwin.model.actuator`, the one the twin simulates, with the robot's ``[actuator]``
   table): per actuator the valve and the opening time T that bring the length,
   ``aim_horizon_s`` after the pulse ends (dead time and creep during and after the pulse
   included), to the IK length (:meth:`Planner.pulses`). First guess from the exponential inverse
   (:func:`softtwin.model.actuator.pulse_for_elongation`), refined on the plant. Openings longer
   than the firmware's ``pulse_max`` are chained.
3. **Settle**: wait ``lag_s`` after the valves close (the TOF filter catches up in 2-3 samples
   at 7 Hz), average the residual r = l_obs - L_model over ``window_s``.
4. **Feedback** (:mod:`softtwin.control.mismatch`): a Kalman filter on the model mismatch b of
   every actuator (an integral-like correction of everything the feed-forward gets wrong: rest
   length, stroke, creep), with the observation's noise as the sensors make it: common to a
   module's actuators (its TOF), all but none in how they differ (its bend, from the IMUs); the
   response gain g of each actuator learned from the innovations (a scalar Kalman filter per
   actuator and direction); l_hat = L_model + b. Reached when |FK(l_hat) - target| <=
   ``tolerance_m - margin_m`` and the estimate is sure enough (error + ``confidence`` sigma <=
   tolerance, else one more window); otherwise the next cycle, until the time-out or the
   iteration cap.

Safety, before every pulse:

- commanded lengths stay inside [length_min, length_max];
- every pulse is bounded twice (:meth:`Planner.durations`): its extremum (pulse end, or
  settled after creep) by the best estimate plus ``limit_sigmas`` (3) standard deviations of the
  estimate (mismatch variance) and two of the pulse's effect (gain uncertainty), and by the model
  alone (the commands, without the sensors' correction):
  a suspiciously low height never buys more inflation than the model predicts for the
  commanded lengths;
- observed lengths no actuator can have (a TOF reading 0 or its maximum) and residuals that jump
  by more than the commanded change can explain stop the move (``failed``), valves closed
  (:mod:`softtwin.control.checks`);
- an invalid estimate (a sensor marked invalid, no pose) closes every valve and stops the move;
- the firmware's cumulative-inflation counter (``fill_max``: +1 ms per ms of inflation, -1/3.5
  ms per ms of venting) is mirrored (:class:`FillBudget`, synced from ``STA``): a pulse that
  would pass ``fill_max_s - fill_margin_s`` is not sent; the move stops with the reason (vent
  to recover).

:class:`ClosedLoop` is a state machine the server calls from its loop (:meth:`ClosedLoop.start`,
then :meth:`ClosedLoop.update` at any rate, :meth:`ClosedLoop.stop`); :class:`PIDLoop` is the
paper's PID with the same interface, for comparison (``benchmarks/bench_closed_loop.py``).

The package:

- :mod:`~softtwin.control.config`: the tunables, grouped (:class:`Goal`, :class:`Timing`,
  :class:`Noise`, :class:`Safety`, :class:`Reach`);
- :mod:`~softtwin.control.outcome`: :class:`Mode` (a ``str`` enum), :class:`Phase`,
  :class:`StartResult`, :class:`MoveStatus`;
- :mod:`~softtwin.control.actuators`: :class:`ActuatorModel`, :class:`FillBudget`;
- :mod:`~softtwin.control.mismatch`: the two Kalman filters, :func:`observation_covariance`;
- :mod:`~softtwin.control.planner`: :func:`solve_target`, :func:`boxed`, :class:`Planner`;
- :mod:`~softtwin.control.checks`: :class:`SensorChecks`;
- :mod:`~softtwin.control.base` (:class:`LoopBase`, :class:`Device`) and
  :mod:`~softtwin.control.loops` (:class:`ClosedLoop`, :class:`PIDLoop`).

Units: SI inside (m, s); device commands take seconds; modules are 1-based and actuators
0-based on the device, as on the wire.
"""

from softtwin.control.actuators import ActuatorModel, FillBudget
from softtwin.control.base import Device, LoopBase
from softtwin.control.checks import SensorChecks
from softtwin.control.config import FILL_MAX_S, KEYWORDS, PULSE_MAX_S, Goal, LoopConfig, Noise, Reach, Safety, Timing
from softtwin.control.loops import ClosedLoop, PIDLoop
from softtwin.control.mismatch import GainFilter, MismatchFilter, observation_covariance
from softtwin.control.outcome import MODES, Mode, MoveStatus, Phase, StartResult
from softtwin.control.planner import Limits, Planner, boxed, solve_target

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
    "boxed",
    "Mode",
    "Phase",
    "LoopConfig",
    "Goal",
    "Timing",
    "Noise",
    "Safety",
    "Reach",
    "KEYWORDS",
    "PULSE_MAX_S",
    "FILL_MAX_S",
    "LoopBase",
    "MismatchFilter",
    "GainFilter",
    "Planner",
    "Limits",
    "SensorChecks",
]
