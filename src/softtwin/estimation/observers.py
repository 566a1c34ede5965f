"""State observers: TOF filter + module kinematics -> the pose of every platform.

``rigid``
    The paper's observer, kept exactly for comparison: its scalar Kalman filter (Q = 0.01,
    R = 0.40 mm^2 per sample) and its rigid model (platform rotated about its centre, which sits
    at the TOF height).
``cc`` (default)
    The gated, reading-proportional Kalman filter of :mod:`softtwin.estimation.filters` and the
    constant-curvature model: the platform centre also moves sideways as the module bends, and the
    TOF is read as a distance along the lower platform's axis to the upper platform's plane.

Both run online (:meth:`Observer.update`, one sample at a time, for the server) and offline
(:meth:`Observer.observe`, a whole log at once, vectorised over time). The two give the same
numbers: the filters see the same readings in the same order, and the kinematics are the same
functions.

Inputs are in SI: TOF readings [m], roll/pitch [rad], times [s]; NaN means "no new reading".
Between readings the TOF filter predicts (a random walk holds its value) and the IMU angles are
held. Until every sensor has given a first reading the pose is unknown (NaN).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from softtwin.estimation.filters import GatedKalmanFilter, KalmanFilter
from softtwin.model import kinematics as kin
from softtwin.model.robot import Robot


@dataclass
class Estimate:
    """One observation of the robot.

    Attributes
    ----------
    t : float [s]
    pose : kinematics.Pose
        Unbatched (p_upper (M, 3), ..., p_tip (3,)); NaN while not yet observable.
    height : ndarray (M,) [m]
        Filtered TOF heights (reading - offset).
    roll, pitch : ndarray (M,) [rad]
        The IMU angles used (held since their last reading).
    valid : bool
        Every sensor has given at least one reading, and no TOF's latest reading was
        implausible.
    tof_implausible : ndarray (M,) of bool, optional
        The module's latest TOF reading was outside what the module can measure (see
        :meth:`Observer.tof_plausible`): not used, the sensor is invalid until a plausible one.
    """

    t: float
    pose: kin.Pose
    height: np.ndarray
    roll: np.ndarray
    pitch: np.ndarray
    valid: bool
    tof_implausible: np.ndarray | None = None


class Observer:
    """Base class: a TOF filter per module and a kinematic model.

    Parameters
    ----------
    robot : Robot
    tare_s : float [s]
        IMU calibration pose ("tare"): the robot is at rest and straight for the first ``tare_s``
        seconds of the stream (vented actuators are all at their rest length); the mean IMU
        normal over that window is taken as "straight" and removed from every later reading.
        This removes each IMU's constant mounting bias and a tilted base (the real PETER data
        are angles relative to a calibration pose too). 0 (default) = readings used as they are.
    """

    name = "base"
    description = ""

    #: A TOF height (reading less its offset) below ``H_LOW x length_min`` or above
    #: ``H_HIGH x length_max + H_PAD_M`` is no reading of this module (a 0, a reflection 10x
    #: too far): real outliers (3-5 sigma of 2.95 %, <= 15 %) stay well inside.
    H_LOW, H_HIGH, H_PAD_M = 0.4, 1.5, 0.010

    # set by :meth:`reset` (declared here: :meth:`reset` also reads them, to keep the calibration)
    t0: float
    _tare_sum: np.ndarray
    R_tare: np.ndarray | None

    def __init__(self, robot: Robot, tare_s: float = 0.0):
        self.robot = robot
        self.geo = kin.Geometry.of(robot)
        self.tare_s = float(tare_s)
        self.h_min = self.H_LOW * self.geo.length_min  # (M,) [m]
        self.h_max = self.H_HIGH * self.geo.length_max + self.H_PAD_M
        self.reset()

    def tof_plausible(self, h) -> np.ndarray:
        """Which TOF heights a module can show (NaN: True); bool, same shape.

        Parameters
        ----------
        h : array_like (..., M) [m]
            TOF heights (reading - offset).
        """
        h = np.asarray(h, dtype=float)
        return ~((h < self.h_min) | (h > self.h_max))

    # --- what a subclass chooses -------------------------------------------------------------
    def make_filter(self):
        raise NotImplementedError

    def model(self, h, roll, pitch) -> kin.Pose:
        """The kinematic model, vectorised.

        Parameters
        ----------
        h : ndarray (..., M) [m]
            Filtered TOF heights.
        roll, pitch : ndarray (..., M) [rad]
            IMU angles.
        """
        raise NotImplementedError

    def model_1(self, h, roll, pitch) -> kin.Pose:
        """The same model for one sample (the online path).

        Parameters
        ----------
        h : array_like (M,) [m]
            Filtered TOF heights.
        roll, pitch : array_like (M,) [rad]
            IMU angles.
        """
        raise NotImplementedError

    #: the model's :class:`kinematics.Chain1` link (the online path keeps the chain's prefix)
    local_1: ClassVar[Callable[..., Any] | None] = None

    # --- online ------------------------------------------------------------------------------
    def reset(self, keep_tare: bool = False) -> None:
        """Forget the filters and the held angles.

        Parameters
        ----------
        keep_tare : bool
            Keep the IMU calibration (its window so far, its pose once taken): the same IMUs
            after a link reconnection.
        """
        kept = (self.t0, self._tare_sum, self.R_tare) if keep_tare else None
        M = self.geo.n_modules
        self.filters = [self.make_filter() for _ in range(M)]
        self.roll = np.full(M, np.nan)
        self.pitch = np.full(M, np.nan)
        self.t = np.nan
        self.t0 = np.nan  # time of the first update
        self._tare_sum = np.zeros((M, 3))
        self.R_tare = None  # (M, 3, 3): rotation of each IMU's calibration pose, once known
        self.tof_implausible = np.zeros(M, bool)
        self._chain = kin.Chain1(self.geo, type(self).local_1) if type(self).local_1 is not None else None
        if kept is not None:
            self.t0, self._tare_sum, self.R_tare = kept

    def update(self, t, tof=None, roll=None, pitch=None, estimate: bool = True) -> Estimate | None:
        """Fuse the readings of one time step.

        Parameters
        ----------
        t : float [s]
        tof : array_like (M,) [m], optional
            TOF readings (with their offset, as the sensor gives them); NaN = no new reading.
        roll, pitch : array_like (M,) [rad], optional
            IMU angles; NaN = no new reading.
        estimate : bool
            Return :meth:`estimate` (False: only fuse, return None; the next estimate sees it).
        """
        self.t = float(t)
        if not np.isfinite(self.t0):
            self.t0 = self.t
        if tof is not None:
            h = np.asarray(tof, dtype=float) - self.geo.tof_offset
            ok = self.tof_plausible(h)
            for i, f in enumerate(self.filters):
                if np.isfinite(h[i]):
                    self.tof_implausible[i] = not ok[i]
                    if ok[i]:
                        f.update(float(h[i]), self.t)
        if roll is not None or pitch is not None:
            M = self.geo.n_modules
            r = np.full(M, np.nan) if roll is None else np.asarray(roll, dtype=float)
            p = np.full(M, np.nan) if pitch is None else np.asarray(pitch, dtype=float)
            if self.tare_s > 0:
                r, p = self._tare_online(r, p)
            self.roll = np.where(np.isfinite(r), r, self.roll)
            self.pitch = np.where(np.isfinite(p), p, self.pitch)
        return self.estimate() if estimate else None

    def filtered_readings(self, fallback=None) -> np.ndarray:
        """The TOF filters' heights as readings again (height + offset), (M,) [m]: what a new
        observer (an edited description) starts from, instead of one raw, noisy reading (2.95 %
        of the distance: 1.5 mm on PETER).

        Parameters
        ----------
        fallback : array_like (M,) [m], optional
            Used before a module's first reading (e.g. the latest raw readings); default NaN.
        """
        out = np.array([f.x for f in self.filters], dtype=float) + self.geo.tof_offset
        if fallback is not None:
            out = np.where(np.isfinite(out), out, np.asarray(fallback, dtype=float))
        return out

    def prime(self, roll, pitch, upto: int) -> int:
        """Compute the kinematic chain of modules ``0 .. upto-1`` ahead of time, for IMU angles
        still to be fed to :meth:`update` (NaN = none: the held angle), so that the update that
        completes the cycle computes only the modules above. Changes no state that results
        depend on: an estimate is the same with or without it. Returns the modules computed.

        Parameters
        ----------
        roll, pitch : array_like (M,) [rad]
        upto : int
        """
        if self._chain is None or upto <= 0:
            return 0
        r = np.asarray(roll, dtype=float)
        p = np.asarray(pitch, dtype=float)
        if self.tare_s > 0:
            if self.R_tare is None:
                return 0  # the calibration window (or its end) decides: nothing to guess
            r, p = _untare(self.R_tare, r, p)
        r = np.where(np.isfinite(r), r, self.roll)
        p = np.where(np.isfinite(p), p, self.pitch)
        rows = kin.sensor_inputs_1([f.x for f in self.filters[:upto]], r[:upto], p[:upto])
        if rows is None:
            return 0
        return self._chain.run(rows + [None] * (self.geo.n_modules - upto), upto)

    @property
    def taring(self) -> bool:
        """True while the IMU calibration window is open (``tare_s`` > 0 and no calibration
        pose taken yet): the robot must rest, straight, until it closes."""
        return self.tare_s > 0 and self.R_tare is None

    def adopt_tare(self, other: Observer) -> None:
        """Take over another observer's IMU calibration (the same IMUs under an edited
        description): its window, its sums so far, its calibration pose once taken. A new
        observer must not calibrate again on a robot that may be bent by now.

        Parameters
        ----------
        other : Observer
            The old observer (the same number of modules).
        """
        if other.geo.n_modules != self.geo.n_modules:
            raise ValueError(f"adopt_tare: {other.geo.n_modules} modules, this observer has {self.geo.n_modules}")
        self.tare_s = other.tare_s
        self.t0 = other.t0
        self._tare_sum = other._tare_sum.copy()
        self.R_tare = None if other.R_tare is None else other.R_tare.copy()

    def _tare_online(self, r, p):
        if self.R_tare is None and self.t - self.t0 < self.tare_s:
            n = kin.normal_from_roll_pitch(r, p)
            self._tare_sum += np.where(np.isfinite(n), n, 0.0)
            return r, p
        if self.R_tare is None:
            self.R_tare = _tare_rotation(self._tare_sum)
        return _untare(self.R_tare, r, p)

    def estimate(self) -> Estimate:
        """The current estimate (no new readings)."""
        h = np.array([f.x for f in self.filters])
        chain = self._chain
        rows = kin.sensor_inputs_1(h, self.roll, self.pitch) if chain is not None else None
        pose = chain.pose(rows) if chain is not None and rows is not None else self.model_1(h, self.roll, self.pitch)
        valid = bool(
            np.all(np.isfinite(h))
            and np.all(np.isfinite(self.roll))
            and np.all(np.isfinite(self.pitch))
            and not self.tof_implausible.any()
        )
        return Estimate(self.t, pose, h, self.roll.copy(), self.pitch.copy(), valid, self.tof_implausible.copy())

    # --- offline -----------------------------------------------------------------------------
    def observe(self, t, tof, roll, pitch, keep_tare: bool = False) -> tuple[kin.Pose, np.ndarray]:
        """Observe a whole log at once; the result equals calling :meth:`update` row by row.

        Parameters
        ----------
        t : ndarray (T,) [s]
        tof, roll, pitch : ndarray (T, M) [m, rad, rad], NaN where a sensor gave no reading.
        keep_tare : bool
            Start from this observer's IMU calibration (:meth:`adopt_tare`, or an earlier part
            of the same session) instead of calibrating on the log's first ``tare_s``.

        Returns
        -------
        pose : kinematics.Pose
            Batched over T (NaN rows until every sensor has reported).
        height : ndarray (T, M) [m]
            Filtered heights.
        """
        self.reset(keep_tare)
        t = np.asarray(t, dtype=float)
        tof = np.asarray(tof, dtype=float)
        T, M = tof.shape
        h_raw = tof - self.geo.tof_offset
        h_raw = np.where(self.tof_plausible(h_raw), h_raw, np.nan)  # implausible: not used (as online)
        height = np.full((T, M), np.nan)
        for i, f in enumerate(self.filters):
            rows = np.flatnonzero(np.isfinite(h_raw[:, i]))
            col = height[:, i]
            # the filter runs only at this sensor's own samples (pure Python floats: fastest here)
            for k, z, tk in zip(rows.tolist(), h_raw[rows, i].tolist(), t[rows].tolist()):
                f.update(z, tk)
                col[k] = f.x
            height[:, i] = _hold(col)
        roll, pitch = np.asarray(roll, dtype=float), np.asarray(pitch, dtype=float)
        if self.tare_s > 0 and T and self.R_tare is not None:  # calibrated before this log
            roll, pitch = _untare(self.R_tare, roll, pitch)
        elif self.tare_s > 0 and T:
            if not np.isfinite(self.t0):
                self.t0 = t[0]
            window = t - self.t0 < self.tare_s
            n = kin.normal_from_roll_pitch(roll[window], pitch[window])
            sums = self._tare_sum.copy()
            for row in np.where(np.isfinite(n), n, 0.0):  # summed in row order, as online
                sums += row
            if (~window).any():
                self.R_tare = _tare_rotation(sums)
                roll, pitch = roll.copy(), pitch.copy()
                roll[~window], pitch[~window] = _untare(self.R_tare, roll[~window], pitch[~window])
            else:
                self._tare_sum = sums
        roll_h = _hold(roll)
        pitch_h = _hold(pitch)
        self.roll, self.pitch = roll_h[-1].copy(), pitch_h[-1].copy()
        self.t = float(t[-1]) if T else np.nan
        return self.model(height, roll_h, pitch_h), height


def _tare_rotation(normal_sums: np.ndarray) -> np.ndarray:
    """No-twist rotations (M, 3, 3) taking e_z to each IMU's mean normal at the calibration pose."""
    norm = np.linalg.norm(normal_sums, axis=-1, keepdims=True)
    n0 = np.where(norm > 0, normal_sums / np.where(norm > 0, norm, 1.0), [0.0, 0.0, 1.0])
    return kin.bend_rotation(*kin.curvature_from_normal(n0))


