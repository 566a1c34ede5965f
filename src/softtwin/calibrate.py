"""``softtwin calibrate``: fit the actuator plant and the TOF model to logs, print TOML.

Inputs
------
``--format peter`` (default for ``*_length-time.csv``): the real PETER step-response files,
read with :mod:`softtwin.peterdata` (stale readings dropped, command timeline reconstructed).

``--format softtwin``: our own single-actuator bench log, CSV with a header::

    t_s,valve,tof_mm
    0.000,0,
    0.141,,82
    9.000,1,
    10.000,0,

- ``t_s``: seconds, non-decreasing.
- ``valve``: the valve state commanded from this time on: -1 vent, 0 closed, 1 inflate;
  empty = unchanged (``valve_0`` is accepted as the column name too).
- ``tof_mm``: a TOF reading taken at this time (mm), empty = none.
- lines starting with ``#`` are comments. Bad lines are skipped and reported with their
  line number; a bad header refuses the file. :func:`write_softtwin_csv` writes this format.

Procedure
---------
1. Logs (:func:`prepare_peter_log`, :func:`load_softtwin_csv`): files whose actuator did
   not respond to its fills (no rise above the noise) and files without fills are used for
   the TOF noise only. A jump that no command explains (the unlogged manual push at 131.9 s
   in 12-58-57) ends the part used for the actuator: the state after it is unknown.
2. TOF (:func:`fit_tof`): rate and interval jitter from the reading intervals;
   ``tof_sigma_rel`` from the readings at rest before the first command (quantisation of
   whole mm removed); the outlier share from leave-one-out residuals of a local quadratic
   (model-free), as the excess over a Gaussian beyond 3 sigma.
3. Fill shapes (optional, ``--format camera``): ``tau_in_s`` from camera-tracked fills,
   which resolve a fill's curvature far better than a 7 Hz TOF with 3 mm noise; it is then
   held in stage 4. (Diagnostic: bare exponentials on the vent segments alone, the kind of
   fit behind the README's tau_out = 1.4 s, are reported beside.)
4. Trajectory: S, tau_in, tau_out, creep, set and dead time (+ each log's rest level) by
   robust least squares of the replayed plant against every used reading, weighted by
   1 / (sigma_rel z), Jacobian by finite differences evaluated as one vectorised replay.
   ``tau_first_cycle_s`` is held (not identifiable within a log). Per-log fits (creep and
   dead time held at the joint values) give the ranges; a parameter a log cannot determine
   (relative standard error > 50 %) is left out of the range. Standard errors are inflated
   for the residuals' autocorrelation.

What the real files give (docs/twin.md; the defaults of ActuatorParams and SensorParams):
S 36.0 mm, tau_in 0.94 s (camera), tau_out 2.4 s, creep 0.20 / 1.6 s, set 7.6 mm, dead time
0.075 s; TOF 7.02 Hz, sigma 2.8-2.9 %, no measurable outliers. Plant RMS 3.36 mm against the
readings of the responsive files, the upstream linear model 10.4 mm.
"""

from __future__ import annotations

import argparse
import csv
import io
import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from softtwin.model.actuator import ActuatorParams, Valve, linear_model_mm, replay
from softtwin.peterdata import CameraHeights, LineIssue, StepResponseLog, load_camera_heights, load_step_response
from softtwin.serial.protocol import VENT_RATIO
from softtwin.twin.sensors import SensorParams

__all__ = [
    "PreparedLog",
    "TofFit",
    "ActuatorFit",
    "Calibration",
    "prepare_peter_log",
    "load_softtwin_csv",
    "write_softtwin_csv",
    "pulses_from_valves",
    "fit_tof",
    "fit_vents",
    "fit_fill_shapes",
    "fit_actuator",
    "replay_log",
    "compare_models",
    "calibrate",
    "format_toml",
    "simulate_log",
    "protocol_pulses",
    "plot_calibration",
    "build_parser",
    "register",
    "main",
]

MM = 1e-3
_FREE_DEFAULT = (
    "stroke_mm",
    "tau_in_s",
    "tau_out_s",
    "creep_fraction",
    "tau_creep_s",
    "first_cycle_offset_mm",
    "dead_time_s",
)
_BOUNDS = {
    "stroke_mm": (3.0, 150.0),
    "tau_in_s": (0.05, 10.0),
    "tau_out_s": (0.05, 20.0),
    "creep_fraction": (0.0, 0.8),
    "tau_creep_s": (0.2, 60.0),
    "first_cycle_offset_mm": (0.0, 60.0),
    "tau_first_cycle_s": (5.0, 3600.0),
    "dead_time_s": (0.0, 0.5),
}
_NO_BURST = 1e6  # mm: fits must never trip the burst logic


# ---------------------------------------------------------------------------------------
# logs
# ---------------------------------------------------------------------------------------


@dataclass
class PreparedLog:
    """One actuator's log, ready for fitting.

    Attributes
    ----------
    name : str
    t_s : ndarray (k,) [s]
        reading times (live readings only).
    tof_m : ndarray (k,) [m]
    pulses : list of (start_s, valve, duration_s)
    fit : ndarray (k,) bool
        readings used for the actuator fit.
    rest : ndarray (k,) bool
        readings at rest before the first command (for the noise).
    responsive : bool
        the log shows the actuator responding to its fills (else: noise only).
    cumulative_inflation_s : ndarray (k,) [s] or None
        the upstream running sum (for the linear model), where the format has it.
    notes : list of str
    issues : list of LineIssue
    """

    name: str
    t_s: np.ndarray
    tof_m: np.ndarray
    pulses: list
    fit: np.ndarray
    rest: np.ndarray
    responsive: bool
    cumulative_inflation_s: np.ndarray | None = None
    notes: list = field(default_factory=list)
    issues: list = field(default_factory=list)

    @property
    def n_fills(self) -> int:
        return sum(1 for _, v, _ in self.pulses if v == Valve.INFLATE)

    def open_mask(self, t_s: np.ndarray, dead_s: float = 0.0, after_s: float = 0.0) -> np.ndarray:
        """Mask (k,) bool: a valve was open at t (shifted by dead_s, extended by after_s).

        Parameters
        ----------
        t_s : ndarray (k,) [s]
            Times asked about.
        dead_s : float [s]
            Shift of every pulse (the plant's dead time; negative: earlier).
        after_s : float [s]
            Extension of every pulse past its end.
        """
        m = np.zeros(np.shape(t_s), bool)
        for t0, v, d in self.pulses:
            m |= (t_s >= t0 + dead_s) & (t_s < t0 + d + dead_s + after_s)
        return m


def _rest_mask(t: np.ndarray, pulses: list) -> np.ndarray:
    """Readings before the first command (0.2 s margin for the dead time)."""
    first = min((p[0] for p in pulses), default=math.inf)
    return t < first - 0.2


def _median3(z: np.ndarray) -> np.ndarray:
    if z.size < 3:
        return z.copy()
    m = np.median(np.stack([z[:-2], z[1:-1], z[2:]]), axis=0)
    return np.concatenate([[z[0]], m, [z[-1]]])


def _unexplained_jumps(log: PreparedLog, sigma_rel: float, lag: int = 3, hold: int = 6) -> list[int]:
    """Indices where the reading jumps while no valve is (or was just) open.

    A 3-sample running median removes single outliers; a jump must exceed 15 mm and
    6 sigma over ``lag`` readings and still be there ``hold`` readings later.
    """
    t, z = log.t_s, log.tof_m
    if t.size < hold + 2:
        return []
    m3 = _median3(z)
    busy = log.open_mask(t, -0.5, 1.5)  # fills rise and vents fall inside these windows
    thr = np.maximum(0.015, 6 * sigma_rel * z)
    out = []
    for i in range(t.size - hold):
        j1, j2 = m3[i + lag] - m3[i], m3[i + hold] - m3[i]
        if abs(j1) > thr[i] and abs(j2) > thr[i] and np.sign(j1) == np.sign(j2):
            if not busy[i : i + hold + 1].any():
                out.append(i)
    return out


