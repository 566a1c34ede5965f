"""Sensor health: which sensors of each module may be believed now.

One place for the rules every front end applies (the server, ``softtwin move``, the ROS 2
bridge's local mode):

- a sensor whose last frame had a non-OK status is invalid;
- a sensor silent for longer than its freshness bound is invalid (:data:`TOF_FRESH_S`,
  :data:`IMU_FRESH_S`);
- a sensor the closed loop found frozen (``MoveStatus.suspect``) is invalid until its reading
  changes: an IMU at once, the TOF of a module once it has repeated its reading
  :data:`TOF_FROZEN_REPEATS` times in a row (a still robot's TOF may repeat itself).

Times are the host's monotonic clock [s] (or any clock the caller feeds consistently).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

__all__ = ["TOF_FRESH_S", "IMU_FRESH_S", "TOF_FROZEN_REPEATS", "SETTLE_AFTER_VENT_S", "SensorHealth"]

#: A TOF silent this long is stale [s] (the firmware reports a silent TOF as TIMEOUT after
#: 0.42 s itself; at 7 Hz this is 7 periods).
TOF_FRESH_S = 1.0
#: An IMU silent this long is stale [s] (25 telemetry periods at 50 Hz).
IMU_FRESH_S = 0.5
#: A module found inconsistent by the loop has its TOF marked frozen when that TOF repeated
#: its reading this many times in a row.
TOF_FROZEN_REPEATS = 2
#: After the actuators moved behind the loop's back (an e-stop's venting, ended by a reset), a
#: move waits this long [s] before its loop takes the sensors' word for where the robot is:
#: the TOF filter catches up with the vent in 2-3 samples at 7 Hz (the loop's ``lag_s``, 0.35 s,
#: and a margin).
SETTLE_AFTER_VENT_S = 0.5


@dataclass
class SensorHealth:
    """The latest reading of every module's TOF and IMU, its status, its arrival, frozen marks.

    Parameters
    ----------
    n : int
        Number of modules M.

    Attributes
    ----------
    tof_m : list of float or None, (M,) [m]
        The latest OK reading (None after a non-OK one).
    tof_ok, imu_ok : list of bool, (M,)
        The status of the latest frame.
    tof_t, imu_t : list of float, (M,) [s]
        When the latest frame arrived.
    roll, pitch : list of float or None, (M,) [rad]
    tof_repeats : list of int, (M,)
        How many readings in a row repeated the one before.
    imu_frozen, tof_frozen : list, (M,)
        The reading a sensor was found frozen at (None: not frozen).
    """

    n: int
    tof_m: list = field(default_factory=list)
    tof_ok: list = field(default_factory=list)
    tof_t: list = field(default_factory=list)
    roll: list = field(default_factory=list)
    pitch: list = field(default_factory=list)
    imu_ok: list = field(default_factory=list)
    imu_t: list = field(default_factory=list)
    tof_repeats: list = field(default_factory=list)
    imu_frozen: list = field(default_factory=list)
    tof_frozen: list = field(default_factory=list)

    def __post_init__(self) -> None:
        n = self.n
        self.tof_m = [None] * n
        self.tof_ok = [False] * n
        self.tof_t = [-math.inf] * n
        self.roll = [None] * n
        self.pitch = [None] * n
        self.imu_ok = [False] * n
        self.imu_t = [-math.inf] * n
        self.tof_repeats = [0] * n
        self.imu_frozen = [None] * n
        self.tof_frozen = [None] * n

    # --- readings ------------------------------------------------------------------------------
    def on_tof(self, i: int, ok: bool, distance_m: float | None, t_s: float) -> bool:
        """A TOF frame of module ``i`` (0-based) arrived at ``t_s``; True when its reading is usable.

        Parameters
        ----------
        i : int
            module index, 0-based.
        ok : bool
            the frame's status is OK.
        distance_m : float or None [m]
            the reading (None: none).
        t_s : float [s]
            arrival time.
        """
        self.tof_ok[i] = bool(ok)
        self.tof_t[i] = t_s
        usable = bool(ok) and distance_m is not None
        prev, self.tof_m[i] = self.tof_m[i], distance_m if usable else None
        if usable:
            self.tof_repeats[i] = self.tof_repeats[i] + 1 if distance_m == prev else 0
            if self.tof_frozen[i] is not None and distance_m != self.tof_frozen[i]:
                self.tof_frozen[i] = None  # it moves again
        return usable

    def on_imu(self, i: int, ok: bool, roll_rad: float, pitch_rad: float, t_s: float) -> bool:
        """An IMU frame of module ``i`` (0-based) arrived at ``t_s``; True when its angles are usable.

        Parameters
        ----------
        i : int
            module index, 0-based.
        ok : bool
            the frame's status is OK.
        roll_rad, pitch_rad : float [rad]
            the angles.
        t_s : float [s]
            arrival time.
        """
        self.imu_ok[i] = bool(ok)
        self.imu_t[i] = t_s
        if ok:
            self.roll[i], self.pitch[i] = roll_rad, pitch_rad
            if self.imu_frozen[i] is not None and self.imu_frozen[i] != (roll_rad, pitch_rad):
                self.imu_frozen[i] = None  # it moves again
        return bool(ok)

    # --- verdicts ------------------------------------------------------------------------------
    def ok_now(self) -> tuple[list, list]:
        """``(tof_ok, imu_ok)`` per module: the status is OK and the sensor is not marked frozen."""
        return (
            [ok and f is None for ok, f in zip(self.tof_ok, self.tof_frozen)],
            [ok and f is None for ok, f in zip(self.imu_ok, self.imu_frozen)],
        )

    def bad_modules(self, now_s: float) -> list[int]:
        """Modules (1-based) with a sensor not OK, marked frozen or stale at ``now_s``.

        Parameters
        ----------
        now_s : float [s]
            the time to judge freshness at (the clock of ``on_tof``/``on_imu``).
        """
        tof_ok, imu_ok = self.ok_now()
        return [
            i + 1
            for i in range(self.n)
            if not (
                tof_ok[i] and imu_ok[i] and now_s - self.tof_t[i] < TOF_FRESH_S and now_s - self.imu_t[i] < IMU_FRESH_S
            )
        ]

    def all_ok(self, now_s: float) -> bool:
        """Every sensor OK, not frozen and fresh at ``now_s``.

        Parameters
        ----------
        now_s : float [s]
            the time to judge freshness at.
        """
        return not self.bad_modules(now_s)

    def frozen(self) -> list[int]:
        """Modules (0-based) with a sensor marked frozen."""
        return [i for i in range(self.n) if self.imu_frozen[i] is not None or self.tof_frozen[i] is not None]

    def describe(self, now_s: float) -> str:
        """Why the sensors are not all valid, for the operator ("" when they are).

        Parameters
        ----------
        now_s : float [s]
            the time to judge freshness at.
        """
        bad = self.bad_modules(now_s)
        if not bad:
            return ""
        msg = f"sensors invalid on module(s) {', '.join(map(str, bad))}"
        frozen = self.frozen()
        if frozen:
            msg += (
                " (frozen: "
                + ", ".join(f"{'IMU' if self.imu_frozen[i] is not None else 'TOF'} {i + 1}" for i in frozen)
                + "; valid again when its reading changes)"
            )
        return msg

    def mark_frozen(self, suspect: tuple[str, int] | None) -> bool:
        """After the loop stopped a move for a sensor: mark that sensor frozen at its reading.

        Parameters
        ----------
        suspect : (str, int) or None
            ``MoveStatus.suspect``: ``(kind, module)``, kind ``"imu"`` or ``"module"`` (its TOF),
            module 1-based; None: nothing to mark.

        Returns
        -------
        bool
            True if a sensor was marked.
        """
        if suspect is None or not 0 < suspect[1] <= self.n:
            return False
        kind, i = suspect[0], suspect[1] - 1
        if kind == "imu" and self.roll[i] is not None:
            self.imu_frozen[i] = (self.roll[i], self.pitch[i])
            return True
        if kind == "module" and self.tof_m[i] is not None and self.tof_repeats[i] >= TOF_FROZEN_REPEATS:
            self.tof_frozen[i] = self.tof_m[i]
            return True
        return False