def _untare(R_tare, roll, pitch):
    """Roll/pitch of the readings' normals seen from the calibration pose: n' = R_tare^T n."""
    n = kin.normal_from_roll_pitch(roll, pitch)
    n = np.einsum("...mji,...mj->...mi", R_tare, n)
    return kin.roll_pitch_from_normal(n)


def _hold(a: np.ndarray) -> np.ndarray:
    """Sample-and-hold along axis 0: each NaN takes the last finite value above it."""
    a = np.asarray(a, dtype=float)
    idx = np.where(np.isfinite(a), np.arange(a.shape[0]).reshape((-1,) + (1,) * (a.ndim - 1)), -1)
    idx = np.maximum.accumulate(idx, axis=0)
    out = np.take_along_axis(a, np.maximum(idx, 0), axis=0)
    return np.where(idx >= 0, out, np.nan)


class RigidObserver(Observer):
    """The paper's observer: scalar Kalman filter (Q = 0.01, R = 0.40 mm^2) + rigid model."""

    name = "rigid"
    description = "the paper's: Kalman filter Q=0.01, R=0.40 mm^2; platform rotates about its centre at the TOF height"

    def make_filter(self):
        return KalmanFilter()

    def model(self, h, roll, pitch) -> kin.Pose:
        """The rigid model, vectorised (:func:`kinematics.rigid_from_sensors`).

        Parameters
        ----------
        h : ndarray (..., M) [m]
        roll, pitch : ndarray (..., M) [rad]
        """
        return kin.rigid_from_sensors(self.geo, h, roll, pitch)

    def model_1(self, h, roll, pitch) -> kin.Pose:
        """The rigid model for one sample (:func:`kinematics.rigid_from_sensors_1`).

        Parameters
        ----------
        h : array_like (M,) [m]
        roll, pitch : array_like (M,) [rad]
        """
        return kin.rigid_from_sensors_1(self.geo, h, roll, pitch)

    local_1 = staticmethod(kin.rigid_local_1)


