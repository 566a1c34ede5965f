"""Motion capture ground truth: OptiTrack Motive CSV exports -> robot-frame trajectories -> the
paper's error table for an observer's output.

Reading (:func:`read_motive_csv`) follows Motive's CSV export (format versions 1.2x):

1. one metadata line of key/value pairs (``Format Version,1.23,Take Name,...,Capture Frame
   Rate,120.000000,Export Frame Rate,120.000000,...,Rotation Type,Quaternion,Length
   Units,Millimeters,Coordinate Space,Global``), then usually an empty line;
2. header rows labelled ``Type`` (``Rigid Body``, ``Rigid Body Marker``, ``Marker``, ``Bone``,
   ...), ``Name``, ``ID`` and, from format 1.24 (Motive 3), ``Parent``; the label is in the
   second cell (``,Type,...``) or, in some exports, the first (``Type,,...``);
3. a row naming the quantity of each column (``Rotation``, ``Position``, ``Mean Marker Error``,
   ``Marker Quality``), then ``Frame,Time (Seconds),[TimeCode,]X,Y,Z,...``;
4. one row per frame; an empty cell is a marker or body Motive could not see (occlusion): NaN.

Lengths are converted to metres from ``Length Units`` (Millimeters, Centimeters, Meters);
rotations are kept as quaternions (x, y, z, w) (``Rotation Type`` Quaternion, or Euler angles in
degrees, read as rotations about the fixed axes in the named order; prefer Quaternion exports).

Robot frame (:func:`to_robot`): Motive's default axis convention is **Y up** (right-handed,
X and Z horizontal). The robot's world frame is **Z up** (docs/design.md). ``axes="y-up"`` (default)
maps Motive (X, Y, Z) to (X, -Z, Y): a +90 deg rotation about X, so it stays right-handed and
Motive's up becomes +Z. ``axes="z-up"`` is for takes exported with Motive's Z-up convention
(identity), and any mapping can be spelled out (``"x,-z,y"``). Then a rigid transform puts the
robot's base frame at the origin: either from a calibration (:func:`fit_rigid_transform` from
point pairs, or given as a 4x4 matrix) or from a rigid body placed on the base with its pivot
at the base centre and its axes along the robot's (:func:`calibration_from_body`).

Comparison (:func:`compare`): the mocap positions are resampled by linear interpolation onto
the observer's times every ``period_s`` (the paper: 100 ms), skipping instants inside an
occlusion longer than ``max_gap_s``, and the paper's table is computed with
:func:`softtwin.evaluation.error_table` (X, Y, Global = horizontal, Z, 3D; mm).

Command line::

    python -m softtwin.mocap TAKE.csv OBSERVED.csv --body tip --base base
"""

from __future__ import annotations

import argparse
import csv
import io
import math
import re
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from softtwin.evaluation import error_table, format_table
from softtwin.model.rotations import matrix_from_quaternion

__all__ = [
    "MocapError",
    "MotiveTake",
    "RigidBodyTrack",
    "read_motive_csv",
    "parse_motive_csv",
    "axis_matrix",
    "to_robot",
    "fit_rigid_transform",
    "calibration_from_body",
    "resample",
    "estimate_time_offset",
    "read_pose_csv",
    "Comparison",
    "compare",
    "format_comparison",
    "register",
    "main",
]

UNITS_M = {
    "millimeters": 1e-3,
    "millimetres": 1e-3,
    "mm": 1e-3,
    "centimeters": 1e-2,
    "centimetres": 1e-2,
    "cm": 1e-2,
    "meters": 1.0,
    "metres": 1.0,
    "m": 1.0,
}
HEADER_LABELS = ("Type", "Name", "ID", "Parent")


class MocapError(ValueError):
    """An unusable export; the message names the file, the line and the reason."""