def _fill_rises(log: PreparedLog) -> list[float]:
    """Observed rise after each fill of >= 0.3 s: median after minus median before [m]."""
    t, z = log.t_s, log.tof_m
    rises = []
    for t0, v, d in log.pulses:
        if v != Valve.INFLATE or d < 0.3:
            continue
        before = z[(t >= t0 - 1.0) & (t < t0)]
        after = z[(t >= t0 + d) & (t < t0 + d + 1.0)]
        if before.size >= 3 and after.size >= 3:
            rises.append(float(np.median(after) - np.median(before)))
    return rises


def prepare_peter_log(log: StepResponseLog, sigma_rel: float = 0.029) -> PreparedLog:
    """A PETER step-response file as a :class:`PreparedLog` (stale readings dropped).

    Parameters
    ----------
    log : StepResponseLog
        As :func:`softtwin.peterdata.load_step_response` read it.
    sigma_rel : float
        TOF noise / reading, to tell a real response and a jump from noise.
    """
    live = log.live
    t, z = log.t_s[live], log.tof_m[live]
    pulses = log.commands()
    pl = PreparedLog(
        name=log.name,
        t_s=t,
        tof_m=z,
        pulses=pulses,
        fit=np.ones(t.size, bool),
        rest=_rest_mask(t, pulses),
        responsive=True,
        cumulative_inflation_s=log.cumulative_inflation_s[live],
        issues=list(log.issues),
    )
    if int((~live).sum()):
        pl.notes.append(f"{int((~live).sum())} stale readings dropped")
    _check_responsive(pl, sigma_rel)
    return pl


def _check_responsive(pl: PreparedLog, sigma_rel: float) -> None:
    if pl.n_fills == 0:
        pl.responsive = False
        pl.fit[:] = False
        pl.notes.append("no fill commands: TOF noise only")
        return
    rises = _fill_rises(pl)
    level = float(np.median(pl.tof_m)) if pl.tof_m.size else 0.0
    if rises and np.median(rises) < max(0.003, 2 * sigma_rel * level):
        pl.responsive = False
        pl.fit[:] = False
        pl.notes.append(
            f"the actuator did not respond to its {pl.n_fills} fills (median rise {np.median(rises) * 1e3:.1f} mm): "
            "no air supply? TOF noise only"
        )
        return
    jumps = _unexplained_jumps(pl, sigma_rel)
    if jumps:
        i = jumps[0]
        cut = pl.t_s[i] - 0.5
        pl.fit &= pl.t_s < cut
        pl.notes.append(
            f"unexplained jump of {(_median3(pl.tof_m)[i + 3] - _median3(pl.tof_m)[i]) * 1e3:+.0f} mm at "
            f"{pl.t_s[i]:.1f} s with every valve closed (an unlogged push?): readings from {cut:.1f} s on not used "
            "for the actuator"
        )


def pulses_from_valves(t_s: np.ndarray, valve: np.ndarray) -> list[tuple[float, int, float]]:
    """Runs of a non-zero commanded valve state as pulses (start_s, valve, duration_s).

    Parameters
    ----------
    t_s : ndarray (k,) [s]
        Times of the valve states (the last one ends the last run).
    valve : ndarray (k,) int
        Commanded state from each time on: -1 vent, 0 closed, 1 inflate.
    """
    pulses = []
    cur, start = 0, 0.0
    for ti, v in zip(np.asarray(t_s, float), np.asarray(valve, int)):
        if v != cur:
            if cur != 0:
                pulses.append((start, cur, float(ti - start)))
            cur, start = int(v), float(ti)
    if cur != 0 and len(t_s):
        pulses.append((start, cur, float(t_s[-1] - start)))
    return pulses


def load_softtwin_csv(path: str | Path, sigma_rel: float = 0.029) -> PreparedLog:
    """Read our bench log (``t_s,valve,tof_mm``, see the module docstring).

    Raises ValueError for a bad header; bad lines are skipped and listed in ``issues``.

    Parameters
    ----------
    path : str or Path
        The CSV file.
    sigma_rel : float
        TOF noise / reading, to tell a real response and a jump from noise.
    """
    path = Path(path)
    text = path.read_bytes().decode("utf-8-sig", errors="replace")
    lines = text.splitlines()
    issues: list[LineIssue] = []
    header = None
    hline = 0
    for n, line in enumerate(lines, start=1):
        if line.strip() and not line.lstrip().startswith("#"):
            header = [h.strip() for h in line.split(",")]
            hline = n
            break
    if header is None:
        raise ValueError(f"{path}: empty file, expected the header t_s,valve,tof_mm")
    names = {"valve_0": "valve"}
    cols = [names.get(h, h) for h in header]
    need = ["t_s", "valve", "tof_mm"]
    for c in need:
        if c not in cols:
            raise ValueError(f"{path}:{hline}: header must have columns t_s,valve,tof_mm, got {','.join(header)}")
    extra = [c for c in cols if c not in need]
    if extra:
        raise ValueError(f"{path}:{hline}: unknown column {extra[0]!r} (expected t_s,valve,tof_mm)")
    it, iv, iz = (cols.index(c) for c in need)
    tv, vv, tz, zz = [], [], [], []
    last_t = -math.inf
    for n in range(hline + 1, len(lines) + 1):
        raw = lines[n - 1]
        if not raw.strip() or raw.lstrip().startswith("#"):
            continue
        cells = [c.strip() for c in raw.split(",")]
        if len(cells) != len(cols):
            issues.append(LineIssue(n, raw[:80], f"expected {len(cols)} cells, got {len(cells)}"))
            continue
        try:
            t = float(cells[it])
            vf = float(cells[iv]) if cells[iv] else None
            z = float(cells[iz]) if cells[iz] else None
        except ValueError:
            issues.append(LineIssue(n, raw[:80], "non-numeric cell"))
            continue
        if (
            not math.isfinite(t)
            or (z is not None and not math.isfinite(z))
            or (vf is not None and not math.isfinite(vf))
        ):
            issues.append(LineIssue(n, raw[:80], "non-finite value"))
            continue
        v = int(vf) if vf is not None and vf == int(vf) else (None if vf is None else 99)
        if t < last_t:
            issues.append(LineIssue(n, raw[:80], f"time goes backwards ({t} < {last_t})"))
            continue
        if v is not None and v not in (-1, 0, 1):
            issues.append(LineIssue(n, raw[:80], f"valve must be -1, 0 or 1, got {cells[iv]}"))
            continue
        if z is not None and (z <= 0 or z in (8190, 8191)):
            issues.append(LineIssue(n, raw[:80], f"TOF sentinel / out-of-range value {cells[iz]}"))
            z = None
        last_t = t
        if v is not None:
            tv.append(t)
            vv.append(v)
        if z is not None:
            tz.append(t)
            zz.append(z)
    t_read = np.asarray(tz, float)
    pulses = pulses_from_valves(np.asarray(tv + [last_t]), np.asarray(vv + [0], int)) if tv else []
    pl = PreparedLog(
        name=path.name,
        t_s=t_read,
        tof_m=np.asarray(zz, float) * MM,
        pulses=pulses,
        fit=np.ones(t_read.size, bool),
        rest=_rest_mask(t_read, pulses),
        responsive=True,
        issues=issues,
    )
    _check_responsive(pl, sigma_rel)
    return pl


