"""Is the observation believable? Checks of the sensors against what the actuators can be and
what the commanded pulses did: an invalid or implausible estimate, a frozen IMU, a residual
that jumps away from the prediction. Each finding stops the move (valves closed)."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from softtwin.control.actuators import ActuatorModel
from softtwin.model import kinematics as kin

__all__ = ["Fault", "SensorChecks"]


class Fault(NamedTuple):
    """A sensor fault: why (for the move's ``reason``) and the sensor to blame, if any
    (``("imu", m)`` or ``("module", m)``, 1-based, :attr:`MoveStatus.suspect`).

    Attributes
    ----------
    reason : str
        Why the move stops (its ``reason``).
    suspect : tuple (str, int) or None
        The sensor to blame, ``("imu", m)`` or ``("module", m)`` (m 1-based); None: none.
    """

    reason: str
    suspect: tuple | None = None


class SensorChecks:
    """The checks, for one robot.

    Parameters
    ----------
    geo : Geometry
    model : ActuatorModel
        The loop's model (rest lengths; the bends its commands make).
    lo_m, hi_physical_m : ndarray (N,) [m]
        length_min, and the longest an actuator can be (its burst length, length_max if higher).
    implausible_m, jump_max_m, frozen_bend_m : float [m]
        :class:`softtwin.control.config.Safety`.
    """

    def __init__(
        self,
        geo: kin.Geometry,
        model: ActuatorModel,
        lo_m,
        hi_physical_m,
        *,
        implausible_m: float,
        jump_max_m: float,
        frozen_bend_m: float,
    ):
        self.geo = geo
        self.model = model
        self.lo = np.asarray(lo_m, float)
        self.hi_physical = np.asarray(hi_physical_m, float)
        self.implausible_m = implausible_m
        self.jump_max_m = jump_max_m
        self.frozen_bend_m = frozen_bend_m
        self.module_of = np.repeat(np.arange(geo.n_modules), geo.counts)  # 0-based
        self.index_in_module = np.concatenate([np.arange(n) for n in geo.counts])
        # (roll, pitch, model roll, model pitch), (M,) [rad] each, when each IMU's reading last changed
        self._imu_ref: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None = None

    def name(self, j: int) -> str:
        """Actuator j as the wire names it, "module.actuator" (module 1-based).

        Parameters
        ----------
        j : int
            The actuator (0-based, flat index).
        """
        return f"{self.module_of[j] + 1}.{self.index_in_module[j]}"

    def invalid(self, estimate) -> str:
        """Why the estimate cannot be used ("" when it can): not valid, not finite, or lengths
        no actuator can have (shorter than vented less ``implausible_m``, or longer than
        the burst length plus it: a TOF reading 0 or its maximum).

        Parameters
        ----------
        estimate : softtwin.estimation.observers.Estimate or None
            The observation (``valid``, ``pose.lengths`` (N,) [m], ``pose.p_tip`` [m]).
        """
        if estimate is None or not getattr(estimate, "valid", False):
            return "sensor invalid: the estimate is not valid (a sensor is marked invalid)"
        L = np.asarray(estimate.pose.lengths, float)
        p = np.asarray(estimate.pose.p_tip, float)
        if L.shape != (self.geo.n_actuators,) or not (np.all(np.isfinite(L)) and np.all(np.isfinite(p))):
            return "sensor invalid: the estimate has no finite pose"
        rest = self.model.rest
        low = L < np.minimum(rest, self.lo) - self.implausible_m
        high = L > self.hi_physical + self.implausible_m
        if low.any() or high.any():
            j = int(np.flatnonzero(low | high)[0])
            return (
                f"sensor implausible: actuator {self.name(j)} observed "
                f"{L[j] * 1e3:.1f} mm long, outside what it can be "
                f"({(min(rest[j], self.lo[j]) - self.implausible_m) * 1e3:.1f}.."
                f"{(self.hi_physical[j] + self.implausible_m) * 1e3:.1f} mm)"
            )
        return ""

    def predicted_imu(self) -> tuple[np.ndarray, np.ndarray]:
        """What each IMU should read if the model is right: ``(roll, pitch)``, (M,) [rad], of
        its platform's normal in the world or in its parent platform (``imu_frame``)."""
        pose = kin.fk_lengths(self.geo, self.model.lengths())
        _, roll, pitch = kin.sensor_readings(self.geo, pose)
        return np.asarray(roll, float), np.asarray(pitch, float)

    def frozen_imu(self, estimate, moving: bool) -> Fault | None:
        """An IMU whose reading has not changed at all while the commanded pulses moved what it
        should read (the model's forward kinematics: its platform's tilt, in the world or in its
        parent, as the IMU measures) by ``frozen_bend_m / radius`` (1.9 degrees on PETER, 30
        steps of the BNO055's 1/16 degree). Watched while ``moving`` (elsewhere the reference
        follows the readings); an estimate without angles is not. Bends of two modules that
        cancel in the world frame move a world-frame IMU by nothing, and are not taken for a
        frozen one.

        Parameters
        ----------
        estimate : softtwin.estimation.observers.Estimate
            The observation; its ``roll``, ``pitch`` (M,) [rad] are the IMUs' readings.
        moving : bool
            A move is running (its pulses are watched); False: the reference follows the readings.
        """
        roll = getattr(estimate, "roll", None)
        pitch = getattr(estimate, "pitch", None)
        M = self.geo.n_modules
        if roll is None or pitch is None or np.shape(roll) != (M,) or not self.model.initialised:
            return None
        roll, pitch = np.asarray(roll, float), np.asarray(pitch, float)
        roll_hat, pitch_hat = self.predicted_imu()
        ref = self._imu_ref
        if ref is None or not moving:
            self._imu_ref = (roll.copy(), pitch.copy(), roll_hat.copy(), pitch_hat.copy())
            return None
        r0, p0, rh0, ph0 = ref
        changed = (roll != r0) | (pitch != p0)
        r0[changed], p0[changed] = roll[changed], pitch[changed]
        rh0[changed], ph0[changed] = roll_hat[changed], pitch_hat[changed]
        moved = np.maximum(np.abs(roll_hat - rh0), np.abs(pitch_hat - ph0))  # (M,) [rad]
        for i in np.flatnonzero(~changed):
            if moved[i] >= self.frozen_bend_m / self.geo.radius[i]:
                return Fault(
                    f"sensor frozen: IMU {i + 1} gave the same reading while the pulses should have "
                    f"moved it by {np.degrees(moved[i]):.1f} degrees",
                    ("imu", i + 1),
                )
        return None

    def inconsistent(self, y: np.ndarray, commanded_m: np.ndarray) -> Fault | None:
        """A window's innovation y (N,) [m] farther from the prediction than the commanded
        changes (N,) [m] can explain: more than ``jump_max_m + 0.35 |change|`` (a TOF reading 0,
        a loose sensor).

        Parameters
        ----------
        y : ndarray (N,) [m]
            The window's innovation, mean residual less the mismatch estimate.
        commanded_m : ndarray (N,) [m]
            The model change the pulses since the last window commanded.
        """
        allowed = self.jump_max_m + 0.35 * np.abs(commanded_m)
        if not np.any(np.abs(y) > allowed):
            return None
        j = int(np.argmax(np.abs(y) - allowed))
        return Fault(
            f"sensor inconsistent with the model: actuator {self.name(j)} "
            f"observed {y[j] * 1e3:+.1f} mm from where the commanded pulses put it",
            ("module", int(self.module_of[j]) + 1),
        )