@dataclass
class RigidBodyTrack:
    """One tracked thing of a take, in Motive's axes, SI.

    Attributes
    ----------
    kind : str
        ``Rigid Body``, ``Rigid Body Marker``, ``Marker``, ``Bone``, ...
    name, id : str
    position : ndarray (T, 3) [m]
        NaN where occluded.
    rotation : ndarray (T, 4) or None
        Quaternions (x, y, z, w) of rigid bodies and bones; NaN where occluded.
    error : ndarray (T,) or None [m]
        Mean marker error of a rigid body (quality column), when exported.
    """

    kind: str
    name: str
    id: str
    position: np.ndarray
    rotation: np.ndarray | None = None
    error: np.ndarray | None = None

    @property
    def visible(self) -> np.ndarray:
        """(T,) True where the position is known."""
        return np.all(np.isfinite(self.position), axis=1)


@dataclass
class MotiveTake:
    """A Motive CSV export.

    Attributes
    ----------
    source : str
    meta : dict
        The metadata line as strings (``"Format Version"``, ``"Take Name"``, ...).
    frame : ndarray (T,) int
    t : ndarray (T,) [s]
        ``Time (Seconds)`` of each frame, from the take's start.
    tracks : list of RigidBodyTrack
    """

    source: str
    meta: dict
    frame: np.ndarray
    t: np.ndarray
    tracks: list = field(default_factory=list)

    @property
    def format_version(self) -> str:
        return self.meta.get("Format Version", "")

    @property
    def frame_rate_hz(self) -> float:
        for key in ("Export Frame Rate", "Capture Frame Rate"):
            try:
                return float(self.meta[key])
            except (KeyError, ValueError):
                pass
        dt = np.diff(self.t)
        return float(1.0 / np.median(dt)) if dt.size else math.nan

    def names(self, kind: str | None = None) -> list[str]:
        """The tracks' names, in file order.

        Parameters
        ----------
        kind : str, optional
            Only tracks of this type (``"Rigid Body"``, ``"Marker"``, ...); default all.
        """
        return [tr.name for tr in self.tracks if kind is None or tr.kind == kind]

    def track(self, name: str, kind: str | None = None) -> RigidBodyTrack:
        """The track called ``name`` (rigid bodies first, then markers).

        Parameters
        ----------
        name : str
            The track's name in Motive.
        kind : str, optional
            Only a track of this type (``"Rigid Body"``, ``"Marker"``, ...).

        Raises
        ------
        MocapError
            Naming the tracks there are.
        """
        order = ("Rigid Body", "Bone", "Marker", "Rigid Body Marker")
        hits = [tr for tr in self.tracks if tr.name == name and (kind is None or tr.kind == kind)]
        if not hits:
            raise MocapError(f"{self.source}: no track {name!r} (there are: {', '.join(self.names()) or 'none'})")
        hits.sort(key=lambda tr: order.index(tr.kind) if tr.kind in order else len(order))
        return hits[0]


def _cells(line: str) -> list[str]:
    return next(csv.reader([line]))