def write_softtwin_csv(path: str | Path | io.TextIOBase, t_s, valve, tof_m) -> None:
    """Write a bench log: valve changes and TOF readings merged in time order.

    Parameters
    ----------
    path : str or Path or io.TextIOBase
        The file, or an open text stream.
    t_s : ndarray (k,) [s]
        reading times.
    valve : list of (t_s, state)
        valve state changes.
    tof_m : ndarray (k,) [m]
    """
    rows: list[tuple[float, int | None, float | None]] = [(float(t), None, float(z)) for t, z in zip(t_s, tof_m)]
    rows += [(float(t), int(v), None) for t, v in valve]
    rows.sort(key=lambda r: (r[0], r[1] is None))
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["t_s", "valve", "tof_mm"])
    for t, v, z in rows:
        w.writerow([f"{t:.4f}", "" if v is None else v, "" if z is None else f"{z * 1e3:.6g}"])
    if isinstance(path, io.TextIOBase):
        path.write(buf.getvalue())
    else:
        Path(path).write_text(buf.getvalue())


# ---------------------------------------------------------------------------------------
# stage 2: TOF
# ---------------------------------------------------------------------------------------


@dataclass
class TofFit:
    """Fitted TOF model, with the evidence behind it.

    Attributes
    ----------
    rate_hz : float [Hz]
        Mean reading rate (intervals within 0.5-1.5 x the median).
    median_rate_hz : float [Hz]
        1 / the median interval.
    jitter_s : float [s]
        Standard deviation of those intervals.
    sigma_rel : float
        Noise / reading at rest, pooled over the logs (whole-mm quantisation removed).
    sigma_rel_per_log : dict {log name: float}
    outlier_prob : float
        Share of 3-5 sigma outliers while moving (``outlier_excess_moving``, floored at 0).
    outlier_excess_moving, outlier_excess_still : float
        Excess share beyond 3 robust sigmas over a Gaussian, valves open / closed (may be < 0).
    outlier_prob_se : float
        Standard error of ``outlier_excess_moving``.
    kurtosis_moving : float
        Excess kurtosis of the residuals while moving (0 for a Gaussian).
    n_rest : int
        Readings at rest behind ``sigma_rel``.
    n_moving : int
        Residuals while moving behind the outlier share.
    """

    rate_hz: float
    median_rate_hz: float
    jitter_s: float
    sigma_rel: float
    sigma_rel_per_log: dict
    outlier_prob: float
    outlier_excess_moving: float
    outlier_excess_still: float
    outlier_prob_se: float
    kurtosis_moving: float
    n_rest: int
    n_moving: int

    def params(self, base: SensorParams | None = None) -> SensorParams:
        """The fitted values in a :class:`SensorParams` (rounded).

        Parameters
        ----------
        base : SensorParams, optional
            Values of what is not fitted (default: the package defaults).
        """
        base = SensorParams() if base is None else base
        return replace(
            base,
            tof_rate_hz=round(self.rate_hz, 3),
            tof_jitter_s=round(self.jitter_s, 5),
            tof_sigma_rel=round(self.sigma_rel, 4),
            tof_outlier_prob=round(self.outlier_prob, 4),
        )


def _loo_quadratic(z: np.ndarray, w: int = 3) -> tuple[np.ndarray, float]:
    """Leave-one-out residual of a local quadratic through +-w neighbours (uniform spacing).

    Returns the residuals (k,) (NaN at the ends) and the factor sqrt(1 + var(prediction)/sigma^2)
    by which they exceed the noise.
    """
    off = np.r_[-w:0, 1 : w + 1].astype(float)
    A = np.vander(off, 3)
    G = np.linalg.inv(A.T @ A)
    wts = (G @ A.T)[-1]  # prediction at offset 0
    r = np.full(z.size, np.nan)
    if z.size > 2 * w:
        idx = np.arange(w, z.size - w)
        nb = np.stack([z[idx + int(o)] for o in off], axis=1)
        r[idx] = z[idx] - nb @ wts
    return r, math.sqrt(1.0 + float(wts @ wts))


def fit_tof(logs: Sequence[PreparedLog], dead_s: float = 0.04) -> TofFit:
    """TOF rate, jitter, relative noise and outlier share from the logs (stage 2).

    Parameters
    ----------
    logs : sequence of PreparedLog
    dead_s : float [s]
        Valve-to-motion delay: readings from a pulse's start + ``dead_s`` count as moving.
    """
    intervals = [np.diff(lg.t_s) for lg in logs if lg.t_s.size > 2]
    iv = np.concatenate(intervals) if intervals else np.zeros(0)
    med = float(np.median(iv)) if iv.size else 1 / 7.0
    good = iv[(iv > 0.5 * med) & (iv < 1.5 * med)]
    rate = 1.0 / float(good.mean()) if good.size else 7.0
    jitter = float(good.std()) if good.size > 1 else 0.0
    # noise at rest: pooled relative variance, minus the whole-mm quantisation (1/12 mm^2)
    num = den = 0.0
    per = {}
    n_rest = 0
    for lg in logs:
        z = lg.tof_m[lg.rest] * 1e3
        if z.size < 8:
            continue
        var = max(float(z.var(ddof=1)) - 1.0 / 12.0, 0.0)
        per[lg.name] = math.sqrt(var) / float(z.mean())
        num += var / float(z.mean()) ** 2 * (z.size - 1)
        den += z.size - 1
        n_rest += z.size
    sigma_rel = math.sqrt(num / den) if den else 0.029
    # outliers: model-free leave-one-out residuals of a local quadratic, in noise units
    U: dict[bool, list[np.ndarray]] = {True: [], False: []}
    f = 1.0
    for lg in logs:
        if lg.t_s.size < 10:
            continue
        r, f = _loo_quadratic(lg.tof_m)
        u = r / (sigma_rel * lg.tof_m)  # ~ N(0, f^2) without outliers
        mov = lg.open_mask(lg.t_s, dead_s, 0.3)
        ok = np.isfinite(u)
        if lg.fit.any():
            ok &= lg.fit
        for key in (True, False):
            U[key].append(u[ok & (mov == key)])
    gauss3 = math.erfc(3 / math.sqrt(2))  # P(|N| > 3) = 0.0027

    def excess(parts):
        """Moment estimate of the outlier share: excess beyond 3 robust sigmas over a Gaussian,
        divided by the chance that a 3-5 sigma outlier (plus the prediction's noise) gets there."""
        x = np.concatenate(parts) if parts else np.zeros(0)
        if x.size < 30:
            return 0.0, float("nan"), x.size, float("nan")
        s = 1.4826 * float(np.median(np.abs(x - np.median(x))))  # robust scale, ~f
        frac = float(np.mean(np.abs(x) > 3 * s))
        # P(|m + e| > 3 s), m ~ +-U(3, 5), e ~ N(0, f^2 - 1)
        sd = math.sqrt(max(s * s - 1.0, 1e-6))
        mm = np.linspace(3, 5, 41)
        p_out = float(np.mean(0.5 * (np.vectorize(math.erfc)((3 * s - mm) / (sd * math.sqrt(2))))))
        y = x / s
        k = float(((y - y.mean()) ** 4).mean() / y.var() ** 2 - 3.0)
        gain = max(p_out - gauss3, 1e-3)
        se = math.sqrt(max(frac, gauss3) * (1 - frac) / x.size) / gain
        return (frac - gauss3) / gain, k, x.size, se

    ex_m, kurt_m, n_m, se_m = excess(U[True])
    ex_s, _, _, _ = excess(U[False])
    return TofFit(
        rate_hz=rate,
        median_rate_hz=1.0 / med,
        jitter_s=jitter,
        sigma_rel=sigma_rel,
        sigma_rel_per_log=per,
        outlier_prob=max(ex_m, 0.0),
        outlier_excess_moving=ex_m,
        outlier_excess_still=ex_s,
        outlier_prob_se=se_m,
        kurtosis_moving=kurt_m,
        n_rest=n_rest,
        n_moving=n_m,
    )