class CurvatureObserver(Observer):
    """Gated reading-proportional Kalman filter + constant-curvature module model (default).

    Parameters
    ----------
    robot : Robot
    tare_s : float [s]
        IMU calibration window at the start (see :class:`Observer`; 0: none).
    **filter_args
        Keyword arguments of :class:`~softtwin.estimation.filters.GatedKalmanFilter` (default ``sigma_rel``:
        the robot's ``sensors.tof_sigma_rel``).
    """

    name = "cc"
    description = "gated Kalman filter (sigma 2.95 % of the reading) + constant-curvature modules"

    def __init__(self, robot: Robot, tare_s: float = 0.0, **filter_args):
        self.filter_args = filter_args
        sensors = robot.table("sensors")
        self.filter_args.setdefault("sigma_rel", sensors["tof_sigma_rel"])
        super().__init__(robot, tare_s)

    def make_filter(self):
        return GatedKalmanFilter(**self.filter_args)

    def model(self, h, roll, pitch) -> kin.Pose:
        """The constant-curvature model, vectorised (:func:`kinematics.cc_from_sensors`).

        Parameters
        ----------
        h : ndarray (..., M) [m]
        roll, pitch : ndarray (..., M) [rad]
        """
        return kin.cc_from_sensors(self.geo, h, roll, pitch)

    def model_1(self, h, roll, pitch) -> kin.Pose:
        """The constant-curvature model for one sample (:func:`kinematics.cc_from_sensors_1`).

        Parameters
        ----------
        h : array_like (M,) [m]
        roll, pitch : array_like (M,) [rad]
        """
        return kin.cc_from_sensors_1(self.geo, h, roll, pitch)

    local_1 = staticmethod(kin.cc_local_1)


OBSERVERS: dict[str, type[Observer]] = {"cc": CurvatureObserver, "rigid": RigidObserver}
DEFAULT_OBSERVER = "cc"


def make_observer(name: str, robot: Robot, tare_s: float = 0.0) -> Observer:
    """An observer by name; ValueError naming the choices otherwise.

    Parameters
    ----------
    name : str
        A key of :data:`OBSERVERS` (``cc``, ``rigid``).
    robot : Robot
    tare_s : float [s]
        IMU calibration window at the start (see :class:`Observer`; 0: none).
    """
    try:
        cls = OBSERVERS[name]
    except KeyError:
        raise ValueError(f"unknown observer {name!r}; choose one of {', '.join(OBSERVERS)}") from None
    return cls(robot, tare_s=tare_s)


__all__ = [
    "CurvatureObserver",
    "DEFAULT_OBSERVER",
    "Estimate",
    "OBSERVERS",
    "Observer",
    "RigidObserver",
    "make_observer",
]