def parse_motive_csv(text: str, source: str = "<motive>") -> MotiveTake:
    """Parse the text of a Motive CSV export (see the module docstring).

    Parameters
    ----------
    text : str
        The whole export.
    source : str
        Named in errors (the file).

    Raises
    ------
    MocapError
        With the line number and the reason.
    """
    lines = text.splitlines()
    if not lines or not lines[0].startswith("Format Version"):
        raise MocapError(f"{source}:1: not a Motive CSV export (the first line must start with 'Format Version')")
    head = _cells(lines[0])
    meta = {head[k].strip(): head[k + 1].strip() for k in range(0, len(head) - 1, 2) if head[k].strip()}
    unit_name = meta.get("Length Units", "Meters").strip().lower()
    if unit_name not in UNITS_M:
        raise MocapError(
            f"{source}:1: Length Units {meta.get('Length Units')!r} not understood (Millimeters, Centimeters or Meters)"
        )
    scale = UNITS_M[unit_name]
    rot_type = meta.get("Rotation Type", "Quaternion").strip()
    header: dict[str, list[str]] = {}
    kind_row = axis_row = None
    k = 1
    while k < len(lines):
        cells = _cells(lines[k]) if lines[k].strip() else []
        k += 1
        if not cells or not any(c.strip() for c in cells):
            continue
        c0, c1 = cells[0].strip(), (cells[1].strip() if len(cells) > 1 else "")
        if c1 in HEADER_LABELS and not c0:
            header[c1] = cells
        elif c0 in HEADER_LABELS and not c1:
            header[c0] = cells
        elif c0 == "Frame":
            axis_row = cells
            break
        elif not c0 and not c1:
            kind_row = cells
        else:
            raise MocapError(f"{source}:{k}: unexpected header row starting {','.join(cells[:3])!r}")
    if axis_row is None:
        raise MocapError(f"{source}: no 'Frame,Time (Seconds),...' row")
    if "Time" not in axis_row[1]:
        raise MocapError(f"{source}:{k}: second column must be 'Time (Seconds)', got {axis_row[1]!r}")
    ncol = len(axis_row)
    types = (header.get("Type") or [""] * ncol) + [""] * ncol
    names = (header.get("Name") or [""] * ncol) + [""] * ncol
    ids = (header.get("ID") or [""] * ncol) + [""] * ncol
    kinds = (kind_row or [""] * ncol) + [""] * ncol
    data_start = k
    rows = []
    for n, line in enumerate(lines[data_start:], start=data_start + 1):
        if not line.strip():
            continue
        cells = _cells(line)
        if len(cells) < 2:
            raise MocapError(f"{source}:{n}: a frame row needs Frame and Time")
        rows.append((n, cells))
    T = len(rows)
    frame = np.empty(T, int)
    t = np.empty(T)
    vals = np.full((T, ncol), np.nan)
    numeric_cols = [j for j in range(2, ncol) if axis_row[j].strip() not in ("TimeCode", "") or kinds[j].strip()]
    for r, (n, cells) in enumerate(rows):
        try:
            frame[r] = int(cells[0])
            t[r] = float(cells[1])
        except ValueError:
            raise MocapError(f"{source}:{n}: Frame/Time not numeric: {cells[0]!r}, {cells[1]!r}") from None
        for j in numeric_cols:
            if j < len(cells):
                c = cells[j].strip()
                if c:
                    try:
                        vals[r, j] = float(c)
                    except ValueError:
                        raise MocapError(
                            f"{source}:{n}: column {j + 1} ({names[j] or '?'} {axis_row[j]}): not a number: {c!r}"
                        ) from None
    if T > 1 and np.any(np.diff(t) <= 0):
        bad = int(np.flatnonzero(np.diff(t) <= 0)[0]) + 1
        raise MocapError(f"{source}:{rows[bad][0]}: time does not increase ({t[bad - 1]} -> {t[bad]})")
    # group columns by (type, name, id)
    groups: dict[tuple, dict[str, dict[str, int]]] = {}
    order: list[tuple] = []
    for j in range(2, ncol):
        kind = kinds[j].strip()
        axis = axis_row[j].strip().upper()
        if not kind and axis == "TIMECODE":
            continue
        key = (types[j].strip(), names[j].strip(), ids[j].strip())
        if key not in groups:
            groups[key] = {}
            order.append(key)
        groups[key].setdefault(kind, {})[axis] = j
    tracks = []
    for key in order:
        cols = groups[key]
        kind, name, tid = key
        pos = cols.get("Position", {})
        if not all(a in pos for a in "XYZ"):
            continue
        position = np.stack([vals[:, pos[a]] for a in "XYZ"], axis=1) * scale
        rotation = None
        rot = cols.get("Rotation")
        if rot:
            rotation = _rotation(vals, rot, rot_type, source)
        error = None
        err = cols.get("Mean Marker Error")
        if err:
            error = vals[:, next(iter(err.values()))] * scale
        tracks.append(RigidBodyTrack(kind or "Marker", name, tid, position, rotation, error))
    return MotiveTake(source, meta, frame, t, tracks)


