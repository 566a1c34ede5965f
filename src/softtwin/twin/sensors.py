"""Seeded sensor models of the digital twin: the VL53L0X TOF and the BNO055 IMU.

The models take the *true* values (from the lead's kinematics) and return what the sensor
would report. Every random draw comes from a caller-supplied ``numpy.random.Generator``, so a
seed fixes a run exactly.

TOF (VL53L0X), fitted to ``data/peter`` (see docs/twin.md, ``softtwin calibrate``):

- timing: about 7 Hz. Intervals between readings are ``1 / tof_rate_hz`` plus a jitter of
  standard deviation ``tof_jitter_s``. The real intervals take two values, 3.9 ms apart: three
  in four are "long" (0.1431 s), one in four "short" (0.1392 s), so the median rate is 6.99 Hz
  and the mean 7.02 Hz. The model draws that two-point distribution (i.i.d.; the real pattern
  is quasi-periodic, a short interval every 4th-5th reading).
- noise: white Gaussian, sigma = ``tof_sigma_rel`` x distance (2.9 %: 1.4 mm at 49 mm,
  2.2 mm at 73 mm), then rounded to whole millimetres, as the real readings are. (At 85-105
  mm the model-free noise of the responsive files is 2.8-3.6 mm, 3-3.8 %: the VL53L0X gets
  noisier faster than linearly with distance; the proportional model is the README's.)
- outliers: ``tof_outlier_prob`` of the readings taken while the actuator moves get an extra
  error of 3-5 sigma, either sign. The real data show hardly any: model-free residuals have
  no heavy tail (kurtosis ~0; a Student-t fit gives ~40 degrees of freedom); the share of
  3-5 sigma outliers estimated from the excess over a Gaussian is -0.3 +- 0.45 % while the
  valves are open in the step responses and 0.43 +- 0.17 % over the whole stream. The README's
  "1 % while moving" appears only as the residual against an imperfect plant model (model
  error counted as outliers). Default 0.003.
- start-up artefacts (optional, :meth:`TofModel.startup_burst`): a burst of stale readings
  buffered from before the port was opened, a few ms apart, whose first line may be cut.
- out of range: the VL53L0X reports 8190 mm beyond its range (none in the real data).

IMU (BNO055): no real noise recording exists. What the real closed-loop logs do show: roll
and pitch come in steps of 1/16 deg (94 % of the logged values lie on that grid, the BNO055's
Euler LSB), and 15 % of consecutive intermediate readings of a move are identical, which a
white noise above ~0.1 deg would not allow. Defaults: 100 Hz (the BNO055 fusion rate),
``imu_sigma_deg`` = 0.05 white noise per axis, and a constant bias per sensor and axis drawn
once from N(0, ``imu_bias_deg`` = 0.5 deg) (mounting and calibration offset; the real logs
are relative to a calibration pose, so they cannot show it). These are choices, not fits.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, fields

import numpy as np

__all__ = ["SensorParams", "TofModel", "ImuModel", "TOF_OUT_OF_RANGE_MM", "IMU_LSB_DEG"]

#: What the VL53L0X reports beyond its range [mm].
TOF_OUT_OF_RANGE_MM = 8190
#: BNO055 Euler angle resolution: 16 LSB per degree.
IMU_LSB_DEG = 1.0 / 16.0
# Outlier magnitude, in sigmas.
_OUTLIER_MIN_SIGMA = 3.0
_OUTLIER_MAX_SIGMA = 5.0
# Stale burst of the real files: readings ~1 ms apart, then the port resets.
_BURST_INTERVAL_S = 0.001


@dataclass(frozen=True)
class SensorParams:
    """Sensor model parameters (robot TOML table ``[sensors]``, same keys).

    Attributes
    ----------
    tof_rate_hz : float [Hz]
        mean TOF rate: 7.02 (per file 7.019-7.023; 1 / median interval = 6.99).
    tof_jitter_s : float [s]
        standard deviation of the interval between readings: 0.0017 (per file 0.0017-0.0018).
    tof_sigma_rel : float
        noise sigma / distance at rest: 0.029 (step-response files 0.0277 pooled, per file
        0.023-0.031; tof-stream 0.0294 over 770 readings).
    tof_outlier_prob : float
        share of readings taken while moving that are outliers (3-5 sigma): 0.003 (step
        responses while moving -0.3 +- 0.45 %, the whole tof-stream 0.43 +- 0.17 %).
    tof_max_range_mm : float [mm]
        beyond this the sensor reports 8190 (VL53L0X default mode, about 1.2 m).
    tof_stale_readings : float
        stale readings emitted by :meth:`TofModel.startup_burst` when it is not told how
        many (the real files had 0, 36, 53 or 60). 0: no burst.
    imu_rate_hz : float [Hz]
        100 (BNO055 fusion output rate).
    imu_sigma_deg : float [deg]
        white noise per axis: 0.05 (assumed, see module docstring).
    imu_bias_deg : float [deg]
        standard deviation of the constant bias drawn per sensor and axis: 0.5 (assumed).
    """

    tof_rate_hz: float = 7.02
    tof_jitter_s: float = 0.0017
    tof_sigma_rel: float = 0.029
    tof_outlier_prob: float = 0.003
    tof_max_range_mm: float = 1200.0
    tof_stale_readings: float = 0.0
    imu_rate_hz: float = 100.0
    imu_sigma_deg: float = 0.05
    imu_bias_deg: float = 0.5

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
                raise ValueError(f"sensors.{f.name}: must be a finite number >= 0, got {v!r}")
        if self.tof_rate_hz <= 0 or self.imu_rate_hz <= 0:
            raise ValueError("sensors.tof_rate_hz and imu_rate_hz must be > 0")
        if self.tof_outlier_prob > 1:
            raise ValueError(f"sensors.tof_outlier_prob: must be in [0, 1], got {self.tof_outlier_prob}")
        if self.tof_jitter_s * math.sqrt(3) >= 0.5 / self.tof_rate_hz:
            raise ValueError("sensors.tof_jitter_s: too large for the rate (intervals would go negative)")

    @classmethod
    def from_table(cls, table: Mapping[str, float] | None) -> SensorParams:
        """From a robot TOML ``[sensors]`` table (missing keys take the defaults).

        Parameters
        ----------
        table : mapping of str to float, or None
            the table, keys as the attributes (None: all defaults).
        """
        table = dict(table or {})
        known = {f.name for f in fields(cls)}
        bad = sorted(set(table) - known)
        if bad:
            raise ValueError(f"sensors.{bad[0]}: unknown key (known: {', '.join(sorted(known))})")
        num = lambda v: float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else v  # noqa: E731
        return cls(**{k: num(v) for k, v in table.items()})

    def to_table(self) -> dict[str, float]:
        return asdict(self)


class TofModel:
    """VL53L0X time-of-flight sensor.

    Parameters
    ----------
    params : SensorParams
    """

    def __init__(self, params: SensorParams | None = None):
        self.params = SensorParams() if params is None else params

    @property
    def period_s(self) -> float:
        return 1.0 / self.params.tof_rate_hz

    def sample_times(self, t0_s: float, t1_s: float, rng: np.random.Generator) -> np.ndarray:
        """Reading times in [t0_s, t1_s).

        The first reading comes at a uniformly random phase within one period of ``t0_s``;
        intervals are ``1 / tof_rate_hz + tof_jitter_s * j`` with j = +1/sqrt(3) (p = 3/4) or
        -sqrt(3) (p = 1/4): zero mean, unit variance, the two-valued intervals of the data.

        Parameters
        ----------
        t0_s, t1_s : float [s]
            the interval.
        rng : numpy.random.Generator
            draws the phase and the jitter.

        Returns
        -------
        ndarray (k,) [s]
        """
        P = self.period_s
        if t1_s <= t0_s:
            return np.zeros(0)
        n = int(math.ceil((t1_s - t0_s) / P)) + 2
        short = rng.random(n) < 0.25
        j = np.where(short, -math.sqrt(3.0), 1.0 / math.sqrt(3.0))  # E[j] = 0, E[j^2] = 1
        dt = P + self.params.tof_jitter_s * j
        t = t0_s + rng.random() * P + np.concatenate([[0.0], np.cumsum(dt[:-1])])
        while t[-1] < t1_s:  # (never for sane jitter, kept for safety)
            t = np.concatenate([t, [t[-1] + P]])
        return t[t < t1_s]

    def measure(self, true_m: np.ndarray, moving: np.ndarray | bool, rng: np.random.Generator) -> np.ndarray:
        """Readings for true distances.

        Parameters
        ----------
        true_m : ndarray (k,) [m]
            true distance along the sensor's ray.
        moving : ndarray (k,) bool or bool
            the actuator is moving at that reading (outliers occur only then).
        rng : numpy.random.Generator

        Returns
        -------
        ndarray (k,) [m]
            whole millimetres; ``TOF_OUT_OF_RANGE_MM`` / 1000 beyond the range.
        """
        p = self.params
        z = np.asarray(true_m, float)
        moving = np.broadcast_to(np.asarray(moving, bool), z.shape)
        sigma = p.tof_sigma_rel * np.abs(z)  # sigma = 2.9 % of the distance
        noise = sigma * rng.standard_normal(z.shape)
        is_out = moving & (rng.random(z.shape) < p.tof_outlier_prob)
        mag = rng.uniform(_OUTLIER_MIN_SIGMA, _OUTLIER_MAX_SIGMA, z.shape)
        sign = np.where(rng.random(z.shape) < 0.5, -1.0, 1.0)
        noise = np.where(is_out, sign * mag * sigma, noise)
        mm = np.round((z + noise) * 1000.0)  # whole mm, as the real readings
        mm = np.maximum(mm, 1.0)  # 0 is a sentinel, never a distance
        mm = np.where((z * 1000.0 > p.tof_max_range_mm) | ~np.isfinite(z), TOF_OUT_OF_RANGE_MM, mm)
        return mm / 1000.0

    def startup_burst(
        self,
        t0_s: float,
        level_m: float,
        rng: np.random.Generator,
        n: int | None = None,
        truncate_first: bool = True,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Stale readings a host finds buffered when it opens the port (real-file artefact).

        Parameters
        ----------
        t0_s : float [s]
            when the port is opened.
        level_m : float [m]
            distance the sensor saw before (at rest: no outliers).
        rng : numpy.random.Generator
            draws times and noise.
        n : int, optional
            number of stale readings (default ``tof_stale_readings``).
        truncate_first : bool
            the first line was cut mid-number: only its last digit survives (``49`` -> ``9``).

        Returns
        -------
        t_s : ndarray (n,) [s]
            about 1 ms apart.
        readings_m : ndarray (n,) [m]
        """
        n = int(self.params.tof_stale_readings if n is None else n)
        if n <= 0:
            return np.zeros(0), np.zeros(0)
        t = t0_s + _BURST_INTERVAL_S * np.arange(n) + _BURST_INTERVAL_S * rng.random(n)
        t = np.sort(t)
        z = self.measure(np.full(n, level_m), False, rng)
        if truncate_first:
            z[0] = (round(z[0] * 1000.0) % 10) / 1000.0
        return t, z