# ---------------------------------------------------------------------------------------
# stage 3: fill shapes (camera) and the vent-shape diagnostic
# ---------------------------------------------------------------------------------------


def fit_vents(logs: Sequence[PreparedLog], sigma_rel: float) -> dict:
    """Diagnostic: one vent time constant from bare exponentials on the vent segments.

    Each vent (from 0.6 s before it to its end or the next command) is fitted by
    ``A + B exp(-(t - t0 - dead) / tau_out)`` with its own A and B, one shared tau_out and
    dead time. This is the kind of fit behind the README's tau_out = 1.4 s; it ignores the
    creep recovery that bends each vent's tail up, so it comes out faster than the plant's
    tau_out (on the plant's own synthetic logs by about 20 %). Reported, not used.

    Parameters
    ----------
    logs : sequence of PreparedLog
        Only responsive logs are used.
    sigma_rel : float
        TOF noise / reading (weights).

    Returns
    -------
    dict with ``tau_out_s``, ``tau_out_se_s`` (standard error), ``dead_time_s``, ``n_vents``
    and ``per_log`` {name: tau_out_s}.
    """
    segs = []
    for lg in logs:
        if not lg.responsive:
            continue
        ps = sorted(lg.pulses)
        for i, (t0, v, d) in enumerate(ps):
            if v != Valve.VENT:
                continue
            nxt = ps[i + 1][0] if i + 1 < len(ps) else math.inf
            m = lg.fit & (lg.t_s >= t0 - 0.6) & (lg.t_s <= min(t0 + d, nxt))
            if m.sum() >= 8 and (lg.t_s[m] > t0 + 0.5).sum() >= 5:
                segs.append((lg.name, lg.t_s[m] - t0, lg.tof_m[m] * 1e3))
    if not segs:
        return {
            "tau_out_s": float("nan"),
            "tau_out_se_s": float("nan"),
            "dead_time_s": float("nan"),
            "n_vents": 0,
            "per_log": {},
        }

    def solve(sub):
        # variable projection: for a given (tau, dead) each vent's A, B are linear
        def fun(q):
            tau, dead = q
            out = []
            for _, tt, zz in sub:
                e = np.exp(-np.clip(tt - dead, 0, None) / tau)  # exponential vent
                w = 1.0 / (sigma_rel * zz)
                X = np.stack([np.ones_like(e), e], axis=1) * w[:, None]
                coef, *_ = np.linalg.lstsq(X, zz * w, rcond=None)
                out.append(zz * w - X @ coef)
            return np.concatenate(out)

        from scipy.optimize import least_squares  # slow to import: only when fitting

        r = least_squares(fun, [1.4, 0.04], bounds=([0.1, 0.0], [20.0, 0.5]), loss="soft_l1", f_scale=2.0)
        J = r.jac
        dof = max(J.shape[0] - J.shape[1] - 2 * len(sub), 1)
        cov = np.linalg.pinv(J.T @ J) * (2 * r.cost / dof)
        return float(r.x[0]), float(math.sqrt(max(cov[0, 0], 0.0))), float(r.x[1])

    tau, se, dead = solve(segs)
    per = {}
    for name in sorted({s[0] for s in segs}):
        sub = [s for s in segs if s[0] == name]
        per[name] = solve(sub)[0]
    return {"tau_out_s": tau, "tau_out_se_s": se, "dead_time_s": dead, "n_vents": len(segs), "per_log": per}


def fit_fill_shapes(cams: Sequence[CameraHeights]) -> dict:
    """Fill time constant from camera-tracked fills (``time_length_heights_filtered.csv``).

    The camera resolves a fill's shape far better than the TOF (30 fps, ~0.4 mm noise against
    7 Hz and ~3 mm): each repetition's rows with an inflation time are fitted by
    ``L0 + S (1 - exp(-t / tau_in))`` with t the inflation time, its own L0 and S and one shared
    tau_in. (A free delay goes negative: motion starts within the first frame.)

    Parameters
    ----------
    cams : sequence of CameraHeights
        Only the tables in mm (``unit == "m"``) are used.

    Returns
    -------
    dict with ``tau_in_s``, ``tau_in_se_s``, ``tau_in_range_s`` (per repetition),
    ``stroke_mm`` (median S, camera frame), ``stroke_range_mm``, ``n`` (repetitions).
    """
    curves = []
    for cam in cams:
        if cam.unit != "m":
            continue
        t = cam.inflation_s
        ok = np.isfinite(t)
        # the fill is the opening run of rows with an increasing inflation time
        k = 0
        while k < t.size and ok[k] and (k == 0 or t[k] > t[k - 1]):
            k += 1
        for j in range(cam.heights.shape[1]):
            h = cam.heights[:k, j] * 1e3
            if np.isfinite(h).sum() >= 10:
                g = np.isfinite(h)
                curves.append((t[:k][g], h[g]))
    if not curves:
        return {"tau_in_s": float("nan"), "tau_in_se_s": float("nan"), "n": 0}

    def solve(sub):
        # variable projection: for a given tau each curve's L0 and S are linear
        def fits(tau):
            res, coefs = [], []
            for tt, hh in sub:
                X = np.stack([np.ones_like(tt), 1 - np.exp(-tt / tau)], axis=1)  # L = L0 + S (1 - e^{-t/tau})
                coef, *_ = np.linalg.lstsq(X, hh, rcond=None)
                res.append(hh - X @ coef)
                coefs.append(coef)
            return np.concatenate(res), coefs

        from scipy.optimize import least_squares

        r = least_squares(lambda q: fits(q[0])[0], [0.9], bounds=([0.05], [10.0]))
        J = r.jac
        dof = max(J.shape[0] - 1 - 2 * len(sub), 1)
        se = math.sqrt(max(float(np.linalg.pinv(J.T @ J)[0, 0]) * 2 * r.cost / dof, 0.0))
        return np.concatenate([[r.x[0]], fits(r.x[0])[1][0]]), se

    x, se = solve(curves)
    singles = [solve([c])[0] for c in curves]
    taus = [q[0] for q in singles]
    strokes = [q[2] for q in singles]  # (tau, L0, S)
    # the spread between repetitions is the honest uncertainty of one estimate
    return {
        "tau_in_s": float(x[0]),
        "tau_in_se_s": float(max(se, np.std(taus) / math.sqrt(len(taus)))),
        "tau_in_range_s": (float(min(taus)), float(max(taus))),
        "stroke_mm": float(np.median(strokes)),
        "stroke_range_mm": (float(min(strokes)), float(max(strokes))),
        "n": len(curves),
    }


# ---------------------------------------------------------------------------------------
# stage 4: trajectory
# ---------------------------------------------------------------------------------------


@dataclass
class ActuatorFit:
    """Fitted actuator model.

    Attributes
    ----------
    params : ActuatorParams
        joint fit; ``rest_length_mm`` = mean fitted rest level of the logs minus the TOF offset.
    stderr : dict
        standard errors of the free parameters (inflated for correlated residuals).
    rest_mm : dict {log name: fitted rest level [mm] (TOF frame)}
    per_log : dict {log name: {param: value}}
        per-log fits; only parameters that log determines (relative s.e. < 50 %).
    ranges : dict {param: (min, max)} over per_log.
    rms_mm : dict {log name: plant RMS [mm]} and ``"overall"``.
    vents : dict
        the stage-3 result.
    """

    params: ActuatorParams
    stderr: dict
    rest_mm: dict
    per_log: dict
    ranges: dict
    rms_mm: dict
    vents: dict


