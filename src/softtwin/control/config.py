"""The loop's tunables, grouped: when a move is over (:class:`Goal`), when to look and for how
long to open (:class:`Timing`), how noisy the sensors and the model are (:class:`Noise`), what
keeps the robot whole (:class:`Safety`) and where the IK may go (:class:`Reach`).

Every group is frozen and checks itself. :class:`ClosedLoop` takes the fields as keyword
arguments (``ClosedLoop(robot, device, tolerance_m=2e-3, lag_s=0.3)``); :meth:`LoopConfig.from_keywords`
sorts them into the groups and refuses a name it does not know. SI units, named in the fields.
"""

from __future__ import annotations

import copy
import difflib
from dataclasses import dataclass, field, fields

__all__ = ["PULSE_MAX_S", "FILL_MAX_S", "Goal", "Timing", "Noise", "Safety", "Reach", "LoopConfig", "KEYWORDS"]

#: Firmware defaults (protocol v1): longest pulse, cumulative inflation limit [s].
PULSE_MAX_S = 2.0
FILL_MAX_S = 6.0


def _set(obj, **values) -> None:
    """Normalise fields of a frozen dataclass in its ``__post_init__``."""
    for name, value in values.items():
        object.__setattr__(obj, name, value)


@dataclass(frozen=True)
class Goal:
    """When a move is over.

    Attributes
    ----------
    tolerance_m : float [m]
        The move is reached when the observed error is within ``tolerance_m - margin_m``.
    margin_m : float [m] or None
        Kept below the tolerance for what the observer cannot see: its model error against the
        real bending (0.5-1.4 mm at PETER's tip on the twin) and the residual noise. None:
        ``tolerance_m / 2``.
    timeout_s : float [s]
    max_iterations : int
        Feed-forward/feedback cycles per move.
    confidence : float
        A move within the acceptance is only declared reached once error + confidence * sigma
        <= tolerance, sigma the position uncertainty of the estimate (the mismatch filter's
        variance through the kinematics); otherwise the loop observes one more window, at most
        ``max_extra_windows`` times.
    max_extra_windows : int
    hold : bool
        After "reached", keep watching (with ``update``) and correct when the error grows
        past the tolerance again (creep, load); the status stays "reached" while it holds.
    """

    tolerance_m: float = 3e-3
    margin_m: float | None = None
    timeout_s: float = 30.0
    max_iterations: int = 12
    confidence: float = 3.0
    max_extra_windows: int = 6
    hold: bool = False

    def __post_init__(self):
        if not self.tolerance_m > 0:
            raise ValueError(f"tolerance_m must be > 0, got {self.tolerance_m}")
        if not self.timeout_s > 0:
            raise ValueError(f"timeout_s must be > 0, got {self.timeout_s}")
        margin = self.tolerance_m / 2 if self.margin_m is None else float(self.margin_m)
        if not 0 <= margin < self.tolerance_m:
            raise ValueError(f"margin_m must be in [0, tolerance_m), got {margin}")
        _set(
            self,
            tolerance_m=float(self.tolerance_m),
            margin_m=margin,
            timeout_s=float(self.timeout_s),
            max_iterations=int(self.max_iterations),
            confidence=float(self.confidence),
            max_extra_windows=int(self.max_extra_windows),
            hold=bool(self.hold),
        )

    @property
    def accept_m(self) -> float:
        """The observed error a move may end at, ``tolerance_m - margin_m`` [m]."""
        margin = self.tolerance_m / 2 if self.margin_m is None else self.margin_m  # None only before __post_init__
        return self.tolerance_m - margin

    def adjusted(self, **changes) -> Goal:
        """A copy with ``changes`` (tolerance_m, margin_m, timeout_s), not checked: a front end
        sets them one at a time between moves (the server), as it set plain attributes."""
        goal = copy.copy(self)  # no __post_init__: unchecked
        _set(goal, **{k: float(v) for k, v in changes.items()})
        return goal


