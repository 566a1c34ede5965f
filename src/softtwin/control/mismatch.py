"""The feedback's two Kalman filters: the model mismatch b of every actuator (N x N,
:class:`MismatchFilter`) and each actuator's response gain g (scalar, :class:`GainFilter`),
and the covariance of the observation they fuse (:func:`observation_covariance`).

The loop's estimate of the lengths is l_hat = L_model + b (docs/control.md, step 4)::

    at each pulse of actuator j (model change d_j):  b_j += (g_j - 1) d_j     P_jj += (sigma_g d_j)^2
    between observations:                                                    P += drift^2 dt I
    each window (mean residual z = l_obs - L_model, covariance R):
        y = z - b,   K = P (P + R)^-1,   b += K y,   P = (I - K) P (I - K)^T + K R K^T
"""

from __future__ import annotations

import math

import numpy as np

from softtwin.model import kinematics as kin
from softtwin.model.actuator import Valve

__all__ = ["observation_covariance", "MismatchFilter", "GainFilter"]


def observation_covariance(geo: kin.Geometry, sigma_m: float, diff_sigma_m: float) -> np.ndarray:
    """Covariance of one window's observed actuator lengths, (N, N) [m^2], block-diagonal by module.

    The observer turns a module's TOF height and IMU angles into constant-curvature lengths
    l_j = s - r (a cos phi_j + b sin phi_j): their errors share the height's (``sigma_m`` on
    every actuator, fully correlated), while how they differ is the bend, which the IMUs
    measure all but exactly (``diff_sigma_m``). A module of more than 3 actuators has length
    modes outside span{1, cos phi, sin phi} that no sensor sees; they get ``sigma_m``, as if
    observed (the commands alone bound them, :meth:`Planner.durations`)::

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
        R[a:b, a:b] = sigma_m**2 * n * one + diff_sigma_m**2 * (Pi - one) + sigma_m**2 * (np.eye(n) - Pi)
    return R


class MismatchFilter:
    """Kalman filter on the model mismatch b = l - L_model of N actuators.

    An actuator never observed is *unknown*: its row and column of P mean nothing and it
    counts as an independent 1 m^2 prior (:meth:`prior`).

    Parameters
    ----------
    n : int

    Attributes
    ----------
    x : ndarray (N,) [m]
        The mismatch b (its mean).
    P : ndarray (N, N) [m^2]
        Its covariance (block-diagonal by module once observed).
    unknown : ndarray (N,) bool
    t : float [s]
        When last updated (-inf: not since it started).
    """

    def __init__(self, n: int):
        self.x = np.zeros(n)
        self.P = np.zeros((n, n))
        self.unknown = np.ones(n, bool)
        self.t = -math.inf

    @property
    def var(self) -> np.ndarray:
        """diag(P), (N,) [m^2]; inf where unknown."""
        return np.where(self.unknown, np.inf, np.diag(self.P))

    def prior(self) -> np.ndarray:
        """P, (N, N) [m^2], with every unknown actuator an independent 1 m^2 prior (far wider
        than any observation)."""
        P = self.P.copy()
        u = self.unknown
        if u.any():
            P[u, :] = 0.0
            P[:, u] = 0.0
            P[u, u] = 1.0
        return P

    def start(self, mask: np.ndarray, z: np.ndarray, R: np.ndarray) -> None:
        """(Re)start actuators ``mask`` from one instantaneous residual z (N,) [m] of covariance R.

        One reading is noisier than a window mean (1.5 x), with the same structure (a module's
        TOF error is common to its actuators); plus the residual itself:
        b = z, P = 1.5^2 R + diag(z^2) on ``mask``, uncorrelated with the others.

        Parameters
        ----------
        mask : ndarray (N,) bool
            The actuators to (re)start.
        z : ndarray (N,) [m]
            The residual l_obs - L_model of one reading.
        R : ndarray (N, N) [m^2]
            A window's observation covariance (:func:`observation_covariance`).
        """
        self.x = np.where(mask, z, self.x)
        P = self.P
        P[mask, :] = 0.0
        P[:, mask] = 0.0
        sub = np.ix_(mask, mask)
        P[sub] = 1.5**2 * R[sub] + np.diag(z[mask] ** 2)
        self.unknown &= ~mask
        self.t = -math.inf

    def predict_pulse(self, j: int, d: float, g: float, sigma_g: float) -> None:
        """A pulse of actuator j changes the model by d [m]; the actuator gives g times it, known to
        a relative ``sigma_g``.

        Parameters
        ----------
        j : int
            The actuator (0-based, flat index).
        d : float [m]
            The pulse's model change.
        g : float
            The actuator's response gain for the pulse's direction.
        sigma_g : float
            Its relative uncertainty.
        """
        self.x[j] += (g - 1.0) * d  # b_j += (g_j - 1) d_j
        self.P[j, j] += (sigma_g * d) ** 2  # P_jj += (sigma_g d_j)^2

    def predict(self, now_s: float, drift_sigma_m: float) -> None:
        """Drift up to ``now_s`` [s] since the last update, ``drift_sigma_m`` [m / sqrt(s)].

        Parameters
        ----------
        now_s : float [s]
            The time to drift to (nothing before the first update).
        drift_sigma_m : float [m / sqrt(s)]
            The mismatch's process noise.
        """
        if math.isfinite(self.t):
            self.P[np.diag_indices_from(self.P)] += drift_sigma_m**2 * max(0.0, now_s - self.t)  # P += q dt I

    def update(self, z: np.ndarray, R: np.ndarray, now_s: float) -> None:
        """Fuse a window's mean residual z (N,) [m] of covariance R (N, N) [m^2] (Joseph form).

        Parameters
        ----------
        z : ndarray (N,) [m]
            The window's mean residual l_obs - L_model.
        R : ndarray (N, N) [m^2]
            Its covariance.
        now_s : float [s]
            When it was observed (the filter's time from then on).
        """
        y = z - self.x  # innovation
        P = self.prior()
        K = np.linalg.solve(P + R, P).T  # K = P (P + R)^-1 (P, R symmetric)
        IK = np.eye(len(y)) - K
        self.x = self.x + K @ y  # b += K y
        P = IK @ P @ IK.T + K @ R @ K.T  # P = (I - K) P (I - K)^T + K R K^T: stays symmetric, positive
        self.P = 0.5 * (P + P.T)
        self.unknown[:] = False
        self.t = now_s


class GainFilter:
    """Scalar Kalman filters on the response gain g of each actuator, fills [0] and vents [1].

    A pulse whose model change is d leaves the innovation y = (g_true - g) d + noise in the
    mismatch of its actuator (:meth:`MismatchFilter.predict_pulse` took g as known): a
    measurement of g with H = d. The gain is kept in [0.7, 1.4].

    Parameters
    ----------
    n : int
    sigma0 : float
        Prior standard deviation of a gain never measured.

    Attributes
    ----------
    g : ndarray (2, N)
    V : ndarray (2, N)
        Its variance.
    known : ndarray (2, N) bool
        Measured at least once.
    """

    #: Process noise per update (a gain drifts, and depends on the pulse's size).
    Q = 0.015**2

    def __init__(self, n: int, sigma0: float):
        self.g = np.ones((2, n))
        self.known = np.zeros((2, n), bool)
        self.V = np.full((2, n), sigma0**2)

    @staticmethod
    def row(valve: int) -> int:
        """0 for a fill, 1 for a vent.

        Parameters
        ----------
        valve : int
            ``Valve.INFLATE`` (1) or ``Valve.VENT`` (-1).
        """
        return 0 if valve == Valve.INFLATE else 1

    def of(self, valve: np.ndarray) -> np.ndarray:
        """The gain (N,) each actuator's valve (N,) would act with (a fill's where closed).

        Parameters
        ----------
        valve : ndarray (N,) int
            ``Valve.INFLATE`` (1), ``Valve.VENT`` (-1) or 0 per actuator.
        """
        return np.where(valve == Valve.VENT, self.g[1], self.g[0])

    def known_for(self, valve: np.ndarray) -> np.ndarray:
        """Whether that gain (N,) has been measured.

        Parameters
        ----------
        valve : ndarray (N,) int
            ``Valve.INFLATE`` (1), ``Valve.VENT`` (-1) or 0 (a fill's) per actuator.
        """
        return self.known[np.where(valve == Valve.VENT, 1, 0), np.arange(self.g.shape[1])]

    def fill_gain(self) -> np.ndarray:
        """The measured fill gain (N,), 1 where not measured."""
        return np.where(self.known[0], self.g[0], 1.0)

    def update(self, row: int, j: int, y: float, d: float, P_jj: float, R_jj: float) -> None:
        """Fuse the innovation y [m] of actuator j after a model change d [m] (H = d); its noise
        is the mismatch's P_jj plus the window's R_jj [m^2] (the pulse's share in P counted
        again, on the safe side).

        Parameters
        ----------
        row : int
            0: the fill gain, 1: the vent gain (:meth:`row`).
        j : int
            The actuator (0-based, flat index).
        y : float [m]
            Its innovation in the window after the pulse.
        d : float [m]
            The pulse's model change.
        P_jj : float [m^2]
            The mismatch's variance of actuator j.
        R_jj : float [m^2]
            The window's observation variance of actuator j.
        """
        V = self.V[row, j]
        K = V * d / (V * d * d + P_jj + R_jj)  # K = V H / (H V H + R)
        self.g[row, j] = float(np.clip(self.g[row, j] + K * y, 0.7, 1.4))  # g += K y
        self.V[row, j] = max(V * (1.0 - K * d), 0.0)  # V = (1 - K H) V
        self.known[row, j] = True

    def predict(self, row: int, j: int) -> None:
        """One step of process noise: V += Q.

        Parameters
        ----------
        row : int
            0: the fill gain, 1: the vent gain.
        j : int
            The actuator (0-based, flat index).
        """
        self.V[row, j] += self.Q