def _model_mm(base: ActuatorParams, names, Q: np.ndarray, lg: PreparedLog, t: np.ndarray) -> np.ndarray:
    """Plant lengths above rest (rest = 0) for parameter rows Q (p, len(names)) -> (k, p) [mm]."""
    ps = [
        replace(base, rest_length_mm=1.0, burst_length_mm=_NO_BURST, **{n: float(v) for n, v in zip(names, row)})
        for row in Q
    ]
    L, _ = replay(ps, lg.pulses, t)
    return L * 1e3 - 1.0


def _autocorr_factor(r: np.ndarray, max_lag: int = 20) -> float:
    """1 + 2 sum of residual autocorrelations: variance inflation of correlated residuals."""
    x = r - r.mean()
    v = float(x @ x)
    if v <= 0 or x.size < 3 * max_lag:
        return 1.0
    rho = [float(x[:-k] @ x[k:]) / v for k in range(1, max_lag + 1)]
    s = 0.0
    for p in rho:
        if p <= 0:
            break
        s += p
    return 1.0 + 2.0 * s


def _fit_traj(
    logs: Sequence[PreparedLog],
    base: ActuatorParams,
    names: Sequence[str],
    sigma_rel: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, list]:
    """Robust least squares of the replayed plant; returns (q, se, rests_mm, residuals)."""
    names = list(names)
    data = []
    for lg in logs:
        m = lg.fit
        t, z = lg.t_s[m], lg.tof_m[m] * 1e3
        rest0 = float(np.mean(z[lg.rest[m]])) if lg.rest[m].sum() >= 3 else float(np.percentile(z, 10))
        data.append((lg, t, z, sigma_rel * z, rest0))
    nq, nl = len(names), len(data)
    q0 = np.array([getattr(base, n) for n in names] + [d[4] for d in data], float)
    lo = np.array([_BOUNDS[n][0] for n in names] + [d[4] - 30 for d in data])
    hi = np.array([_BOUNDS[n][1] for n in names] + [d[4] + 30 for d in data])
    q0 = np.clip(q0, lo + 1e-9, hi - 1e-9)
    steps = np.array([max(abs(v), 1e-2) * 1e-4 for v in q0[:nq]])

    def residuals(q):
        out = []
        for (lg, t, z, s, _), rest in zip(data, q[nq:]):
            pred = _model_mm(base, names, q[None, :nq], lg, t)[:, 0] + rest
            out.append((z - pred) / s)
        return np.concatenate(out)

    def jac(q):
        Q = np.vstack([q[:nq]] + [q[:nq] + np.eye(nq)[i] * steps[i] for i in range(nq)])
        blocks = []
        for li, (lg, t, z, s, _) in enumerate(data):
            P = _model_mm(base, names, Q, lg, t)
            Jp = -(P[:, 1:] - P[:, :1]) / steps[None, :] / s[:, None]
            Jr = np.zeros((t.size, nl))
            Jr[:, li] = -1.0 / s  # d residual / d rest
            blocks.append(np.hstack([Jp, Jr]))
        return np.vstack(blocks)

    from scipy.optimize import least_squares

    r = least_squares(residuals, q0, jac=jac, bounds=(lo, hi), loss="soft_l1", f_scale=2.0, x_scale="jac", max_nfev=200)
    res = residuals(r.x)
    J = jac(r.x)
    dof = max(J.shape[0] - J.shape[1], 1)
    s2 = float(res @ res) / dof
    infl = _autocorr_factor(res)
    try:
        cov = np.linalg.pinv(J.T @ J) * s2 * infl
        se = np.sqrt(np.maximum(np.diag(cov), 0.0))
    except np.linalg.LinAlgError:  # pragma: no cover
        se = np.full(r.x.size, np.nan)
    resid_mm = []
    for (lg, t, z, s, _), rest in zip(data, r.x[nq:]):
        resid_mm.append(z - (_model_mm(base, names, r.x[None, :nq], lg, t)[:, 0] + rest))
    return r.x[:nq], se[:nq], r.x[nq:], resid_mm


def fit_actuator(
    logs: Sequence[PreparedLog],
    sigma_rel: float,
    base: ActuatorParams | None = None,
    free: Sequence[str] = _FREE_DEFAULT,
    fixed: dict | None = None,
    tof_offset_mm: float = 0.0,
    vents: dict | None = None,
    per_log: bool = True,
) -> ActuatorFit:
    """Fit the plant to the whole trajectories of the logs (see the module docstring).

    Parameters
    ----------
    logs : sequence of PreparedLog
        only responsive logs with fit readings are used.
    sigma_rel : float
        TOF noise / reading (weights).
    base : ActuatorParams
        start values and the values of held parameters (default: the package defaults).
    free : names of the parameters to fit.
    fixed : dict name -> value, held at that value.
    tof_offset_mm : float [mm]
        subtracted from the fitted TOF rest to give ``rest_length_mm``.
    vents : dict, optional
        a :func:`fit_vents` result to report beside (computed when None).
    per_log : bool
        also fit each log alone (creep, dead time and held values at the joint fit's) for the
        ranges.
    """
    base = ActuatorParams() if base is None else base
    fixed = dict(fixed or {})
    use = [lg for lg in logs if lg.responsive and lg.fit.sum() >= 20]
    if not use:
        raise ValueError("no log shows the actuator responding to fills: nothing to fit the plant to")
    base = replace(base, **fixed)
    vents = fit_vents(use, sigma_rel) if vents is None else vents
    names = [n for n in free if n not in fixed]
    q, se, rests, resid = _fit_traj(use, base, names, sigma_rel)
    joint = replace(base, **{n: float(v) for n, v in zip(names, q)})
    rest_mm = {lg.name: float(r) for lg, r in zip(use, rests)}
    rms = {lg.name: float(np.sqrt(np.mean(e**2))) for lg, e in zip(use, resid)}
    rms["overall"] = float(np.sqrt(np.mean(np.concatenate(resid) ** 2)))
    stderr = {n: float(s) for n, s in zip(names, se)}
    # per-log fits: creep and dead time held at the joint values
    per: dict = {}
    ranges: dict = {}
    if per_log and len(use) > 1:
        hold = {"creep_fraction", "tau_creep_s", "dead_time_s"}
        pn = [n for n in names if n not in hold]
        for lg in use:
            ql, sel, _, _ = _fit_traj([lg], joint, pn, sigma_rel)
            per[lg.name] = {
                n: float(v)
                for n, v, s in zip(pn, ql, sel)
                if s < 0.5 * abs(v) and _BOUNDS[n][0] * 1.01 < v < _BOUNDS[n][1] * 0.99
            }
        for n in sorted(set().union(*[set(d) for d in per.values()])):
            vals = [d[n] for d in per.values() if n in d]
            ranges[n] = (min(vals), max(vals))
    rest_tof = float(np.mean(rests))
    params = replace(joint, rest_length_mm=round(rest_tof - tof_offset_mm, 2))
    params = replace(
        params,
        burst_length_mm=max(
            params.burst_length_mm, params.rest_length_mm + (base.burst_length_mm - base.rest_length_mm)
        ),
    )
    return ActuatorFit(
        params=params, stderr=stderr, rest_mm=rest_mm, per_log=per, ranges=ranges, rms_mm=rms, vents=vents
    )


def replay_log(params: ActuatorParams, lg: PreparedLog, rest_mm: float) -> np.ndarray:
    """Plant prediction of the TOF readings of a log, ndarray (k,) [m].

    Parameters
    ----------
    params : ActuatorParams
    lg : PreparedLog
        Its pulses and reading times.
    rest_mm : float [mm]
        Rest level, in the TOF frame.
    """
    p = replace(params, rest_length_mm=float(rest_mm), burst_length_mm=_NO_BURST)
    L, _ = replay(p, lg.pulses, lg.t_s)
    return L