@dataclass(frozen=True)
class Timing:
    """When the loop looks, and how long it opens a valve.

    Attributes
    ----------
    pulse_max_s : float [s]
        The firmware's longest pulse (default protocol v1: 2 s; take it from the device's
        ``info`` when connected).
    max_total_s : float [s]
        Longest opening of one valve per cycle (at least ``pulse_max_s``): beyond
        ``pulse_max_s`` it is sent as a chain of pulses, each replacing the one running shortly
        before it ends (the firmware lets the latest command win), so a long vent (tau_out is
        slow) needs one cycle, not several.
    lag_s : float [s]
        Wait after the valves close before the observation is used (the TOF filter's lag).
    window_s : float [s]
        Averaging window of the residual r = l_obs - L_model.
    aim_horizon_s : float [s]
        The feed-forward targets the length this long after a pulse's end (creep included):
        when the loop looks again (``lag_s + window_s``) plus about half the creep time
        constant, so the creep still to come after "reached" is small; ``inf``: settled.
    min_pulse_s : float [s]
        Shorter pulses are not sent (the valve's resolution).
    """

    pulse_max_s: float = PULSE_MAX_S
    max_total_s: float = 6.0
    lag_s: float = 0.35
    window_s: float = 0.4
    aim_horizon_s: float = 1.5
    min_pulse_s: float = 0.005

    def __post_init__(self):
        pulse_max = float(self.pulse_max_s)
        _set(
            self,
            pulse_max_s=pulse_max,
            max_total_s=max(float(self.max_total_s), pulse_max),
            lag_s=float(self.lag_s),
            window_s=float(self.window_s),
            aim_horizon_s=float(self.aim_horizon_s),
            min_pulse_s=float(self.min_pulse_s),
        )


@dataclass(frozen=True)
class Noise:
    """How noisy the observation is and how far the model may be wrong.

    Attributes
    ----------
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
    """

    obs_sigma_m: float = 1.0e-3
    obs_diff_sigma_m: float = 0.1e-3
    gain_sigma: float = 0.08
    gain_sigma_unknown: float = 0.2
    limit_gain_sigma: float = 0.12
    drift_sigma_m: float = 0.05e-3
    rest_band_m: float = 2.5e-3

    def __post_init__(self):
        if not (float(self.obs_sigma_m) > 0 and float(self.obs_diff_sigma_m) > 0):
            raise ValueError(
                f"obs_sigma_m and obs_diff_sigma_m must be > 0, got {self.obs_sigma_m}, {self.obs_diff_sigma_m}"
            )
        _set(self, **{f.name: float(getattr(self, f.name)) for f in fields(self)})


@dataclass(frozen=True)
class Safety:
    """What keeps the robot whole: the firmware's fill limit, the length limits, sensor faults.

    Attributes
    ----------
    fill_max_s : float [s]
        The firmware's cumulative-inflation limit (default protocol v1: 6 s; take it from the
        device's ``info`` when connected).
    fill_margin_s : float [s]
        Kept free below ``fill_max_s``.
    limit_margin_m : float [m]
        Commanded lengths stay this far inside [length_min, length_max].
    limit_sigmas : float
        Every pulse's extremum stays this many standard deviations of the estimate inside the
        length limits (two of the pulse's effect). The estimate's error is close to normal
        (fault 10: error / sigma with a standard deviation of 0.78-0.97), so a pulse that ends
        at the bound passes the limit with a probability of 2.3 % at 2 sigma, 0.13 % at 3.
    bias_allow_m : float [m]
        The commands alone (the model without the sensors' correction) may take an actuator at
        most this far past a limit: what the sensors can buy.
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
    """

    fill_max_s: float = FILL_MAX_S
    fill_margin_s: float = 0.1
    limit_margin_m: float = 0.2e-3
    limit_sigmas: float = 3.0
    bias_allow_m: float = 0.0
    implausible_m: float = 8e-3
    jump_max_m: float = 4e-3
    frozen_bend_m: float = 1.0e-3

    def __post_init__(self):
        if not float(self.limit_sigmas) >= 0:
            raise ValueError(f"limit_sigmas must be >= 0, got {self.limit_sigmas}")
        _set(self, **{f.name: float(getattr(self, f.name)) for f in fields(self)})