class ImuModel:
    """BNO055 roll/pitch with white noise, a per-sensor constant bias and 1/16 deg steps.

    Parameters
    ----------
    params : SensorParams
    """

    def __init__(self, params: SensorParams | None = None):
        self.params = SensorParams() if params is None else params

    def sample_times(self, t0_s: float, t1_s: float, rng: np.random.Generator) -> np.ndarray:
        """Reading times in [t0_s, t1_s) at ``imu_rate_hz`` with a random phase, ndarray (k,) [s].

        Parameters
        ----------
        t0_s, t1_s : float [s]
            the interval.
        rng : numpy.random.Generator
            draws the phase.
        """
        P = 1.0 / self.params.imu_rate_hz
        t = t0_s + rng.random() * P + P * np.arange(int(math.ceil((t1_s - t0_s) / P)) + 1)
        return t[t < t1_s]

    def draw_bias(self, n_sensors: int, rng: np.random.Generator) -> np.ndarray:
        """Constant biases, ndarray (n_sensors, 2) [rad]: roll, pitch; N(0, imu_bias_deg).

        Parameters
        ----------
        n_sensors : int
            number of IMUs.
        rng : numpy.random.Generator
            draws the biases.
        """
        return np.deg2rad(self.params.imu_bias_deg) * rng.standard_normal((n_sensors, 2))

    def measure(
        self,
        roll_rad: np.ndarray,
        pitch_rad: np.ndarray,
        rng: np.random.Generator,
        bias: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Readings for the true roll and pitch.

        Parameters
        ----------
        roll_rad, pitch_rad : ndarray (..., n) [rad]
            true angles; the last axis indexes sensors.
        rng : numpy.random.Generator
        bias : ndarray (n, 2) [rad], optional
            from :meth:`draw_bias` (fixed for a sensor's life); None: no bias.

        Returns
        -------
        roll, pitch : ndarray (..., n) [rad], in steps of 1/16 deg.
        """
        r = np.asarray(roll_rad, float)
        q = np.asarray(pitch_rad, float)
        s = np.deg2rad(self.params.imu_sigma_deg)
        br: float | np.ndarray = 0.0
        bq: float | np.ndarray = 0.0
        if bias is not None:
            b = np.asarray(bias, float)
            br, bq = b[..., 0], b[..., 1]
        lsb = np.deg2rad(IMU_LSB_DEG)
        roll = np.round((r + br + s * rng.standard_normal(r.shape)) / lsb) * lsb
        pitch = np.round((q + bq + s * rng.standard_normal(q.shape)) / lsb) * lsb
        return roll, pitch