def compare_models(fit: ActuatorFit, logs: Sequence[PreparedLog]) -> dict:
    """Plant vs the upstream linear model, RMS [mm] per log and overall (fit readings).

    Two readings of the rest level, the same for both models: the level measured before the
    first command (``*_measured_rest_mm``: how the upstream model is used, 47 mm being its
    robot's rest), and the best level for each model (``plant_mm`` with the fitted rest,
    ``linear_mm`` with its least-squares intercept). ``linear_47_mm``: the literal 47 mm.

    Parameters
    ----------
    fit : ActuatorFit
    logs : sequence of PreparedLog
        Those fitted (in ``fit.rest_mm``) with a cumulative-inflation column are compared.
    """
    out: dict = {}
    acc: dict = {}
    for lg in logs:
        if lg.name not in fit.rest_mm or lg.cumulative_inflation_s is None:
            continue
        m = lg.fit
        z = lg.tof_m[m] * 1e3
        measured = float(np.mean(lg.tof_m[lg.rest & m]) * 1e3) if (lg.rest & m).sum() >= 3 else fit.rest_mm[lg.name]
        plant = replay_log(fit.params, lg, fit.rest_mm[lg.name])[m] * 1e3
        plant_meas = plant - fit.rest_mm[lg.name] + measured
        cum = lg.cumulative_inflation_s[m]
        lin0 = linear_model_mm(cum, 0.0)  # 31 mm per 2000 ms above the rest
        errs = {
            "plant_mm": z - plant,
            "plant_measured_rest_mm": z - plant_meas,
            "linear_mm": z - (lin0 + float(np.mean(z - lin0))),
            "linear_measured_rest_mm": z - (lin0 + measured),
            "linear_47_mm": z - linear_model_mm(cum),
        }
        out[lg.name] = {k: float(np.sqrt(np.mean(e**2))) for k, e in errs.items()}
        out[lg.name]["n"] = int(z.size)
        out[lg.name]["measured_rest_mm"] = measured
        for k, e in errs.items():
            acc.setdefault(k, []).append(e)
    if acc:
        out["overall"] = {k: float(np.sqrt(np.mean(np.concatenate(v) ** 2))) for k, v in acc.items()}
        out["overall"]["n"] = int(sum(e.size for e in acc["plant_mm"]))
    return out


# ---------------------------------------------------------------------------------------
# synthetic logs (round trips, docs)
# ---------------------------------------------------------------------------------------


def protocol_pulses(
    fills_s: Sequence[float],
    t0_s: float = 8.0,
    hold_s: float = 4.5,
    vent_ratio: float = VENT_RATIO,
    rest_s: float = 1.5,
) -> list[tuple[float, int, float]]:
    """The upstream protocol: fill N, hold, vent ``vent_ratio`` N (3.5 N), rest; for each N in ``fills_s``.

    Parameters
    ----------
    fills_s : sequence of float [s]
        Fill durations N, in order.
    t0_s : float [s]
        Start of the first fill.
    hold_s : float [s]
        Hold after each fill.
    vent_ratio : float
        Vent time per fill time.
    rest_s : float [s]
        Rest after each vent.

    Returns
    -------
    list of (start_s, valve, duration_s)
    """
    pulses = []
    t = t0_s
    for d in fills_s:
        pulses.append((t, int(Valve.INFLATE), float(d)))
        t += d + hold_s
        pulses.append((t, int(Valve.VENT), float(vent_ratio * d)))
        t += vent_ratio * d + rest_s
    return pulses


def simulate_log(
    params: ActuatorParams,
    sensors: SensorParams,
    pulses: list,
    t_end_s: float,
    rng: np.random.Generator,
    name: str = "synthetic",
) -> PreparedLog:
    """A log generated by the plant + TOF model (readings at the TOF's own times).

    Parameters
    ----------
    params : ActuatorParams
        The plant.
    sensors : SensorParams
        The TOF model.
    pulses : list of (start_s, valve, duration_s)
        Commands, e.g. :func:`protocol_pulses`.
    t_end_s : float [s]
        End of the log (readings from 0.5 s on).
    rng : numpy.random.Generator
        Sample times and noise.
    name : str
        The log's name.
    """
    from softtwin.twin.sensors import TofModel

    tof = TofModel(sensors)
    t = tof.sample_times(0.5, t_end_s, rng)
    L, moving = replay(replace(params, burst_length_mm=_NO_BURST), pulses, t)
    z = tof.measure(L, moving, rng)
    pl = PreparedLog(name, t, z, list(pulses), np.ones(t.size, bool), _rest_mask(t, pulses), True)
    _check_responsive(pl, sensors.tof_sigma_rel)
    return pl


# ---------------------------------------------------------------------------------------
# whole calibration and TOML
# ---------------------------------------------------------------------------------------


@dataclass
class Calibration:
    """Result of :func:`calibrate`.

    Attributes
    ----------
    actuator : ActuatorFit or None
        None when no log shows the actuator responding to fills.
    tof : TofFit
    sensors : SensorParams
        ``tof.params()``.
    logs : list of PreparedLog
    comparison : dict
        :func:`compare_models` (empty without an actuator fit).
    fills : dict or None
        :func:`fit_fill_shapes` of the cameras, None without.
    tof_only_tau_in : (float, float) or None [s]
        tau_in and its standard error from the TOF alone (with cameras and ``tof_only_too``).
    """

    actuator: ActuatorFit | None
    tof: TofFit
    sensors: SensorParams
    logs: list
    comparison: dict
    fills: dict | None = None
    tof_only_tau_in: tuple[float, float] | None = None


def calibrate(
    logs: Sequence[PreparedLog],
    cameras: Sequence[CameraHeights] = (),
    fixed: dict | None = None,
    tof_offset_mm: float = 0.0,
    per_log: bool = True,
    tof_only_too: bool = False,
) -> Calibration:
    """Stages 2-4 on prepared logs (and camera fills, which then give ``tau_in_s``).

    Parameters
    ----------
    logs : sequence of PreparedLog
    cameras : sequence of CameraHeights
        Camera-tracked fills (see :func:`fit_fill_shapes`).
    fixed : dict {name: value}, optional
        ``[actuator]`` keys held at these values.
    tof_offset_mm : float [mm]
        TOF reading at rest minus the actuator's rest length.
    per_log : bool
        Also fit each log alone, for the ranges.
    tof_only_too : bool
        With cameras, also fit tau_in from the TOF alone (for comparison).
    """
    fixed = dict(fixed or {})
    tof = fit_tof(logs)
    act = None
    comp: dict = {}
    fills = fit_fill_shapes(cameras) if cameras else None
    tof_only = None
    if any(lg.responsive and lg.fit.sum() >= 20 for lg in logs):
        hold = dict(fixed)
        if fills and math.isfinite(fills["tau_in_s"]) and "tau_in_s" not in fixed:
            hold["tau_in_s"] = round(fills["tau_in_s"], 3)
            if tof_only_too:
                alone = fit_actuator(logs, tof.sigma_rel, fixed=fixed, per_log=False)
                tof_only = (alone.params.tau_in_s, alone.stderr.get("tau_in_s", float("nan")))
        act = fit_actuator(logs, tof.sigma_rel, fixed=hold, tof_offset_mm=tof_offset_mm, per_log=per_log)
        if "tau_in_s" in hold and "tau_in_s" not in fixed and fills:
            act.stderr["tau_in_s"] = fills["tau_in_se_s"]
            act.ranges["tau_in_s"] = fills["tau_in_range_s"]
        comp = compare_models(act, logs)
    return Calibration(act, tof, tof.params(), list(logs), comp, fills, tof_only)


def _fmt(v: float) -> str:
    if v == 0:
        return "0.0"
    a = abs(v)
    if a >= 100:
        return f"{v:.1f}"
    if a >= 1:
        return f"{v:.3g}" if a < 10 else f"{v:.1f}"
    return f"{v:.3g}"