def _rotation(vals, cols: dict, rot_type: str, source: str) -> np.ndarray | None:
    if all(a in cols for a in "XYZW"):
        q = np.stack([vals[:, cols[a]] for a in "XYZW"], axis=1)
        n = np.linalg.norm(q, axis=1, keepdims=True)
        with np.errstate(invalid="ignore", divide="ignore"):
            return q / n
    order = re.sub(r"[^XYZ]", "", rot_type.upper())
    if len(order) == 3 and all(a in cols for a in "XYZ"):
        from scipy.spatial.transform import Rotation

        ang = np.stack([vals[:, cols[a]] for a in order], axis=1)
        ok = np.all(np.isfinite(ang), axis=1)
        q = np.full((ang.shape[0], 4), np.nan)
        if ok.any():
            q[ok] = Rotation.from_euler(order.lower(), ang[ok], degrees=True).as_quat()
        return q
    return None


def read_motive_csv(path) -> MotiveTake:
    """Read a Motive CSV export (see :func:`parse_motive_csv`).

    Parameters
    ----------
    path : str or os.PathLike
        The CSV file.

    Raises
    ------
    MocapError
        When the file is missing or not a usable export.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig", errors="replace")
    except OSError as exc:
        raise MocapError(f"{path}: cannot read: {exc.strerror or exc}") from None
    return parse_motive_csv(text, str(path))


# ---------------------------------------------------------------------------------------------
# frames
# ---------------------------------------------------------------------------------------------

AXES_PRESETS = {"y-up": "x,-z,y", "yup": "x,-z,y", "z-up": "x,y,z", "zup": "x,y,z"}


def axis_matrix(spec: str = "y-up") -> np.ndarray:
    """The 3x3 matrix A with p_zup = A p_motive for an axis mapping.

    Parameters
    ----------
    spec : str
        ``"y-up"`` (Motive's default: robot (x, y, z) = Motive (X, -Z, Y)), ``"z-up"``
        (identity), or three signed axes ``"x,-z,y"`` naming the Motive axis of robot x, y, z.

    Raises
    ------
    ValueError
        For a mapping that is not a proper rotation (a reflection, a repeated axis).
    """
    text = AXES_PRESETS.get(spec.strip().lower(), spec)
    parts = [p.strip().lower() for p in text.split(",")]
    if len(parts) != 3 or not all(re.fullmatch(r"[+-]?[xyz]", p) for p in parts):
        raise ValueError(f"axes {spec!r}: expected y-up, z-up or three signed axes like 'x,-z,y'")
    A = np.zeros((3, 3))
    for row, p in enumerate(parts):
        sign = -1.0 if p.startswith("-") else 1.0
        A[row, "xyz".index(p[-1])] = sign
    if not np.isclose(abs(np.linalg.det(A)), 1.0):
        raise ValueError(f"axes {spec!r}: an axis is repeated")
    if np.linalg.det(A) < 0:
        raise ValueError(f"axes {spec!r}: a reflection (left-handed result); flip one sign")
    return A


def to_robot(p_motive_m, axes: str = "y-up", calibration=None) -> np.ndarray:
    """Motive positions (..., 3) [m] -> the robot's world frame [m].

    p_robot = R (A p_motive) + t with A from :func:`axis_matrix` and (R, t) the calibration.

    Parameters
    ----------
    p_motive_m : array_like (..., 3) [m]
        Positions in Motive's frame.
    axes : str
        The axis mapping (see :func:`axis_matrix`).
    calibration : ndarray (4, 4) or (R, t), optional
        A homogeneous matrix or an ``(R (3, 3), t (3,) [m])`` pair; default identity.
    """
    p = np.asarray(p_motive_m, float) @ axis_matrix(axes).T
    if calibration is None:
        return p
    R, t = _rt(calibration)
    return p @ R.T + t


def _rt(calibration):
    if isinstance(calibration, tuple):
        R, t = calibration
    else:
        T = np.asarray(calibration, float)
        if T.shape != (4, 4):
            raise ValueError(f"calibration: a 4x4 matrix or an (R, t) pair, got shape {T.shape}")
        R, t = T[:3, :3], T[:3, 3]
    return np.asarray(R, float).reshape(3, 3), np.asarray(t, float).reshape(3)


def fit_rigid_transform(src, dst) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares rigid transform (Kabsch): R, t minimising sum |R src_k + t - dst_k|^2.

    Parameters
    ----------
    src, dst : array_like (K, 3), K >= 3 non-collinear points (NaN rows are skipped)
        E.g. marker positions in the Z-up mocap frame and the same points in the robot frame.
    """
    a = np.asarray(src, float).reshape(-1, 3)
    b = np.asarray(dst, float).reshape(-1, 3)
    ok = np.all(np.isfinite(a), axis=1) & np.all(np.isfinite(b), axis=1)
    a, b = a[ok], b[ok]
    if a.shape[0] < 3:
        raise ValueError("fit_rigid_transform: at least 3 point pairs are needed")
    ca, cb = a.mean(axis=0), b.mean(axis=0)
    H = (a - ca).T @ (b - cb)
    U, S, Vt = np.linalg.svd(H)
    if S[1] < 1e-9 * max(S[0], 1e-300):
        raise ValueError("fit_rigid_transform: the points are collinear")
    d = np.sign(np.linalg.det(Vt.T @ U.T))
    R = Vt.T @ np.diag([1.0, 1.0, d]) @ U.T
    return R, cb - R @ ca


def calibration_from_body(
    take: MotiveTake, name: str, axes: str = "y-up", offset_m=(0.0, 0.0, 0.0)
) -> tuple[np.ndarray, np.ndarray]:
    """The calibration from a rigid body on the robot's base (its mean pose over the take).

    The body's axes must be along the robot's after the axis mapping (Motive's "reset
    orientation" with the base square to the robot's X towards actuator 0 of module 1), and its
    pivot at the base centre; ``offset_m`` is where the base centre is in the body's frame
    (robot axes, m) when the pivot is elsewhere, e.g. (0, 0, -0.005) for a pivot 5 mm above it.

    Parameters
    ----------
    take : MotiveTake
        The take.
    name : str
        The base's rigid body.
    axes : str
        The axis mapping (see :func:`axis_matrix`).
    offset_m : array_like (3,) [m]
        The base centre in the body's frame (robot axes).

    Returns
    -------
    (R, t)
        p_robot = R p_zup + t.
    """
    tr = take.track(name)
    if tr.rotation is None:
        raise MocapError(f"{take.source}: {name!r} has no rotation columns: not a rigid body")
    A = axis_matrix(axes)
    ok = tr.visible & np.all(np.isfinite(tr.rotation), axis=1)
    if not ok.any():
        raise MocapError(f"{take.source}: {name!r} is never visible")
    p = tr.position[ok].mean(axis=0)
    q = tr.rotation[ok]
    q = q * np.where((q @ q[0]) < 0, -1.0, 1.0)[:, None]  # one hemisphere before averaging
    Rb = A @ matrix_from_quaternion(q.mean(axis=0)) @ A.T  # body orientation in the Z-up frame
    pb = A @ p
    R = Rb.T
    t = -R @ pb - np.asarray(offset_m, float)
    return R, t


# ---------------------------------------------------------------------------------------------
# time
# ---------------------------------------------------------------------------------------------


def resample(t_src, x_src, t_dst, max_gap_s: float = 0.05) -> np.ndarray:
    """Linear interpolation of x_src (T, D) at t_dst, NaN inside gaps longer than ``max_gap_s``.

    NaN rows of x_src (occlusions) are gaps; an instant outside the source's span is NaN.

    Parameters
    ----------
    t_src : array_like (T,) [s]
        Source times, increasing.
    x_src : array_like (T, ...)
        Source values.
    t_dst : array_like (K,) [s]
        Times wanted.
    max_gap_s : float [s]
        Longest gap interpolated over.

    Returns
    -------
    ndarray (K, ...)
    """
    t_src = np.asarray(t_src, float)
    x = np.asarray(x_src, float)
    x2 = x.reshape(len(t_src), -1)
    t_dst = np.asarray(t_dst, float)
    ok = np.all(np.isfinite(x2), axis=1)
    out = np.full((t_dst.size, x2.shape[1]), np.nan)
    if ok.sum() < 2:
        return out.reshape((t_dst.size,) + x.shape[1:])
    ts, xs = t_src[ok], x2[ok]
    i = np.searchsorted(ts, t_dst)
    inside = (i > 0) & (i < ts.size)
    exact = np.isin(t_dst, ts)
    i_c = np.clip(i, 1, ts.size - 1)
    t0, t1 = ts[i_c - 1], ts[i_c]
    gap_ok = (t1 - t0) <= max_gap_s + 1e-12
    w = np.where(t1 > t0, (t_dst - t0) / np.where(t1 > t0, t1 - t0, 1.0), 0.0)[:, None]
    val = xs[i_c - 1] * (1 - w) + xs[i_c] * w
    use = (inside & gap_ok) | exact
    out[use] = val[use]
    if exact.any():
        j = np.searchsorted(ts, t_dst[exact])
        out[np.flatnonzero(exact)] = xs[np.clip(j, 0, ts.size - 1)]
    return out.reshape((t_dst.size,) + x.shape[1:])


def estimate_time_offset(t_obs, p_obs, t_mocap, p_mocap, max_lag_s: float = 2.0, step_s: float = 0.005) -> float:
    """The offset o with p_mocap(t + o) best matching p_obs(t) (mean-removed least squares).

    Use it when the mocap take and the sensor log were not started together:
    ``compare(..., time_offset_s=o)``.

    Parameters
    ----------
    t_obs : array_like (T,) [s]
    p_obs : array_like (T, 3) [m]
        The observer's output.
    t_mocap : array_like (S,) [s]
    p_mocap : array_like (S, 3) [m]
        Mocap, in the robot frame.
    max_lag_s : float [s]
        Offsets searched: -max_lag_s .. max_lag_s.
    step_s : float [s]
        Search step.
    """
    t_obs = np.asarray(t_obs, float)
    p_obs = np.asarray(p_obs, float)
    best, best_cost = 0.0, math.inf
    for lag in np.arange(-max_lag_s, max_lag_s + step_s / 2, step_s):
        m = resample(t_mocap, p_mocap, t_obs + lag)
        ok = np.all(np.isfinite(m), axis=1) & np.all(np.isfinite(p_obs), axis=1)
        if ok.sum() < 10:
            continue
        e = (m[ok] - m[ok].mean(axis=0)) - (p_obs[ok] - p_obs[ok].mean(axis=0))
        cost = float(np.mean(np.sum(e * e, axis=1)))
        if cost < best_cost:
            best, best_cost = float(lag), cost
    return best


# ---------------------------------------------------------------------------------------------
# the observer's output and the table
# ---------------------------------------------------------------------------------------------


def read_pose_csv(path_or_text) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Read ``softtwin observe``'s output: (t (T,) [s], tip (T, 3) [m], platforms (T, M, 3) [m]).

    Parameters
    ----------
    path_or_text : str or os.PathLike
        The CSV file, or its text (when it starts with the ``t_s`` header).
    """
    p = Path(path_or_text) if not str(path_or_text).lstrip().startswith("t_s") else None
    text = p.read_text(encoding="utf-8") if p is not None else str(path_or_text)
    src = str(p) if p is not None else "<pose csv>"
    rows = list(csv.reader(io.StringIO(text)))
    if not rows or rows[0][0] != "t_s":
        raise MocapError(f"{src}:1: expected the header of `softtwin observe` (t_s,m1_x_mm,...,tip_z_mm)")
    head = rows[0]
    try:
        data = np.array([[float(c) if c.strip() else np.nan for c in r] for r in rows[1:] if r], float)
    except ValueError as exc:
        raise MocapError(f"{src}: not numeric: {exc}") from None
    data = data.reshape(-1, len(head))
    col = {h: k for k, h in enumerate(head)}
    tip = np.stack([data[:, col[f"tip_{a}_mm"]] for a in "xyz"], axis=1) * 1e-3
    M = sum(1 for h in head if re.fullmatch(r"m\d+_x_mm", h))
    plats = (
        np.stack([np.stack([data[:, col[f"m{i + 1}_{a}_mm"]] for a in "xyz"], axis=1) for i in range(M)], axis=1) * 1e-3
        if M
        else np.zeros((len(data), 0, 3))
    )
    return data[:, 0], tip, plats


@dataclass
class Comparison:
    """Observer against mocap at common instants.

    Attributes
    ----------
    t : ndarray (K,) [s]
        Observer times used.
    estimate, truth : ndarray (K, 3) [m]
    table : dict
        :func:`softtwin.evaluation.error_table` (mm).
    skipped : int
        Instants left out (occluded, outside the take, unknown estimate).
    time_offset_s : float
    """

    t: np.ndarray
    estimate: np.ndarray
    truth: np.ndarray
    table: dict
    skipped: int
    time_offset_s: float


def compare(
    t_obs,
    p_obs,
    t_mocap,
    p_mocap,
    *,
    period_s: float | None = 0.1,
    time_offset_s: float = 0.0,
    max_gap_s: float = 0.05,
    start_s: float | None = None,
) -> Comparison:
    """The paper's table for an observer's positions against mocap positions (robot frame, m).

    Parameters
    ----------
    t_obs : array_like (T,) [s]
    p_obs : array_like (T, 3) [m]
        The observer's output.
    t_mocap : array_like (S,) [s]
    p_mocap : array_like (S, 3) [m]
        Mocap, already in the robot frame (:func:`to_robot`); NaN where occluded.
    period_s : float [s] or None
        Sample the observer every ``period_s`` (the paper: 0.1 s); None: every observer row.
    time_offset_s : float [s]
        Mocap time = observer time + offset.
    max_gap_s : float [s]
        Longest occlusion interpolated over.
    start_s : float [s], optional
        Leave out earlier observer times (a tare window, the filter's start).
    """
    t_obs = np.asarray(t_obs, float)
    p_obs = np.asarray(p_obs, float).reshape(-1, 3)
    keep = np.ones(t_obs.size, bool) if start_s is None else t_obs >= start_s
    if period_s:
        grid = np.arange(t_obs[keep][0], t_obs[keep][-1] + 1e-9, period_s) if keep.any() else np.array([])
        idx = np.clip(np.searchsorted(t_obs, grid), 0, t_obs.size - 1)
        idx = np.unique(idx)
    else:
        idx = np.flatnonzero(keep)
    t_s, est = t_obs[idx], p_obs[idx]
    truth = resample(t_mocap, p_mocap, t_s + time_offset_s, max_gap_s)
    ok = np.all(np.isfinite(truth), axis=1) & np.all(np.isfinite(est), axis=1)
    if ok.sum() < 2:
        raise MocapError("compare: fewer than 2 common instants (check the time offset and the body name)")
    return Comparison(
        t_s[ok], est[ok], truth[ok], error_table(est[ok], truth[ok]), int((~ok).sum()), float(time_offset_s)
    )


def format_comparison(cmp: Comparison, robot_length_m: float | None = None, title: str = "") -> str:
    """The table as ``softtwin experiment`` prints it, with the sample count.

    Parameters
    ----------
    cmp : Comparison
        What :func:`compare` returned.
    robot_length_m : float, optional [m]
        The robot's length, for the error in % of it.
    title : str
        First words of the header (default "observer vs motion capture").
    """
    head = title or "observer vs motion capture"
    return (
        f"{head}: {cmp.t.size} instants ({cmp.skipped} left out), time offset {cmp.time_offset_s + 0.0:+.3f} s\n"
        + format_table(cmp.table, robot_length_m)
    )


# ---------------------------------------------------------------------------------------------
# command line
# ---------------------------------------------------------------------------------------------


def register(subparsers) -> argparse.ArgumentParser:
    """Add the ``mocap`` subcommand to ``softtwin``'s subparsers.

    Parameters
    ----------
    subparsers : argparse._SubParsersAction
        What ``ArgumentParser.add_subparsers`` returned.
    """
    p = subparsers.add_parser(
        "mocap",
        help="compare an observer's output with an OptiTrack Motive CSV take",
        description="Read a Motive CSV export, put a tracked body into the robot's "
        "frame and print the paper's error table against `softtwin observe`'s output.",
    )
    _arguments(p)
    p.set_defaults(func=_cmd)
    return p


def _arguments(p) -> None:
    p.add_argument("take", help="Motive CSV export")
    p.add_argument("observed", help="`softtwin observe` output CSV (t_s,...,tip_z_mm)")
    p.add_argument("--body", default=None, help="tracked tip body or marker (default: the first rigid body)")
    p.add_argument(
        "--platform", type=int, default=None, metavar="I", help="compare upper platform I instead of the tip"
    )
    p.add_argument("--axes", default="y-up", help="Motive axis convention: y-up (default), z-up or e.g. x,-z,y")
    p.add_argument("--base", metavar="BODY", help="rigid body on the robot base (its pose = the robot frame)")
    p.add_argument(
        "--calibration", metavar="FILE", help="4x4 matrix (whitespace/commas) mapping Z-up mocap to the robot frame [m]"
    )
    p.add_argument(
        "--time-offset-s",
        type=float,
        default=None,
        metavar="S",
        help="mocap time = observer time + S (default: estimated)",
    )
    p.add_argument("--period-s", type=float, default=0.1, help="sampling period (default 0.1 s, as the paper)")
    p.add_argument("--start-s", type=float, default=None, help="leave out observer times before S")
    p.add_argument("--max-gap-s", type=float, default=0.05, help="longest occlusion interpolated (default 0.05 s)")
    p.add_argument("--robot", help="robot TOML (for the error in %% of its length)")


def _cmd(args) -> int:
    take = read_motive_csv(args.take)
    body = args.body or next(iter(take.names("Rigid Body")), None)
    if body is None:
        raise MocapError(f"{args.take}: no rigid body: give --body NAME")
    cal: tuple[np.ndarray, np.ndarray] | np.ndarray | None = None  # (R, t) or a 4x4 matrix
    if args.base:
        cal = calibration_from_body(take, args.base, args.axes)
    elif args.calibration:
        cal = np.loadtxt(args.calibration, delimiter=None if "," not in Path(args.calibration).read_text() else ",")
    p_m = to_robot(take.track(body).position, args.axes, cal)
    t_obs, tip, plats = read_pose_csv(args.observed)
    p_obs = tip if args.platform is None else plats[:, args.platform - 1]
    offset = args.time_offset_s
    if offset is None:
        offset = estimate_time_offset(t_obs, p_obs, take.t, p_m)
    cmp = compare(
        t_obs,
        p_obs,
        take.t,
        p_m,
        period_s=args.period_s,
        time_offset_s=offset,
        max_gap_s=args.max_gap_s,
        start_s=args.start_s,
    )
    length = None
    if args.robot:
        from softtwin.model.robot import load_robot

        length = load_robot(args.robot).rest_height()
    print(format_comparison(cmp, length, f"{Path(args.observed).name} vs {body} in {Path(args.take).name}"))
    return 0


def main(argv: list[str] | None = None) -> int:
    """``python -m softtwin.mocap TAKE.csv OBSERVED.csv [options]``; exit status.

    Parameters
    ----------
    argv : list of str, optional
        The arguments (default ``sys.argv[1:]``).
    """
    p = argparse.ArgumentParser(prog="python -m softtwin.mocap", description=__doc__.splitlines()[0])
    _arguments(p)
    args = p.parse_args(argv)
    try:
        return _cmd(args)
    except (MocapError, ValueError, OSError) as exc:
        print(f"softtwin mocap: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
