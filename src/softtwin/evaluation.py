"""Observer evaluation: trajectories, ground truth, and the paper's error table.

The paper's experiment samples the observer every 100 ms for a minute against motion capture and
reports, per axis X and Y and "Global", MAE, RMSE, standard deviation, maximum, Q1 and Q3 in mm.
Its figures pin the definitions down: Global RMSE^2 = X RMSE^2 + Y RMSE^2 (4.68^2 = 3.04^2 +
3.56^2), so "Global" is the horizontal error sqrt(e_x^2 + e_y^2); and Global std^2 = RMSE^2 -
MAE^2 (2.54^2 = 4.68^2 - 3.93^2), so the std is that of the error itself (signed on an axis, the
norm for Global). Q1, Q3 and the maximum are of absolute errors. We add two rows the paper does
not have: Z and 3D (the norm of the whole error vector).
"""

from __future__ import annotations

import numpy as np

from softtwin.model import kinematics as kin

TABLE_ROWS = ("X", "Y", "Global", "Z", "3D")
TABLE_KEYS = ("mae", "rmse", "std", "max", "q1", "q3")


def error_table(estimate, truth) -> dict[str, dict[str, float]]:
    """The paper's error table.

    Parameters
    ----------
    estimate, truth : ndarray (T, 3) [m]
        Observed and true positions at the same instants.

    Returns
    -------
    dict
        ``{"X": {"mae": ..., "rmse": ..., "std": ..., "max": ..., "q1": ..., "q3": ...}, "Y": ...,
        "Global": ..., "Z": ..., "3D": ...}`` in mm.
    """
    e = (np.asarray(estimate, dtype=float) - np.asarray(truth, dtype=float)) * 1e3
    errors = {
        "X": e[:, 0],
        "Y": e[:, 1],
        "Global": np.hypot(e[:, 0], e[:, 1]),
        "Z": e[:, 2],
        "3D": np.linalg.norm(e, axis=1),
    }
    out = {}
    for row, err in errors.items():
        a = np.abs(err)
        out[row] = {
            "mae": float(a.mean()),
            "rmse": float(np.sqrt(np.mean(err**2))),
            "std": float(err.std()),
            "max": float(a.max()),
            "q1": float(np.percentile(a, 25)),
            "q3": float(np.percentile(a, 75)),
        }
    return out


def format_table(table: dict, robot_length_m: float | None = None) -> str:
    """The error table as text, in mm (and in % of the robot length when given).

    Parameters
    ----------
    table : dict
        What :func:`error_table` returned.
    robot_length_m : float, optional [m]
        The robot's length: adds the Global MAE in % of it.
    """
    head = f"{'':8s}" + "".join(f"{k.upper():>9s}" for k in TABLE_KEYS)
    lines = [head]
    for row in TABLE_ROWS:
        if row in table:
            lines.append(f"{row:8s}" + "".join(f"{table[row][k]:9.2f}" for k in TABLE_KEYS))
    if robot_length_m:
        L = robot_length_m * 1e3
        lines.append(f"(mm; robot length {L:.1f} mm: Global MAE = {100 * table['Global']['mae'] / L:.2f} %)")
    return "\n".join(lines)


def lengths_trajectory(
    geo: kin.Geometry, t, seed: int = 0, reach: float = 0.95, rest_s: float = 0.0, ramp_s: float = 2.0
):
    """A smooth trajectory of actuator lengths that sweeps the workspace out to its boundary.

    Each actuator follows a sum of three sinusoids (periods 6-40 s, random phases) scaled so that
    it spans ``reach`` of its [length_min, length_max] range. With ``rest_s`` > 0 the robot first
    rests straight (every actuator at length_min, vented) for ``rest_s`` and then blends into
    the motion over ``ramp_s`` (a smoothstep).

    Parameters
    ----------
    geo : kinematics.Geometry
        The robot (its actuators' length limits).
    t : ndarray (T,) [s]
        Sample times.
    seed : int
        Seed of the periods, phases and weights.
    reach : float
        Fraction of each actuator's range spanned (1: out to its limits).
    rest_s : float [s]
        Rest straight this long first (0: no rest).
    ramp_s : float [s]
        Blend from rest into the motion over this long.

    Returns
    -------
    ndarray (T, N) [m]
    """
    rng = np.random.default_rng(seed)
    t = np.asarray(t, dtype=float)
    N = geo.n_actuators
    periods = rng.uniform(6.0, 40.0, (3, N))
    phases = rng.uniform(0, 2 * np.pi, (3, N))
    weights = rng.uniform(0.5, 1.0, (3, N))
    u = np.sum(
        weights[:, None, :] * np.sin(2 * np.pi * t[None, :, None] / periods[:, None, :] + phases[:, None, :]), axis=0
    )
    u = u / np.sum(weights, axis=0)  # in [-1, 1]
    u = u / max(np.max(np.abs(u)), 1e-12)
    lo, hi = geo.flat_limits()
    mid, half = (lo + hi) / 2, (hi - lo) / 2
    L = mid + reach * half * u
    if rest_s > 0:
        x = np.clip((t - rest_s) / ramp_s, 0.0, 1.0)[:, None]
        w = x * x * (3 - 2 * x)  # smoothstep from rest to the motion
        L = lo + w * (L - lo)
    return L