@dataclass(frozen=True)
class Reach:
    """Where the IK may put the actuators, and what is worth commanding.

    Attributes
    ----------
    limit_room_m, limit_room_max_m : float [m]
        The IK first looks for lengths this far inside the limits (the safety bound keeps a
        pulse ``limit_sigmas`` standard deviations short of a limit: a solution at the limit
        would end short of its target); the room doubles up to ``limit_room_max_m`` (at least
        ``limit_room_m``) each cycle the bound held a pulse back. Without such a solution: the
        limits (``limit_margin_m``).
    floor_margin_m : float [m]
        The IK first looks for lengths at least this far above each actuator's vent floor
        (the first-cycle set keeps a stretched actuator from venting back to rest; near the
        floor a vent approaches it ever more slowly), then 0.3 mm above it, never below.
    deadband_m : float [m]
        Length changes below it are not commanded.
    pin_held : bool
        When three cycles in a row gained little while the safety bound held pulses back (a
        target next to a limit), pin the actuators it held where they are and solve again with
        the others (with redundancy they often make up for them); False: end there, within
        the tolerance or not converging.
    """

    limit_room_m: float = 1.5e-3
    limit_room_max_m: float = 4e-3
    floor_margin_m: float = 1.5e-3
    deadband_m: float = 0.25e-3
    pin_held: bool = True

    def __post_init__(self):
        room = float(self.limit_room_m)
        _set(
            self,
            limit_room_m=room,
            limit_room_max_m=max(float(self.limit_room_max_m), room),
            floor_margin_m=float(self.floor_margin_m),
            deadband_m=float(self.deadband_m),
            pin_held=bool(self.pin_held),
        )


_GROUPS = {"goal": Goal, "timing": Timing, "noise": Noise, "safety": Safety, "reach": Reach}

#: Every keyword of :meth:`LoopConfig.from_keywords` -> the group that holds it.
KEYWORDS: dict[str, str] = {f.name: group for group, cls in _GROUPS.items() for f in fields(cls)}


@dataclass(frozen=True)
class LoopConfig:
    """All of a loop's tunables, by group.

    Attributes
    ----------
    goal : Goal
        When a move is over.
    timing : Timing
        When to look, and how long to open.
    noise : Noise
        How noisy the sensors and the model are.
    safety : Safety
        What keeps the robot whole.
    reach : Reach
        Where the IK may go.
    """

    goal: Goal = field(default_factory=Goal)
    timing: Timing = field(default_factory=Timing)
    noise: Noise = field(default_factory=Noise)
    safety: Safety = field(default_factory=Safety)
    reach: Reach = field(default_factory=Reach)

    @classmethod
    def from_keywords(cls, owner: str = "ClosedLoop", allowed=None, /, **kw) -> LoopConfig:
        """The groups from flat keywords (``tolerance_m=...``, ``lag_s=...``); the rest default.

        Parameters
        ----------
        owner : str
            Named in the error.
        allowed : collection of str, optional
            The keywords ``owner`` takes (default all of :data:`KEYWORDS`).
        **kw
            Fields of the groups.

        Raises
        ------
        TypeError
            A keyword that is not a field of a group (or not in ``allowed``).
        ValueError
            A value that makes no sense (the groups' own checks).
        """
        allowed = KEYWORDS.keys() if allowed is None else allowed
        unknown = [k for k in kw if k not in allowed]
        if unknown:
            hints = []
            for k in unknown:
                near = difflib.get_close_matches(k, allowed, n=1)
                hints.append(f"{k!r}" + (f" (did you mean {near[0]!r}?)" if near else ""))
            raise TypeError(
                f"{owner}() got unexpected keyword argument(s) {', '.join(hints)}; "
                f"its tunables are {', '.join(sorted(allowed))}"
            )
        per: dict[str, dict[str, object]] = {group: {} for group in _GROUPS}
        for k, v in kw.items():
            per[KEYWORDS[k]][k] = v
        return cls(**{group: _GROUPS[group](**values) for group, values in per.items()})