def format_toml(cal: Calibration) -> str:
    """The ``[actuator]`` and ``[sensors]`` tables, ready to paste into a robot TOML.

    Parameters
    ----------
    cal : Calibration
    """
    out = []
    names = ", ".join(lg.name for lg in cal.logs)
    out.append(f"# softtwin calibrate: {len(cal.logs)} log(s): {names}")
    for lg in cal.logs:
        for note in lg.notes:
            out.append(f"#   {lg.name}: {note}")
    if cal.actuator is not None:
        a = cal.actuator
        p = a.params
        out.append("[actuator]")
        rests = ", ".join(f"{v:.1f}" for v in a.rest_mm.values())
        comments = {
            "rest_length_mm": f"mean fitted rest (TOF levels {rests} mm) minus --tof-offset-mm",
            "tau_first_cycle_s": "held, not identifiable within a log",
            "burst_length_mm": "not fitted: rest + the default margin",
        }
        for k, v in p.to_table().items():
            c = comments.get(k, "")
            if k in a.stderr:
                c = f"+- {_fmt(a.stderr[k])}" + (
                    f", per log {_fmt(a.ranges[k][0])}-{_fmt(a.ranges[k][1])}" if k in a.ranges else ""
                )
                lo, hi = _BOUNDS.get(k, (-math.inf, math.inf))
                if v <= lo * 1.01 or v >= hi * 0.99 or a.stderr[k] > 0.5 * abs(v):
                    c += "; NOT DETERMINED by these logs (hold it with --fix)"
            if k == "tau_out_s" and a.vents.get("n_vents"):
                c += (
                    f"; bare exponentials on the {a.vents['n_vents']} vents alone: {_fmt(a.vents['tau_out_s'])} +- "
                    f"{_fmt(a.vents['tau_out_se_s'])}"
                )
            if k == "tau_in_s" and cal.fills and cal.fills.get("n"):
                f = cal.fills
                c = (
                    f"camera fill shapes ({f['n']} fills, "
                    f"{_fmt(f['tau_in_range_s'][0])}-{_fmt(f['tau_in_range_s'][1])})"
                )
                if cal.tof_only_tau_in:
                    c += f"; TOF alone {_fmt(cal.tof_only_tau_in[0])} +- {_fmt(cal.tof_only_tau_in[1])}"
            out.append(f"{k} = {_fmt(v)}" + (f"  # {c}" if c else ""))
        for k, v in cal.comparison.items():
            out.append(
                f"# RMS {k}: plant {v['plant_mm']:.2f} mm (measured rest {v['plant_measured_rest_mm']:.2f}), "
                f"upstream linear {v['linear_measured_rest_mm']:.2f} mm with the measured rest "
                f"({v['linear_mm']:.2f} with its best rest, {v['linear_47_mm']:.1f} with 47 mm)"
            )
        out.append("")
    else:
        out.append("# [actuator]: no log shows the actuator responding to fills; not fitted")
    t = cal.tof
    s = cal.sensors
    out.append("[sensors]")
    out.append(f"tof_rate_hz = {s.tof_rate_hz:.3f}  # mean; median interval gives {t.median_rate_hz:.2f} Hz")
    out.append(f"tof_jitter_s = {s.tof_jitter_s:.4f}")
    per = ", ".join(f"{v:.4f}" for v in t.sigma_rel_per_log.values())
    out.append(f"tof_sigma_rel = {s.tof_sigma_rel:.4f}  # at rest, {t.n_rest} readings; per log {per}")
    out.append(
        f"tof_outlier_prob = {s.tof_outlier_prob:.4f}  # 3-5 sigma outliers while moving: "
        f"{t.outlier_excess_moving * 100:+.2f} "
        f"+- {t.outlier_prob_se * 100:.2f} % ({t.n_moving} readings; valves closed "
        f"{t.outlier_excess_still * 100:+.2f} %), "
        f"kurtosis {t.kurtosis_moving:.2f}"
    )
    for k in ("tof_max_range_mm", "tof_stale_readings", "imu_rate_hz", "imu_sigma_deg", "imu_bias_deg"):
        out.append(f"{k} = {_fmt(getattr(s, k))}  # default, not in these logs")
    return "\n".join(out) + "\n"


# ---------------------------------------------------------------------------------------
# figures (matplotlib, optional)
# ---------------------------------------------------------------------------------------