__all__ = ["TABLE_KEYS", "TABLE_ROWS", "error_table", "format_table", "lengths_trajectory"]


# --- TOF filters on the real step responses ---------------------------------------------------


def run_filter(filt, t, z) -> np.ndarray:
    """Filtered values after each reading.

    Parameters
    ----------
    filt : KalmanFilter or GatedKalmanFilter
    t, z : ndarray (K,) [s, m]
    """
    out = np.empty(len(z))
    for k, (tk, zk) in enumerate(zip(np.asarray(t, float).tolist(), np.asarray(z, float).tolist())):
        filt.update(zk, tk)
        out[k] = filt.x
    return out


def zero_phase_reference(t, z, cutoff_hz: float = 0.6) -> np.ndarray:
    """Zero-phase low-pass of the raw readings: 2nd-order Butterworth run forwards and backwards.

    The cutoff keeps PETER's fastest real motion (a fill with tau_in = 0.93 s, -3 dB at 0.17 Hz)
    and removes most of the sensor noise (white up to 3.5 Hz at 7 Hz sampling).

    Parameters
    ----------
    t : ndarray (K,) [s]
        Reading times (about evenly spaced: the median spacing sets the rate).
    z : ndarray (K,) [m]
        Readings.
    cutoff_hz : float [Hz]
        -3 dB frequency of each pass.
    """
    from scipy.signal import butter, filtfilt

    fs = 1.0 / np.median(np.diff(t))
    b, a = butter(2, cutoff_hz, fs=fs)
    return filtfilt(b, a, z)


def step_lags(t, reference, filtered, starts, min_step: float = 4e-3) -> list[float]:
    """Lag to 90 % of each step [s]: when the filter crosses 90 % of the step, minus when the
    reference does. A step starts at a command time and ends at the reference's extremum before
    the next command; steps smaller than ``min_step`` [m] are ignored. A filter that has not
    crossed by the next command scores the whole wait (a lower bound of its lag).

    Parameters
    ----------
    t : ndarray (K,) [s]
        Reading times.
    reference, filtered : ndarray (K,) [m]
        The zero-phase reference and the filter's output at ``t``.
    starts : array_like [s]
        Command (step start) times.
    min_step : float [m]
        Smaller steps are ignored.
    """
    lags: list[float] = []
    starts = np.sort(np.asarray(starts, dtype=float))
    ends = np.append(starts[1:], t[-1])
    for s0, s1 in zip(starts, ends):
        before = (t >= s0 - 1.0) & (t < s0)
        during = (t >= s0) & (t < s1)
        if before.sum() < 2 or during.sum() < 3:
            continue
        y0 = np.median(reference[before])
        seg_t, seg_r, seg_f = t[during], reference[during], filtered[during]
        j = int(np.argmax(np.abs(seg_r - y0)))
        step = seg_r[j] - y0
        if abs(step) < min_step:
            continue
        level = y0 + 0.9 * step
        past = (seg_r - level) * np.sign(step) >= 0
        past_f = (seg_f - level) * np.sign(step) >= 0
        if not past.any():
            continue
        # a filter that never gets there before the next command scores the whole wait (a bound)
        t_f = seg_t[np.argmax(past_f)] if past_f.any() else seg_t[-1]
        lags.append(float(t_f - seg_t[np.argmax(past)]))
    return lags


def compare_filters(logs, filters: dict) -> dict:
    """RMS against the zero-phase reference and lag to 90 % of a step, per file and overall.

    Parameters
    ----------
    logs : list of peterdata.StepResponseLog
    filters : dict name -> callable returning a fresh filter

    Returns
    -------
    dict
        ``{"files": {file: {name: {"rms_mm", "lag90_s"}}}, "overall": {name: {"rms_mm",
        "lag90_s", "steps"}}}``; "raw" is the unfiltered readings. Overall RMS pools every
        sample; overall lag is the median over every step.
    """
    names = ["raw", *filters]
    sq: dict[str, list[np.ndarray]] = {n: [] for n in names}
    lags: dict[str, list[float]] = {n: [] for n in names}
    files: dict[str, dict[str, dict[str, float]]] = {}
    for log in logs:
        live = log.live
        t, z = log.t_s[live], log.tof_m[live]
        if len(t) < 20:
            continue
        ref = zero_phase_reference(t, z)
        outs = {"raw": z, **{n: run_filter(make(), t, z) for n, make in filters.items()}}
        files[log.name] = {}
        for n, y in outs.items():
            e2 = (y - ref) ** 2
            sq[n].append(e2)
            ls = step_lags(t, ref, y, log.inflate_start_s)
            lags[n] += ls
            files[log.name][n] = {
                "rms_mm": float(np.sqrt(e2.mean()) * 1e3),
                "lag90_s": float(np.median(ls)) if ls else float("nan"),
            }
    overall = {
        n: {
            "rms_mm": float(np.sqrt(np.concatenate(sq[n]).mean()) * 1e3),
            "lag90_s": float(np.median(lags[n])) if lags[n] else float("nan"),
            "steps": len(lags[n]),
        }
        for n in names
    }
    return {"files": files, "overall": overall}


