"""Filters for the time-of-flight height readings.

Two scalar Kalman filters on a random-walk height model, x_k = x_{k-1} + w, z_k = x_k + v:

:class:`KalmanFilter`
    The paper's, exactly: Q = 0.01 and R = 0.40 (mm^2) per sample, whatever the time between
    samples. Its R is far below the real noise variance (5-9 mm^2 on PETER), so it trusts its model
    and lags: about 2 s to 90 % of a step.
:class:`GatedKalmanFilter`
    What the data ask for: process noise per second (irregular and missing samples predict
    correctly), measurement noise that grows with the reading (sigma = 2.95 % of it, measured),
    and innovation gating that rejects isolated outliers but follows a real step: a second
    consecutive rejection on the same side is taken as a step and the filter re-initialises there.

Both work in metres (SI) and expose ``x``, ``P``, ``Q``, ``R`` under the usual names.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

MM2 = 1e-6  # m^2 per mm^2

ACCEPTED = "accepted"
REJECTED = "rejected"
STEP = "step"
INITIALISED = "initialised"


class KalmanFilter:
    """The paper's scalar random-walk Kalman filter.

    Parameters
    ----------
    Q : float [m^2]
        Process noise added at every prediction (paper: 0.01 mm^2).
    R : float [m^2]
        Measurement noise variance (paper: 0.40 mm^2).
    P0 : float [m^2]
        Variance after the first reading (which initialises x).
    """

    def __init__(self, Q: float = 0.01 * MM2, R: float = 0.40 * MM2, P0: float = 1.0 * MM2):
        self.Q, self.R, self.P0 = Q, R, P0
        self.x = math.nan
        self.P = math.inf

    @property
    def initialised(self) -> bool:
        return self.P != math.inf

    def reset(self) -> None:
        self.x, self.P = math.nan, math.inf

    def predict(self, dt: float | None = None) -> None:
        """x = x, P = P + Q (one step per sample, as in the paper).

        Parameters
        ----------
        dt : float or None [s]
            Time since the last sample; ignored.
        """
        self.P += self.Q

    def update(self, z: float, t: float | None = None) -> str:
        """Fuse one reading; returns ``initialised`` or ``accepted``.

        Parameters
        ----------
        z : float [m]
            The reading.
        t : float or None [s]
            Its time; ignored (the paper's filter steps once per sample).
        """
        if not self.initialised:
            self.x, self.P = z, self.P0
            return INITIALISED
        self.predict()
        K = self.P / (self.P + self.R)  # K = P / (P + R)
        self.x += K * (z - self.x)  # x = x + K (z - x)
        self.P *= 1.0 - K  # P = (1 - K) P
        return ACCEPTED


@dataclass
class GatedKalmanFilter:
    """Random-walk Kalman filter with reading-proportional noise and outlier gating.

    Parameters
    ----------
    q : float [m^2/s]
        Process noise density: P grows by q dt between samples.
    sigma_rel : float
        Measurement sigma as a fraction of the height (2.95 % measured on PETER).
    sigma_min : float [m]
        Floor of the measurement sigma (whole-mm readings: 1 mm / sqrt(12)).
    gate : float
        Innovations beyond ``gate`` standard deviations are rejected.
    step_after : int
        This many consecutive rejections on the same side are a real step: re-initialise.
    """

    q: float = 21.0 * MM2
    sigma_rel: float = 0.0295
    sigma_min: float = 0.29e-3
    gate: float = 3.0
    step_after: int = 2

    def __post_init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        self.x = math.nan
        self.P = math.inf
        self.t = math.nan
        self._rejected = 0
        self._side = 0
        self._sum = 0.0
        self.rejections = 0

    @property
    def initialised(self) -> bool:
        return self.P != math.inf

    def R_of(self, x: float) -> float:
        """Measurement variance at a height: R = max(sigma_rel x, sigma_min)^2 [m^2].

        Parameters
        ----------
        x : float [m]
            The height.
        """
        s = max(self.sigma_rel * abs(x), self.sigma_min)
        return s * s

    @property
    def R(self) -> float:
        return self.R_of(self.x) if self.initialised else math.nan

    def predict(self, dt: float) -> None:
        """x = x, P = P + q dt.

        Parameters
        ----------
        dt : float [s]
            Time since the last sample; none added when not positive.
        """
        if dt > 0:
            self.P += self.q * dt

    def update(self, z: float, t: float) -> str:
        """Fuse one reading; returns what was done with it (accepted, rejected, step, initialised).

        Parameters
        ----------
        z : float [m]
            The reading.
        t : float [s]
            Its sample time.
        """
        if not self.initialised:
            self.x, self.P, self.t = z, self.R_of(z), t
            return INITIALISED
        self.predict(t - self.t)
        self.t = t
        nu = z - self.x  # innovation
        R = self.R_of(self.x)
        S = self.P + R
        if nu * nu > self.gate * self.gate * S:
            side = 1 if nu > 0 else -1
            if side == self._side:
                self._rejected += 1
                self._sum += z
            else:
                self._rejected, self._sum = 1, z
            self._side = side
            self.rejections += 1
            if self._rejected >= self.step_after:
                # rejections in a row on the same side: a real step, not an outlier; restart
                # from the mean of the rejected readings (one raw reading is too noisy)
                self.x = self._sum / self._rejected
                self.P = R / self._rejected
                self._rejected, self._side, self._sum = 0, 0, 0.0
                return STEP
            return REJECTED
        self._rejected, self._side, self._sum = 0, 0, 0.0
        K = self.P / S  # K = P / (P + R)
        self.x += K * nu  # x = x + K nu
        self.P *= 1.0 - K  # P = (1 - K) P
        return ACCEPTED


__all__ = ["ACCEPTED", "GatedKalmanFilter", "INITIALISED", "KalmanFilter", "MM2", "REJECTED", "STEP"]
