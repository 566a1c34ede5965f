"""The sensor log CSV of docs/design.md and the pose CSV that ``softtwin observe`` writes.

Input: ``t_s,m1_tof_mm,m1_roll_deg,m1_pitch_deg,m2_tof_mm,...`` (seconds, mm, degrees). An
empty cell means that sensor gave no new reading at that time. Rows are in time order.

Output: ``t_s,m1_x_mm,m1_y_mm,m1_z_mm,...,tip_x_mm,tip_y_mm,tip_z_mm``, one row per input row.

Bad input is refused with a :class:`LogError` naming the line (1 = header), the column and the
reason; nothing is returned half-read.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

import numpy as np

_SENSOR_RE = re.compile(r"^m([1-9][0-9]*)_(tof_mm|roll_deg|pitch_deg)$")
_KINDS = ("tof_mm", "roll_deg", "pitch_deg")
_SUSPECT = re.compile(r"[^0-9eE+\-., \t\r]")


class LogError(ValueError):
    """A bad sensor log.

    Parameters
    ----------
    source : str
        The file (or ``"<sensors>"``).
    line : int
        1-based line number (1 = the header).
    column : str or None
        The column's name, None when the error is not about one.
    reason : str
        What is wrong.
    """

    def __init__(self, source: str, line: int, column: str | None, reason: str):
        self.source, self.line, self.column, self.reason = source, line, column, reason
        where = f"{source}:{line}" + (f": column {column}" if column else "")
        super().__init__(f"{where}: {reason}")


@dataclass
class SensorLog:
    """A sensor log in SI units.

    Attributes
    ----------
    t : ndarray (T,) [s]
    tof : ndarray (T, M) [m]
    roll, pitch : ndarray (T, M) [rad]
        NaN where the sensor gave no new reading.
    """

    t: np.ndarray
    tof: np.ndarray
    roll: np.ndarray
    pitch: np.ndarray

    @property
    def n_modules(self) -> int:
        return self.tof.shape[1]


def sensor_header(n_modules: int) -> list[str]:
    """The input header: ``t_s``, then ``mI_tof_mm``, ``mI_roll_deg``, ``mI_pitch_deg`` per module.

    Parameters
    ----------
    n_modules : int
    """
    return ["t_s"] + [f"m{i}_{k}" for i in range(1, n_modules + 1) for k in _KINDS]


def pose_header(n_modules: int) -> list[str]:
    """The output header: ``t_s``, ``mI_x_mm`` ... per module, then ``tip_x_mm`` ... ``tip_z_mm``.

    Parameters
    ----------
    n_modules : int
    """
    cols = ["t_s"]
    for i in range(1, n_modules + 1):
        cols += [f"m{i}_x_mm", f"m{i}_y_mm", f"m{i}_z_mm"]
    return cols + ["tip_x_mm", "tip_y_mm", "tip_z_mm"]


def _parse_header(line: str, source: str, n_modules: int | None) -> list[tuple[int, int]]:
    """Map each column to (module index, kind index); (-1, -1) for t_s."""
    names = [c.strip() for c in line.rstrip("\r\n").split(",")]
    if not names or names[0] != "t_s":
        raise LogError(source, 1, names[0] if names else None, "the first column must be t_s")
    seen: dict[str, int] = {}
    out = [(-1, -1)]
    modules = set()
    for j, name in enumerate(names[1:], start=2):
        if name in seen or name == "t_s":
            raise LogError(source, 1, name, f"duplicate column (also column {seen.get(name, 1)})")
        seen[name] = j
        m = _SENSOR_RE.match(name)
        if not m:
            raise LogError(source, 1, name, "unknown column (expected t_s, mI_tof_mm, mI_roll_deg, mI_pitch_deg)")
        mod = int(m.group(1)) - 1
        modules.add(mod)
        out.append((mod, _KINDS.index(m.group(2))))
    M = max(modules) + 1 if modules else 0
    if n_modules is not None and M != n_modules:
        raise LogError(source, 1, None, f"the log has {M} modules, the robot has {n_modules}")
    for mod in range(M):
        for k in _KINDS:
            if f"m{mod + 1}_{k}" not in seen:
                raise LogError(source, 1, f"m{mod + 1}_{k}", "missing column")
    return out


def _slow_parse(lines: list[str], source: str, ncols: int, names: list[str]) -> np.ndarray:
    """Cell-by-cell parse that finds and names the first bad cell."""
    data = np.empty((len(lines), ncols))
    for r, line in enumerate(lines):
        lineno = r + 2
        cells = line.rstrip("\r\n").split(",")
        if len(cells) != ncols:
            raise LogError(source, lineno, None, f"expected {ncols} cells, got {len(cells)}")
        for c, cell in enumerate(cells):
            cell = cell.strip()
            if cell == "":
                if c == 0:
                    raise LogError(source, lineno, "t_s", "the time must not be empty")
                data[r, c] = np.nan
                continue
            try:
                v = float(cell)
            except ValueError:
                raise LogError(source, lineno, names[c], f"not a number: {cell!r}") from None
            if not math.isfinite(v):
                raise LogError(source, lineno, names[c], f"not a finite number: {cell!r}")
            data[r, c] = v
    return data


def _fast_parse(lines: list[str], ncols: int) -> np.ndarray | None:
    """numpy's C conversion of the whole table; None when anything is unusual (the slow path
    then finds and names the problem)."""
    if any(line.count(",") != ncols - 1 for line in lines):
        return None
    text = ",".join(lines)
    if _SUSPECT.search(text):
        return None  # nan/inf spelled out, or anything but digits, signs, dots, exponents
    cells = text.split(",")
    if any(c == "" for c in cells[::ncols]):
        return None  # an empty time
    try:
        data = np.array([c or "nan" for c in cells], dtype=float)
    except ValueError:
        return None
    return data.reshape(len(lines), ncols)


def parse_sensor_csv(text: str, source: str = "<sensors>", n_modules: int | None = None) -> SensorLog:
    """Parse a sensor log.

    Parameters
    ----------
    text : str
        The whole CSV.
    source : str
        Named in errors (the file).
    n_modules : int, optional
        Refuse a log whose module count differs.

    Raises
    ------
    LogError
        Unknown or missing column, a bad cell, a wrong cell count, time going backwards, ...
    """
    if text.startswith("\ufeff"):
        text = text[1:]
    lines = text.splitlines()
    while lines and not lines[-1].strip():
        lines.pop()
    if not lines:
        raise LogError(source, 1, None, "empty file: a header t_s,m1_tof_mm,... is required")
    cols = _parse_header(lines[0], source, n_modules)
    names = [c.strip() for c in lines[0].split(",")]
    body = lines[1:]
    ncols = len(cols)
    M = (ncols - 1) // 3
    for r, line in enumerate(body):
        if not line.strip():
            raise LogError(source, r + 2, None, "empty line")
    data = None
    if body:
        data = _fast_parse(body, ncols)
        if data is None:
            data = _slow_parse(body, source, ncols, names)
    else:
        data = np.empty((0, ncols))
    t = data[:, 0]
    back = np.flatnonzero(np.diff(t) < 0)
    if back.size:
        r = int(back[0]) + 1
        raise LogError(source, r + 2, "t_s", f"time goes backwards ({t[r]} s after {t[r - 1]} s)")
    out = {k: np.full((len(t), M), np.nan) for k in range(3)}
    for c, (mod, kind) in enumerate(cols[1:], start=1):
        out[kind][:, mod] = data[:, c]
    return SensorLog(
        t=t.copy(),
        tof=out[0] * 1e-3,
        roll=np.deg2rad(out[1]),
        pitch=np.deg2rad(out[2]),
    )


def read_sensor_csv(path, n_modules: int | None = None) -> SensorLog:
    """Read a sensor log file (see :func:`parse_sensor_csv`).

    Parameters
    ----------
    path : str or os.PathLike
        The CSV file (UTF-8).
    n_modules : int, optional
        Refuse a log whose module count differs.
    """
    try:
        with open(path, encoding="utf-8") as f:
            text = f.read()
    except UnicodeDecodeError as exc:
        raise LogError(str(path), 1, None, f"not UTF-8 text ({exc.reason} at byte {exc.start})") from None
    except OSError as exc:
        raise LogError(str(path), 1, None, f"cannot read: {exc.strerror or exc}") from None
    return parse_sensor_csv(text, str(path), n_modules)


def format_sensor_csv(t, tof, roll, pitch) -> str:
    """Write a sensor log as CSV text (mm, deg; NaN = empty cell).

    Parameters
    ----------
    t : array_like (T,) [s]
    tof : array_like (T, M) [m]
    roll, pitch : array_like (T, M) [rad]
    """
    t = np.asarray(t, dtype=float)
    M = np.asarray(tof).shape[1]
    cols = [t]
    for i in range(M):
        cols += [np.asarray(tof)[:, i] * 1e3, np.rad2deg(np.asarray(roll)[:, i]), np.rad2deg(np.asarray(pitch)[:, i])]
    fmts = ["%.4f"] + ["%.0f", "%.3f", "%.3f"] * M
    return _format_rows(sensor_header(M), np.column_stack(cols), fmts)


def format_pose_csv(t, p_upper, p_tip) -> str:
    """The ``observe`` output: platform centres and tip in mm; empty cells for NaN rows.

    Parameters
    ----------
    t : ndarray (T,) [s]
    p_upper : ndarray (T, M, 3) [m]
    p_tip : ndarray (T, 3) [m]
    """
    t = np.asarray(t, dtype=float)
    T, M, _ = p_upper.shape
    data = np.column_stack([t, p_upper.reshape(T, 3 * M) * 1e3, p_tip * 1e3])
    return _format_rows(pose_header(M), data, ["%.4f"] + ["%.3f"] * (3 * M + 3))


def _format_rows(header: list[str], data: np.ndarray, fmts: list[str]) -> str:
    fmt = ",".join(fmts) + "\n"
    # one formatting call for the whole table (the loop runs in C); NaN cells print as "nan",
    # which no number contains, and become empty cells
    text = (fmt * len(data)) % tuple(data.ravel().tolist())
    return ",".join(header) + "\n" + text.replace("nan", "")


__all__ = [
    "LogError",
    "SensorLog",
    "format_pose_csv",
    "format_sensor_csv",
    "parse_sensor_csv",
    "pose_header",
    "read_sensor_csv",
    "sensor_header",
]