# --- a noisy robot that is richer than the observers' model ----------------------------------


def synthetic_run(robot, duration_s: float = 60.0, seed: int = 0, skew=None, reach: float = 0.95, rest_s: float = 2.0):
    """Sensor log and ground truth of a robot following :func:`lengths_trajectory`.

    The robot rests straight for ``rest_s`` (its calibration pose), then moves.
    Ground truth: variable curvature (``twin.curvature_skew`` of the robot, or ``skew``); sensors:
    the twin's models (``softtwin.twin.sensors``: TOF at its own ~7 Hz sample times with
    reading-proportional noise, outliers while moving and whole-mm readings; IMU at 100 Hz with
    noise, 1/16 deg steps and a constant bias per sensor), all from one seed.

    Parameters
    ----------
    robot : Robot
        The description (its ``sensors`` and ``twin`` tables).
    duration_s : float [s]
        Length of the run.
    seed : int
        Seed of the trajectory and of the sensor noise.
    skew : float, optional
        Curvature skew of the ground truth (default: the robot's ``twin.curvature_skew``).
    reach : float
        Fraction of each actuator's range spanned (see :func:`lengths_trajectory`).
    rest_s : float [s]
        Rest straight this long first.

    Returns
    -------
    t : ndarray (T,) [s]
        Row times: every IMU and TOF sample time, sorted.
    tof, roll, pitch : ndarray (T, M) [m, rad, rad]
        NaN where that sensor has no reading at that time.
    truth : kinematics.Pose
        True pose at every row time.
    """
    from softtwin.twin.sensors import ImuModel, SensorParams, TofModel

    geo = kin.Geometry.of(robot)
    M = geo.n_modules
    rng = np.random.default_rng(seed)
    params = SensorParams.from_table(robot.table("sensors"))
    tof_model, imu_model = TofModel(params), ImuModel(params)
    t_imu = imu_model.sample_times(0.0, duration_s, rng)
    t_tof = [tof_model.sample_times(0.0, duration_s, rng) for _ in range(M)]
    t = np.unique(np.concatenate([t_imu, *t_tof]))
    skew = robot.table("twin")["curvature_skew"] if skew is None else skew
    lengths = lengths_trajectory(geo, t, seed, reach, rest_s)
    truth = kin.fk_lengths(geo, lengths, skew)
    tof_true, roll_true, pitch_true = kin.sensor_readings(geo, truth)
    speed = np.abs(np.gradient(lengths, t, axis=0))  # actuator speeds [m/s]
    tof = np.full((len(t), M), np.nan)
    for i in range(M):
        rows = np.searchsorted(t, t_tof[i])
        moving = speed[rows, geo.offsets[i] : geo.offsets[i + 1]].max(axis=1) > 1e-3
        tof[rows, i] = tof_model.measure(tof_true[rows, i], moving, rng)
    rows = np.searchsorted(t, t_imu)
    roll = np.full((len(t), M), np.nan)
    pitch = np.full((len(t), M), np.nan)
    roll[rows], pitch[rows] = imu_model.measure(roll_true[rows], pitch_true[rows], rng, imu_model.draw_bias(M, rng))
    return t, tof, roll, pitch, truth


def observer_accuracy(
    robot,
    observer: str,
    duration_s: float = 60.0,
    period_s: float = 0.1,
    seed: int = 0,
    settle_s: float = 2.0,
    tare_s: float = 1.5,
):
    """The paper's experiment on :func:`synthetic_run`: the tip every ``period_s`` after ``settle_s``.

    The observer tares its IMUs on the first ``tare_s`` (the robot rests straight for 2 s).

    Parameters
    ----------
    robot : Robot
        The description.
    observer : str
        A name of :data:`softtwin.estimation.observers.OBSERVERS`.
    duration_s : float [s]
        Length of the run.
    period_s : float [s]
        Time between evaluated samples.
    seed : int
        Seed of the run (see :func:`synthetic_run`).
    settle_s : float [s]
        First evaluated instant.
    tare_s : float [s]
        IMU calibration window at the start (0: none).

    Returns
    -------
    table : dict
        :func:`error_table` of the tip.
    samples : int
    """
    from softtwin.estimation.observers import make_observer

    t, tof, roll, pitch, truth = synthetic_run(robot, duration_s, seed)
    pose, _ = make_observer(observer, robot, tare_s).observe(t, tof, roll, pitch)
    instants = np.arange(settle_s, duration_s, period_s)
    rows = np.searchsorted(t, instants, side="right") - 1  # the estimate in force at each instant
    return error_table(pose.p_tip[rows], truth.p_tip[rows]), len(rows)
