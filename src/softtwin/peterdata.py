"""Parsers for the real PETER measurement files (the repository's ``data/peter/``).

These are the only real measurements the project has (see ``data/peter/README.md``: where
they come from, their licence, what they show).
The files were written by the upstream logging scripts and carry their artefacts; the
parsers here read them defensively and never raise on bad content: every line that cannot
be used is skipped and reported as a :class:`LineIssue` (1-based line number, the text, the
reason). Only a missing or unreadable *file* raises (``OSError``).

Formats
-------
``tof-step-responses/*.csv``
    ``;``-separated, no header: s since start; s since last inflate command; s since last
    vent command; cumulative inflation [ms]; TOF [mm]. The cumulative column grows by N on an
    inflate command of N ms and shrinks by N on a vent command, which opened the vent valve
    for ``vent_ratio`` x N ms (3.5 in the upstream protocol). Artefacts handled:

    - ``VL53L0X test`` in the TOF column: the sketch's banner, printed after every board
      reset (opening the port resets the Arduino). Recorded in ``reset_t_s``.
    - a UTF-8 byte-order mark at the start of one file.
    - a burst of stale lines at the start of three files: readings buffered by the OS from
      before the port was opened, read out within a few ms of each other and followed by a
      board reset. They are kept but flagged ``stale`` (they are not from this session).
    - a truncated first line (``9``): the port was opened mid-line. Flagged as an issue.
    - (defensively) empty lines, CRLF, wrong field counts, non-numeric or non-finite cells,
      time going backwards, VL53L0X sentinel values (0, 8190, 8191 mm, out of range).

``tof-stream/*.csv``
    one TOF value per line (mm, no timestamps, about 7 Hz), optionally with the moving means
    ``Each5`` and ``Each10`` (a mean of 9 despite its name) as further ``;`` columns.
``tof-stream/*-inputs.txt``
    the list of commands applied during the stream: ``1000``, ``500+500`` (pulses in ms) or
    free-text notes (``Empuje manual``: a manual push).
``camera-heights/*.csv``
    one height per line at 30 fps (raw files in pixels, ``-1`` = tracking lost), or the
    ``time_length_heights_filtered.csv`` table: inflation time [ms] (empty while holding),
    then one column per repetition [mm].

Everything returned is SI (s, m) with the unit in the field name.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

# the upstream protocol's: a vent command for N ms of cumulative inflation opens the vent for 3.5 N
from softtwin.serial.protocol import VENT_RATIO

__all__ = [
    "LineIssue",
    "StepResponseLog",
    "TofStream",
    "StreamInput",
    "CameraHeights",
    "DATA_ENV",
    "DEFAULT_DATA_DIR",
    "peter_data_dir",
    "require_peter_data_dir",
    "step_response_files",
    "load_step_response",
    "load_step_responses",
    "load_tof_stream",
    "load_stream_inputs",
    "load_camera_heights",
    "TOF_SENTINELS_MM",
]

#: VL53L0X readings that mean "no target / out of range", not a distance [mm].
TOF_SENTINELS_MM = (0, 8190, 8191)
#: Text the sketch prints after each board reset.
RESET_BANNER = "VL53L0X test"

# Lines of the opening burst arrive within a few ms of each other (OS buffer read out at
# once); live samples are ~0.14 s apart. 0.02 s separates the two with a wide margin.
_BURST_GAP_S = 0.02
# Two reconstructed command times closer than this are the same command (rows repeat
# t - since to ~1e-9 s; commands are >= 1.8 s apart in the data).
_SAME_COMMAND_S = 0.01


@dataclass(frozen=True)
class LineIssue:
    """A line that was skipped or flagged.

    Attributes
    ----------
    line : int
        1-based line number.
    text : str
        The line (clipped to 80 characters; empty when the issue spans lines).
    reason : str
        Why it was skipped or flagged.
    """

    line: int
    text: str
    reason: str

    def __str__(self) -> str:
        return f"line {self.line}: {self.reason}: {self.text!r}"


def _clip_text(s: str, n: int = 80) -> str:
    return s if len(s) <= n else s[: n - 3] + "..."


def _read_lines(path: Path) -> list[str]:
    """Read a text file as lines, tolerating a BOM, CRLF and undecodable bytes."""
    raw = Path(path).read_bytes()
    text = raw.decode("utf-8-sig", errors="replace")
    return text.splitlines()


#: Environment variable that names another folder of PETER data.
DATA_ENV = "SOFTTWIN_PETER_DATA"

#: The repository's ``data/peter``, found from this file (``src/softtwin/peterdata.py``): present
#: in a checkout and in an editable install; absent when the package is installed from a wheel.
DEFAULT_DATA_DIR = Path(__file__).resolve().parents[2] / "data" / "peter"


def _data_dir_candidate() -> Path:
    env = os.environ.get(DATA_ENV)
    return Path(env) if env else DEFAULT_DATA_DIR


def peter_data_dir() -> Path | None:
    """Folder of the real PETER data, or None when it is absent.

    ``$SOFTTWIN_PETER_DATA`` if set, else the repository's ``data/peter`` (found relative to
    the package source). :func:`require_peter_data_dir` raises with an explanation instead.
    """
    cand = _data_dir_candidate()
    return cand if cand.is_dir() else None


def require_peter_data_dir() -> Path:
    """Folder of the real PETER data; ``FileNotFoundError`` saying where it looked when absent."""
    cand = _data_dir_candidate()
    if cand.is_dir():
        return cand
    if os.environ.get(DATA_ENV):
        where = f"{cand} (from ${DATA_ENV})"
    else:
        where = f"{cand} (the repository's data/peter, relative to the package source)"
    raise FileNotFoundError(
        f"real PETER data not found: looked in {where}, which is not a folder. The data ship with "
        f"the softtwin repository (data/peter/), not with an installed package: set {DATA_ENV} to "
        f"that folder, e.g. export {DATA_ENV}=/path/to/softtwin/data/peter"
    )


def step_response_files(data_dir: Path | None = None) -> list[Path]:
    """The TOF step-response files, sorted by name.

    Parameters
    ----------
    data_dir : Path, optional
        The data folder (default :func:`require_peter_data_dir`, which raises when none is
        found); one without ``tof-step-responses/`` gives an empty list.
    """
    d = require_peter_data_dir() if data_dir is None else Path(data_dir)
    if not (d / "tof-step-responses").is_dir():
        return []
    return sorted((d / "tof-step-responses").glob("*.csv"))


# ---------------------------------------------------------------------------------------
# tof-step-responses
# ---------------------------------------------------------------------------------------


@dataclass(frozen=True)
class StepResponseLog:
    """One TOF step-response file, parsed.

    Attributes
    ----------
    path : Path
    line : ndarray (k,) int
        1-based source line of each sample.
    t_s : ndarray (k,) [s]
        host time since the logging script started.
    since_inflate_s, since_vent_s : ndarray (k,) [s]
        time since the last inflate / vent command (equal to ``t_s`` before the first one).
    cumulative_inflation_s : ndarray (k,) [s]
        the script's running sum: + N for an inflate of N, - N for a vent (can go negative).
    tof_m : ndarray (k,) [m]
        TOF reading (whole mm in the file).
    stale : ndarray (k,) bool
        sample buffered from before this session (opening burst, see module docstring).
    reset_t_s : ndarray (r,) [s]
        times of the ``VL53L0X test`` banner lines (board resets).
    inflate_start_s, inflate_duration_s : ndarray (p,) [s]
        reconstructed inflate pulses: command time ``t - since_inflate`` and the increase of
        the cumulative column.
    vent_start_s, vent_duration_s : ndarray (q,) [s]
        reconstructed vent pulses: ``vent_ratio`` x the decrease of the cumulative column
        (the vent time itself is not logged; ``vent_ratio`` is the upstream protocol's).
    issues : tuple of LineIssue
    """

    path: Path
    line: np.ndarray
    t_s: np.ndarray
    since_inflate_s: np.ndarray
    since_vent_s: np.ndarray
    cumulative_inflation_s: np.ndarray
    tof_m: np.ndarray
    stale: np.ndarray
    reset_t_s: np.ndarray
    inflate_start_s: np.ndarray
    inflate_duration_s: np.ndarray
    vent_start_s: np.ndarray
    vent_duration_s: np.ndarray
    issues: tuple[LineIssue, ...] = field(default_factory=tuple)

    @property
    def name(self) -> str:
        return Path(self.path).name

    @property
    def live(self) -> np.ndarray:
        """Mask (k,) bool of the samples from this session (not stale)."""
        return ~self.stale

    @property
    def n_commands(self) -> int:
        return int(self.inflate_start_s.size + self.vent_start_s.size)

    def commands(self) -> list[tuple[float, int, float]]:
        """The pulses in time order as ``(start_s, valve, duration_s)``, valve +1 inflate, -1 vent."""
        ev = [(float(t), 1, float(d)) for t, d in zip(self.inflate_start_s, self.inflate_duration_s)]
        ev += [(float(t), -1, float(d)) for t, d in zip(self.vent_start_s, self.vent_duration_s)]
        return sorted(ev)


def _parse_float(s: str) -> float | None:
    try:
        v = float(s)
    except ValueError:
        return None
    return v if math.isfinite(v) else None


def _reconstruct_pulses(
    t: np.ndarray, since: np.ndarray, cum: np.ndarray, sign: int
) -> tuple[list[int], np.ndarray, np.ndarray]:
    """Command rows, times and cumulative steps for one command kind.

    A command is visible as ``since < t`` (a command has happened) with a new value of
    ``t - since`` (the command time). Returns the row index of the first sample after each
    command, the command times [s] and the signed change of the cumulative column [s].
    """
    rows: list[int] = []
    times: list[float] = []
    steps: list[float] = []
    tc = t - since
    last = None
    for i in range(t.size):
        if since[i] >= t[i] - 1e-6:  # no command yet
            continue
        if last is not None and abs(tc[i] - last) < _SAME_COMMAND_S:
            continue
        rows.append(i)
        last = tc[i]
        # the command time is the same on every row until the next command: use the median
        j = i + 1
        while j < t.size and abs(tc[j] - tc[i]) < _SAME_COMMAND_S:
            j += 1
        times.append(float(np.median(tc[i:j])))
        prev = cum[i - 1] if i > 0 else 0.0
        steps.append(float(cum[i] - prev))
    return rows, np.asarray(times, float), np.asarray(steps, float)


def load_step_response(path: str | os.PathLike, vent_ratio: float = VENT_RATIO) -> StepResponseLog:
    """Parse one ``tof-step-responses`` file.

    Parameters
    ----------
    path : path-like
    vent_ratio : float
        vent time / cumulative decrease (3.5 in the upstream protocol).

    Returns
    -------
    StepResponseLog
        Never raises on content; unusable lines are listed in ``issues``.
    """
    path = Path(path)
    lines = _read_lines(path)
    issues: list[LineIssue] = []
    rows: list[tuple[int, float, float, float, float, float]] = []
    resets: list[float] = []
    last_t = -math.inf
    for n, raw in enumerate(lines, start=1):
        s = raw.strip().lstrip("\ufeff")
        if not s:
            continue
        parts = [p.strip() for p in s.split(";")]
        if len(parts) != 5:
            issues.append(LineIssue(n, _clip_text(raw), f"expected 5 ';'-separated fields, got {len(parts)}"))
            continue
        nums = [v for v in (_parse_float(p) for p in parts[:4]) if v is not None]
        if len(nums) != 4:
            issues.append(LineIssue(n, _clip_text(raw), "non-numeric time or cumulative field"))
            continue
        t, since_in, since_v, cum_ms = nums
        if parts[4] == RESET_BANNER:
            resets.append(t)
            continue
        z = _parse_float(parts[4])
        if z is None:
            issues.append(LineIssue(n, _clip_text(raw), "non-numeric TOF reading"))
            continue
        if z in TOF_SENTINELS_MM or z < 0:
            issues.append(LineIssue(n, _clip_text(raw), f"TOF sentinel / out-of-range value {parts[4]}"))
            continue
        if t < last_t:
            issues.append(LineIssue(n, _clip_text(raw), f"time goes backwards ({t} < {last_t})"))
            continue
        last_t = t
        rows.append((n, t, since_in, since_v, cum_ms, z))

    if rows:
        a = np.array(rows, dtype=float)
    else:
        a = np.zeros((0, 6))
    line = a[:, 0].astype(int)
    t_s, si, sv, cum = a[:, 1], a[:, 2], a[:, 3], a[:, 4] / 1000.0
    tof_mm = a[:, 5]
    reset_t = np.asarray(resets, float)

    # --- stale opening burst ----------------------------------------------------------
    stale = np.zeros(t_s.size, bool)
    if reset_t.size and t_s.size:
        # nothing logged before the first board reset can be from this session
        stale = t_s < reset_t[0]
    elif t_s.size > 2:
        # no banner: the burst is the opening run of lines a few ms apart
        dt = np.diff(t_s)
        k = 0
        while k < dt.size and dt[k] < _BURST_GAP_S:
            k += 1
        if k >= 2:
            stale[: k + 1] = True
    if stale.any():
        k = int(stale.sum())
        issues.append(
            LineIssue(
                int(line[0]),
                "",
                f"{k} stale buffered readings at the start (lines {line[0]}-{line[k - 1]}), kept but flagged",
            )
        )
    # the port may be opened mid-line: a first line that disagrees wildly with the readings
    # after it was cut (the file's ``9``), whatever its other fields say
    first_text = next((k for k, l in enumerate(lines, start=1) if l.strip()), 0)
    if t_s.size > 5 and line[0] == first_text:
        ref = float(np.median(tof_mm[1:11]))
        if abs(tof_mm[0] - ref) > max(10.0, 0.3 * ref):
            issues.append(
                LineIssue(
                    int(line[0]),
                    _clip_text(lines[line[0] - 1]),
                    f"truncated first line (reading {tof_mm[0]:g} mm, ~{ref:g} mm after it), flagged stale",
                )
            )
            stale[0] = True

    # --- command timeline -------------------------------------------------------------
    live = ~stale
    idx = np.flatnonzero(live)
    tl, sil, svl, cuml = t_s[idx], si[idx], sv[idx], cum[idx]
    r_in, t_in, d_in = _reconstruct_pulses(tl, sil, cuml, +1)
    r_v, t_v, d_v = _reconstruct_pulses(tl, svl, cuml, -1)
    inflate_dur = d_in.copy()
    vent_dur = -d_v * vent_ratio
    for r, d in zip(r_in, d_in):
        if d <= 0:
            issues.append(
                LineIssue(
                    int(line[idx[r]]),
                    _clip_text(lines[line[idx[r]] - 1]),
                    f"inflate command without a positive cumulative step ({d * 1000:g} ms)",
                )
            )
    for r, d in zip(r_v, d_v):
        if d >= 0:
            issues.append(
                LineIssue(
                    int(line[idx[r]]),
                    _clip_text(lines[line[idx[r]] - 1]),
                    f"vent command without a negative cumulative step ({d * 1000:g} ms)",
                )
            )
    # the cumulative column must only change on a command row
    cmd_rows = set(r_in) | set(r_v)
    dc = np.diff(cuml)
    for j in np.flatnonzero(np.abs(dc) > 1e-9):
        if j + 1 not in cmd_rows:
            r = int(line[idx[j + 1]])
            issues.append(LineIssue(r, _clip_text(lines[r - 1]), "cumulative inflation changed without a command"))
    keep_in = inflate_dur > 0
    keep_v = vent_dur > 0
    return StepResponseLog(
        path=path,
        line=line,
        t_s=t_s,
        since_inflate_s=si,
        since_vent_s=sv,
        cumulative_inflation_s=cum,
        tof_m=tof_mm / 1000.0,
        stale=stale,
        reset_t_s=reset_t,
        inflate_start_s=t_in[keep_in],
        inflate_duration_s=inflate_dur[keep_in],
        vent_start_s=t_v[keep_v],
        vent_duration_s=vent_dur[keep_v],
        issues=tuple(issues),
    )


def load_step_responses(data_dir: Path | None = None, vent_ratio: float = VENT_RATIO) -> list[StepResponseLog]:
    """Every step-response file of the data folder, parsed.

    Parameters
    ----------
    data_dir : Path, optional
        The data folder (see :func:`step_response_files`).
    vent_ratio : float
        Vent time per inflate time (see :func:`load_step_response`).
    """
    return [load_step_response(p, vent_ratio) for p in step_response_files(data_dir)]


# ---------------------------------------------------------------------------------------
# tof-stream
# ---------------------------------------------------------------------------------------


@dataclass(frozen=True)
class TofStream:
    """A timestamp-less TOF stream (about 7 Hz).

    Attributes
    ----------
    path : Path
        The file.
    line : ndarray (k,) int
    tof_m : ndarray (k,) [m]
        raw readings.
    mean5_m, mean9_m : ndarray (k,) [m]
        the upstream moving means (``Each5``, ``Each10`` = 9 samples), NaN where absent.
    issues : tuple of LineIssue
    """

    path: Path
    line: np.ndarray
    tof_m: np.ndarray
    mean5_m: np.ndarray
    mean9_m: np.ndarray
    issues: tuple[LineIssue, ...] = field(default_factory=tuple)


def load_tof_stream(path: str | os.PathLike) -> TofStream:
    """Parse a ``tof-stream`` file (one value per line, optionally ``;value;value``).

    Parameters
    ----------
    path : str or os.PathLike
        The file (values in mm).
    """
    path = Path(path)
    issues: list[LineIssue] = []
    out: list[tuple[int, float, float, float]] = []
    for n, raw in enumerate(_read_lines(path), start=1):
        s = raw.strip().lstrip("\ufeff")
        if not s:
            continue
        parts = [p.strip() for p in s.split(";")]
        if parts[0] == RESET_BANNER:
            continue  # header / reset banner
        z = _parse_float(parts[0])
        if z is None:
            issues.append(LineIssue(n, _clip_text(raw), "non-numeric TOF reading"))
            continue
        if z in TOF_SENTINELS_MM or z < 0:
            issues.append(LineIssue(n, _clip_text(raw), f"TOF sentinel / out-of-range value {parts[0]}"))
            continue
        extra = []
        for p in parts[1:3]:
            v = _parse_float(p) if p else None
            extra.append(np.nan if v is None else v)
        while len(extra) < 2:
            extra.append(np.nan)
        out.append((n, z, extra[0], extra[1]))
    a = np.array(out, float) if out else np.zeros((0, 4))
    return TofStream(path, a[:, 0].astype(int), a[:, 1] / 1000, a[:, 2] / 1000, a[:, 3] / 1000, tuple(issues))


@dataclass(frozen=True)
class StreamInput:
    """One entry of a stream's inputs list: pulses in ms, or a free-text note.

    Attributes
    ----------
    line : int
        1-based line number.
    text : str
        The entry as written.
    pulses_ms : tuple of int [ms]
        The pulses (``500+500`` -> ``(500, 500)``); empty for a note.
    """

    line: int
    text: str
    pulses_ms: tuple[int, ...]

    @property
    def is_note(self) -> bool:
        return not self.pulses_ms


def load_stream_inputs(path: str | os.PathLike) -> list[StreamInput]:
    """Parse a ``*-inputs.txt`` list (``1000``, ``500+500``, or notes such as ``Empuje manual``).

    Parameters
    ----------
    path : str or os.PathLike
        The file.
    """
    res = []
    for n, raw in enumerate(_read_lines(Path(path)), start=1):
        s = raw.strip().lstrip("\ufeff")
        if not s:
            continue
        try:
            pulses = tuple(int(p) for p in s.split("+"))
        except ValueError:
            pulses = ()
        res.append(StreamInput(n, s, pulses))
    return res


# ---------------------------------------------------------------------------------------
# camera-heights
# ---------------------------------------------------------------------------------------


@dataclass(frozen=True)
class CameraHeights:
    """Camera-tracked actuator heights at ``fps`` frames per second.

    Attributes
    ----------
    path : Path
        The file.
    t_s : ndarray (k,) [s]
        frame times, ``i / fps``.
    heights : ndarray (k, m)
        one column per series (1 for the raw files; the repetitions for the table), in
        ``unit`` (``"px"`` for the raw files, ``"m"`` for the table); NaN where tracking was
        lost (``-1``).
    unit : str
        ``"px"`` or ``"m"``: the unit of ``heights``.
    inflation_s : ndarray (k,) [s]
        the table's inflation-time column, NaN where empty (holding) or absent.
    issues : tuple of LineIssue
    """

    path: Path
    t_s: np.ndarray
    heights: np.ndarray
    unit: str
    inflation_s: np.ndarray
    issues: tuple[LineIssue, ...] = field(default_factory=tuple)

    @property
    def lost(self) -> np.ndarray:
        return np.isnan(self.heights)


def load_camera_heights(path: str | os.PathLike, fps: float = 30.0) -> CameraHeights:
    """Parse a camera-heights file: one pixel value per line, or the ``;`` table in mm.

    Parameters
    ----------
    path : str or os.PathLike
        The file.
    fps : float [Hz]
        Frame rate of the camera.
    """
    path = Path(path)
    issues: list[LineIssue] = []
    rows: list[list[float]] = []
    parsed: list[tuple[int, str, list[str]]] = []
    for n, raw in enumerate(_read_lines(path), start=1):
        s = raw.strip().lstrip("\ufeff")
        if s:
            parts = [p.strip() for p in s.split(";")]
            while len(parts) > 1 and parts[-1] == "":
                parts.pop()
            parsed.append((n, raw, parts))
    table = any(len(p) > 1 for _, _, p in parsed)
    # the table's width is that of most rows; a stray cell beyond it is reported and dropped
    widths = [len(p) for _, _, p in parsed]
    width = max(set(widths), key=widths.count) if widths else 1
    for n, raw, parts in parsed:
        if len(parts) > width:
            issues.append(
                LineIssue(n, _clip_text(raw), f"{len(parts) - width} stray cell(s) beyond column {width} ignored")
            )
            parts = parts[:width]
        vals = [(_parse_float(p) if p else np.nan) for p in parts]
        nums = [v for v in vals if v is not None]
        if len(nums) != len(vals):
            issues.append(LineIssue(n, _clip_text(raw), "non-numeric cell"))
            continue
        rows.append(nums)
    if not rows:
        return CameraHeights(path, np.zeros(0), np.zeros((0, 1)), "px", np.zeros(0), tuple(issues))
    width = max(len(r) for r in rows)
    a = np.full((len(rows), width), np.nan)
    for i, r in enumerate(rows):
        a[i, : len(r)] = r
    t = np.arange(a.shape[0]) / fps
    if table:
        infl = a[:, 0] / 1000.0
        h = a[:, 1:] / 1000.0
        unit = "m"
    else:
        infl = np.full(a.shape[0], np.nan)
        h = a.copy()
        h[h < 0] = np.nan  # -1: tracking lost
        unit = "px"
    return CameraHeights(path, t, h, unit, infl, tuple(issues))