def plot_calibration(c: Calibration, prefix: str | Path, cameras: Sequence[CameraHeights] = ()) -> list[Path]:
    """Write ``PREFIX-replay.png``, ``PREFIX-noise.png`` (and ``PREFIX-fills.png`` with cameras).

    Returns the paths written. Needs matplotlib (``pip install softtwin[plot]``).

    Parameters
    ----------
    c : Calibration
    prefix : str or Path
        Start of the file names (folders created).
    cameras : sequence of CameraHeights
        Camera fills to plot against the fitted shape.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    prefix = Path(prefix)
    prefix.parent.mkdir(parents=True, exist_ok=True)
    out = []
    a = c.actuator
    if a is not None:
        shown = [lg for lg in c.logs if lg.name in a.rest_mm]
        fig, axes = plt.subplots(len(shown), 1, figsize=(12, 3.2 * len(shown)), squeeze=False)
        for ax, lg in zip(axes[:, 0], shown):
            t, z = lg.t_s, lg.tof_m * 1e3
            plant = replay_log(a.params, lg, a.rest_mm[lg.name]) * 1e3
            for t0, v, d in lg.pulses:
                ax.axvspan(t0, t0 + d, color="tab:green" if v > 0 else "tab:red", alpha=0.08, lw=0)
            ax.plot(t, z, ".", ms=3, color="0.45", label="TOF (real)")
            cmp = c.comparison.get(lg.name, {})
            if lg.cumulative_inflation_s is not None and cmp:
                lin = linear_model_mm(lg.cumulative_inflation_s, cmp["measured_rest_mm"])
                ax.step(
                    t,
                    lin,
                    where="post",
                    color="tab:orange",
                    lw=1.2,
                    label=f"upstream linear ({cmp['linear_measured_rest_mm']:.1f} mm RMS)",
                )
            m = lg.fit
            ax.plot(t[m], plant[m], color="tab:blue", lw=1.6, label=f"plant ({a.rms_mm[lg.name]:.2f} mm RMS)")
            if (~m).any():
                ax.plot(t[~m], plant[~m], color="tab:blue", lw=1.0, ls=":", label="not used (after the push)")
            ax.set_title(lg.name, fontsize=10)
            ax.set_ylabel("TOF [mm]")
            ax.legend(loc="lower right", fontsize=8, ncol=2)
            ax.grid(alpha=0.3)
        axes[-1, 0].set_xlabel("time [s]   (green: inflate, red: vent)")
        fig.tight_layout()
        path = Path(f"{prefix}-replay.png")
        fig.savefig(path, dpi=90)
        plt.close(fig)
        out.append(path)
    # noise: rest deviations, relative sigma per log, intervals
    fig, ax = plt.subplots(1, 3, figsize=(13, 3.6))
    dev = []
    for lg in c.logs:
        z = lg.tof_m[lg.rest] * 1e3
        if z.size >= 8:
            dev.append((z - z.mean()) / (c.tof.sigma_rel * z.mean()))
    if dev:
        d = np.concatenate(dev)
        bins = np.arange(-4.25, 4.3, 0.5)
        ax[0].hist(d, bins=bins, density=True, color="0.6", label=f"real, at rest ({d.size})")
        x = np.linspace(-4.5, 4.5, 200)
        ax[0].plot(x, np.exp(-x * x / 2) / math.sqrt(2 * math.pi), color="tab:blue", label="Gaussian")
        ax[0].set_yscale("log")
        ax[0].set_ylim(1e-4, 1)
        ax[0].set_xlabel(f"deviation / ({c.tof.sigma_rel * 100:.2f} % of reading)")
        ax[0].legend(fontsize=8)
    levels = [
        (float(np.mean(lg.tof_m[lg.rest])) * 1e3, v)
        for lg in c.logs
        for n, v in c.tof.sigma_rel_per_log.items()
        if n == lg.name
    ]
    if levels:
        lv = np.array(levels)
        ax[1].plot(lv[:, 0], lv[:, 1] * lv[:, 0], "o", color="0.3", label="real, per log at rest")
        x = np.linspace(40, 110, 10)
        ax[1].plot(x, c.tof.sigma_rel * x, color="tab:blue", label=f"model {c.tof.sigma_rel * 100:.2f} % of reading")
        ax[1].set_xlabel("reading [mm]")
        ax[1].set_ylabel("sigma [mm]")
        ax[1].legend(fontsize=8)
    iv = np.concatenate([np.diff(lg.t_s) for lg in c.logs if lg.t_s.size > 2])
    iv = iv[(iv > 0.12) & (iv < 0.16)] * 1e3
    from softtwin.twin.sensors import TofModel

    sim = np.diff(TofModel(c.sensors).sample_times(0, 600, np.random.default_rng(0))) * 1e3
    bins = np.arange(136, 149, 0.5)
    ax[2].hist(iv, bins=bins, density=True, color="0.6", label="real")
    ax[2].hist(sim, bins=bins, density=True, histtype="step", color="tab:blue", lw=1.5, label="model")
    ax[2].set_xlabel("interval between readings [ms]")
    ax[2].legend(fontsize=8)
    for x_ in ax:
        x_.grid(alpha=0.3)
    fig.tight_layout()
    path = Path(f"{prefix}-noise.png")
    fig.savefig(path, dpi=90)
    plt.close(fig)
    out.append(path)
    if cameras and c.fills and c.fills.get("n"):
        fig, ax = plt.subplots(figsize=(6.5, 4))
        tau = c.fills["tau_in_s"]
        for cam in cameras:
            t = cam.inflation_s
            k = 0
            while k < t.size and np.isfinite(t[k]) and (k == 0 or t[k] > t[k - 1]):
                k += 1
            for j in range(cam.heights.shape[1]):
                h = cam.heights[:k, j] * 1e3
                X = np.stack([np.ones(k), 1 - np.exp(-t[:k] / tau)], axis=1)
                coef, *_ = np.linalg.lstsq(X, h, rcond=None)
                ax.plot(t[:k], h, ".", ms=3, color="0.5")
                ax.plot(t[:k], X @ coef, color="tab:blue", lw=1)
        ax.set_title(f"camera-tracked 2 s fills: L0 + S (1 - exp(-t / {tau:.2f} s))", fontsize=10)
        ax.set_xlabel("inflation time [s]")
        ax.set_ylabel("actuator length [mm]")
        ax.grid(alpha=0.3)
        fig.tight_layout()
        path = Path(f"{prefix}-fills.png")
        fig.savefig(path, dpi=90)
        plt.close(fig)
        out.append(path)
    return out


# ---------------------------------------------------------------------------------------
# command line
# ---------------------------------------------------------------------------------------


def _add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("files", nargs="+", metavar="FILE", help="log files")
    p.add_argument(
        "--format",
        choices=("peter", "softtwin", "camera", "auto"),
        default="auto",
        help="peter: the real step-response files; softtwin: t_s,valve,tof_mm CSV; camera: the camera "
        "time_length table (gives tau_in); auto (default): by content",
    )
    p.add_argument(
        "--fix", action="append", default=[], metavar="KEY=VALUE", help="hold an [actuator] key at a value (repeatable)"
    )
    p.add_argument(
        "--tof-offset-mm",
        type=float,
        default=0.0,
        help="TOF reading at rest minus the actuator's rest length (default 0)",
    )
    p.add_argument("--no-per-log", action="store_true", help="skip the per-log fits (ranges)")
    p.add_argument("-o", "--output", help="write the TOML here instead of standard output")
    p.add_argument(
        "--plot", metavar="PREFIX", help="also write PREFIX-replay.png, PREFIX-noise.png (and PREFIX-fills.png)"
    )
    p.add_argument("-q", "--quiet", action="store_true", help="do not list skipped lines")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="softtwin calibrate",
        description="Fit the actuator plant ([actuator]) and the TOF model ([sensors]) to logs and print the TOML "
        "tables.",
    )
    _add_arguments(p)
    return p


def register(subparsers) -> None:
    """Add ``calibrate`` to the ``softtwin`` command's subparsers.

    Parameters
    ----------
    subparsers : argparse._SubParsersAction
        What ``ArgumentParser.add_subparsers`` returned.
    """
    p = subparsers.add_parser(
        "calibrate",
        help="fit the actuator and TOF models to logs, print [actuator]/[sensors] TOML",
        description="Fit the actuator plant ([actuator]) and the TOF model ([sensors]) to logs and print the TOML "
        "tables.",
    )
    _add_arguments(p)
    p.set_defaults(func=_run)


def _sniff(path: Path) -> str:
    head = path.read_bytes()[:4096].decode("utf-8-sig", errors="replace")
    first = next((line for line in head.splitlines() if line.strip() and not line.startswith("#")), "")
    if first.replace(" ", "").startswith("t_s,"):
        return "softtwin"
    n = len(first.rstrip(";").split(";"))
    return "peter" if n == 5 or "VL53L0X" in first else "camera"


def _run(args) -> int:
    fixed = {}
    for item in args.fix:
        if "=" not in item:
            raise ValueError(f"--fix {item!r}: expected KEY=VALUE")
        k, v = item.split("=", 1)
        k = k.strip()
        if k not in ActuatorParams().to_table():
            raise ValueError(f"--fix {k}: unknown [actuator] key")
        fixed[k] = float(v)
    logs = []
    cams = []
    for f in args.files:
        path = Path(f)
        if not path.is_file():
            raise ValueError(f"{f}: no such file")
        fmt = _sniff(path) if args.format == "auto" else args.format
        if fmt == "camera":
            cam = load_camera_heights(path)
            if cam.unit != "m":
                raise ValueError(
                    f"{f}: a camera pixel series has no command timing; only the time_length table (mm) is used"
                )
            cams.append(cam)
            continue
        lg = load_softtwin_csv(path) if fmt == "softtwin" else prepare_peter_log(load_step_response(path))
        if not args.quiet:
            for issue in lg.issues:
                print(f"{path}: {issue}", file=sys.stderr)
        if lg.t_s.size == 0:
            print(f"{path}: no readings, skipped", file=sys.stderr)
            continue
        logs.append(lg)
    if not logs:
        raise ValueError("no usable log")
    cal = calibrate(
        logs, cams, fixed=fixed, tof_offset_mm=args.tof_offset_mm, per_log=not args.no_per_log, tof_only_too=True
    )
    text = format_toml(cal)
    if args.plot:
        for path in plot_calibration(cal, args.plot, cams):
            print(f"wrote {path}", file=sys.stderr)
    if args.output:
        Path(args.output).write_text(text)
    else:
        sys.stdout.write(text)
    return 0


def main(argv: list[str] | None = None) -> int:
    """``softtwin calibrate [--format peter|softtwin] FILE...``; returns the exit status.

    Parameters
    ----------
    argv : list of str, optional
        The arguments (default ``sys.argv[1:]``).
    """
    args = build_parser().parse_args(argv)
    try:
        return _run(args)
    except (ValueError, OSError) as exc:
        print(f"softtwin calibrate: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
