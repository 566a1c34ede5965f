"""``softtwin replay FILE.mcap``: re-run an observer on a recorded session.

Reads the sensor rows the server's observer was fed (``/observer/input``; or, in recordings
without it, every ``/sensors/tof`` and ``/sensors/imu`` frame as its own row), runs the chosen
observer over them offline (:meth:`softtwin.estimation.observers.Observer.observe`, the same numbers as
online), and prints the tip trajectory's statistics. When the recording has a reference track
(``/truth``: the twin's ground truth of a ``--sim`` session) it also prints the paper's error
table, as ``softtwin experiment`` does (:func:`softtwin.evaluation.error_table`).

The robot description is the one recorded (``/robot``; a geometry edit starts a new segment),
unless ``--robot`` overrides it. A link reconnection (a new ``epoch``) resets the observer, as
it did online; its IMU calibration (``tare_s`` of the first ``/robot``: the robot at rest for
that long at the start) is taken once and kept across edits and reconnections, as online.

::

    softtwin replay recordings/softtwin-20250101-120000.mcap --observer rigid
    softtwin replay session.mcap --json
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from softtwin.estimation.observers import Observer
    from softtwin.model.robot import Robot

__all__ = ["register", "run", "main", "replay_file", "ReplayResult"]


@dataclass
class ReplayResult:
    """What :func:`replay_file` found.

    Attributes
    ----------
    t : ndarray (T,) [s]
        Observer times of the rows.
    tip : ndarray (T, 3) [m]
        Replayed tip (NaN before every sensor has reported).
    recorded_tip : ndarray (T, 3) [m] or None
        The online estimate at the same rows (``/estimate``), when recorded.
    truth_tip : ndarray (T, 3) [m] or None
        The reference at the same rows (``/truth``), NaN where it has none.
    robot : softtwin.model.robot.Robot
        The (first) robot description.
    observer : str
        The observer replayed (a name of :data:`softtwin.estimation.observers.OBSERVERS`).
    source : str
        ``observer/input`` or ``sensors``.
    segments : int
        Observer runs: one per robot description and link epoch.
    """

    t: np.ndarray
    tip: np.ndarray
    recorded_tip: np.ndarray | None
    truth_tip: np.ndarray | None
    robot: Robot
    observer: str
    source: str
    segments: int = 1

    def stats(self) -> dict:
        """Trajectory statistics (mm, s) and, with a reference, the error table."""
        ok = np.all(np.isfinite(self.tip), axis=1)
        P = self.tip[ok] * 1e3
        out: dict = {
            "observer": self.observer,
            "robot": self.robot.name,
            "rows": int(self.t.size),
            "valid_rows": int(ok.sum()),
            "segments": self.segments,
            "input": self.source,
            "duration_s": float(self.t[-1] - self.t[0]) if self.t.size else 0.0,
        }
        if P.shape[0]:
            out["tip_mm"] = {
                ax: {
                    "mean": float(P[:, k].mean()),
                    "std": float(P[:, k].std()),
                    "min": float(P[:, k].min()),
                    "max": float(P[:, k].max()),
                }
                for k, ax in enumerate("xyz")
            }
            out["path_length_mm"] = float(np.sum(np.linalg.norm(np.diff(P, axis=0), axis=1)))
            out["first_tip_mm"] = P[0].tolist()
            out["last_tip_mm"] = P[-1].tolist()
        if self.recorded_tip is not None:
            both = ok & np.all(np.isfinite(self.recorded_tip), axis=1)
            if both.any():
                d = np.linalg.norm(self.tip[both] - self.recorded_tip[both], axis=1) * 1e3
                out["vs_recorded_mm"] = {"mean": float(d.mean()), "max": float(d.max()), "rows": int(both.sum())}
        if self.truth_tip is not None:
            from softtwin.evaluation import error_table

            both = ok & np.all(np.isfinite(self.truth_tip), axis=1)
            if both.sum() >= 2:
                out["error_table_mm"] = error_table(self.tip[both], self.truth_tip[both])
                out["reference_rows"] = int(both.sum())
        return out


def _rows_from_sensors(msgs, M: int):
    """One row per TOF/IMU frame (recordings without /observer/input)."""
    t, tof, roll, pitch, epoch = [], [], [], [], []
    for topic, _, m in msgs:
        i = int(m["module"]) - 1
        if not 0 <= i < M:
            continue
        row_t = np.full(M, np.nan)
        row_r = np.full(M, np.nan)
        row_p = np.full(M, np.nan)
        if topic == "/sensors/tof":
            if m.get("distance_m") is None or m.get("status", 0) != 0:
                continue
            row_t[i] = m["distance_m"]
        else:
            if m.get("status", 0) != 0:
                continue
            row_r[i] = m["roll_rad"]
            row_p[i] = m["pitch_rad"]
        t.append(m["t_s"])
        tof.append(row_t)
        roll.append(row_r)
        pitch.append(row_p)
        epoch.append(0)
    return t, tof, roll, pitch, epoch


def _arr(v, M):
    return np.array([np.nan if x is None else x for x in (v or [None] * M)], float)


def replay_file(path: str | Path, observer: str | None = None, robot: Robot | None = None) -> ReplayResult:
    """Re-run an observer over a recording.

    Parameters
    ----------
    path : str or Path
        The ``.mcap`` file of a ``softtwin serve`` session.
    observer : str, optional
        A name of :data:`softtwin.estimation.observers.OBSERVERS` (default: the one recorded, else the default).
    robot : Robot, optional
        Use this description instead of the recorded ones (one segment).

    Raises
    ------
    ValueError
        When the file has no robot description or no sensor data.
    """
    from softtwin.estimation.observers import DEFAULT_OBSERVER, make_observer
    from softtwin.model.robot import robot_from_dict
    from softtwin.recording import read_recording

    path = Path(path)
    msgs = list(
        read_recording(
            path, topics=["/robot", "/observer/input", "/sensors/tof", "/sensors/imu", "/estimate", "/truth"]
        )
    )
    robots = [(t, m) for topic, t, m in msgs if topic == "/robot"]
    if robot is None and not robots:
        raise ValueError(f"{path}: no /robot message: not a softtwin recording (or give --robot)")
    recorded_observer = next((m.get("observer") for topic, _, m in msgs if topic == "/estimate"), None)
    name = observer or recorded_observer or DEFAULT_OBSERVER
    inputs = [(t, m) for topic, t, m in msgs if topic == "/observer/input"]
    first_robot = robot if robot is not None else robot_from_dict(robots[0][1]["robot"], f"{path} /robot")
    # segments: each /robot message starts one (unless overridden); each epoch resets the observer
    bounds = [(-math.inf, first_robot)]
    if robot is None:
        for t_ns, m in robots[1:]:
            bounds.append((t_ns, robot_from_dict(m["robot"], f"{path} /robot")))
    source = "observer/input" if inputs else "sensors"
    tare_s = float(robots[0][1].get("tare_s", 0.0)) if robots else 0.0  # the server's IMU calibration
    prev: Observer | None = None
    all_t, all_tip, all_est, n_seg = [], [], [], 0
    for k, (start_ns, rob) in enumerate(bounds):
        end_ns = bounds[k + 1][0] if k + 1 < len(bounds) else math.inf
        M = rob.n_modules
        if inputs:
            seg = [m for t_ns, m in inputs if start_ns <= t_ns < end_ns]
            t_rows = [m["t_s"] for m in seg]
            tof_rows = [_arr(m["tof_m"], M) for m in seg]
            roll_rows = [_arr(m["roll_rad"], M) for m in seg]
            pitch_rows = [_arr(m["pitch_rad"], M) for m in seg]
            epoch_rows = [m.get("epoch", 0) for m in seg]
            est = [m.get("estimate", True) is not False for m in seg]
        else:
            sens = [
                (topic, t_ns, m)
                for topic, t_ns, m in msgs
                if topic in ("/sensors/tof", "/sensors/imu") and start_ns <= t_ns < end_ns
            ]
            t_rows, tof_rows, roll_rows, pitch_rows, epoch_rows = _rows_from_sensors(sens, M)
            est = [True] * len(t_rows)
        if not t_rows:
            continue
        t = np.asarray(t_rows, float)
        tof, roll, pitch, epoch = (np.asarray(v) for v in (tof_rows, roll_rows, pitch_rows, epoch_rows))
        if tof.shape[1] != M:
            raise ValueError(f"{path}: sensor rows have {tof.shape[1]} modules, the robot {M}")
        cuts = np.flatnonzero(np.diff(epoch)) + 1
        for a, b in zip(np.r_[0, cuts], np.r_[cuts, t.size]):
            obs = make_observer(name, rob, tare_s)
            carried = prev is not None and prev.geo.n_modules == M
            if prev is not None and carried:  # as the server: the calibration survives edits and reconnections
                obs.adopt_tare(prev)
            pose, _ = obs.observe(t[a:b], tof[a:b], roll[a:b], pitch[a:b], keep_tare=carried)
            prev = obs
            all_t.append(t[a:b])
            all_tip.append(pose.p_tip)
            n_seg += 1
        all_est.append(np.asarray(est, bool))
    if not all_t:
        raise ValueError(f"{path}: no sensor data")
    t = np.concatenate(all_t)
    tip = np.concatenate(all_tip)
    est_rows = np.concatenate(all_est)  # the rows the server took an estimate at
    rec = [m for topic, _, m in msgs if topic == "/estimate"]
    recorded = None
    if inputs and len(rec) == int(est_rows.sum()) and (observer is None or observer == recorded_observer):
        recorded = np.full(tip.shape, np.nan)
        recorded[est_rows] = np.array([m["tip_m"] if m.get("tip_m") else [np.nan] * 3 for m in rec], float)
    truth_msgs = [m for topic, _, m in msgs if topic == "/truth"]
    truth = None
    if truth_msgs:
        tt = np.array([m["t_s"] for m in truth_msgs], float)
        tp = np.array([m["tip_m"] for m in truth_msgs], float)
        order = np.argsort(tt, kind="stable")
        tt, tp = tt[order], tp[order]
        truth = np.column_stack([np.interp(t, tt, tp[:, k], left=np.nan, right=np.nan) for k in range(3)])
    return ReplayResult(t, tip, recorded, truth, first_robot, name, source, n_seg)


def format_stats(st: dict, robot_length_m: float | None = None) -> str:
    """The statistics as text.

    Parameters
    ----------
    st : dict
        What :meth:`ReplayResult.stats` returned.
    robot_length_m : float, optional [m]
        The robot's length, for the error table's percentages.
    """
    from softtwin.evaluation import format_table

    lines = [
        f"observer {st['observer']} on {st['robot']}: {st['valid_rows']} of {st['rows']} rows "
        f"valid over {st['duration_s']:.1f} s ({st['segments']} segment(s), input {st['input']})"
    ]
    if "tip_mm" in st:
        lines.append(f"{'tip [mm]':8s}{'MEAN':>9s}{'STD':>9s}{'MIN':>9s}{'MAX':>9s}")
        for ax, v in st["tip_mm"].items():
            lines.append(f"{ax.upper():8s}{v['mean']:9.2f}{v['std']:9.2f}{v['min']:9.2f}{v['max']:9.2f}")
        lines.append(f"path length {st['path_length_mm']:.1f} mm")
    if "vs_recorded_mm" in st:
        v = st["vs_recorded_mm"]
        lines.append(f"replay vs recorded estimate: mean {v['mean']:.4f} mm, max {v['max']:.4f} mm")
    if "error_table_mm" in st:
        lines.append(f"error against the reference (/truth, {st['reference_rows']} rows):")
        lines.append(format_table(st["error_table_mm"], robot_length_m))
    return "\n".join(lines)


def register(subparsers) -> argparse.ArgumentParser:
    """Add the ``replay`` subcommand to ``softtwin``'s subparsers.

    Parameters
    ----------
    subparsers : argparse._SubParsersAction
        What ``ArgumentParser.add_subparsers`` returned.
    """
    from softtwin.estimation.observers import OBSERVERS

    p = subparsers.add_parser(
        "replay",
        help="re-run an observer on a recorded session (MCAP)",
        description="Re-run an observer on the sensor frames of a recording "
        "and print the tip trajectory statistics (and the error table against "
        "the twin's ground truth when recorded).",
    )
    p.add_argument("recording", help="the .mcap file of a softtwin serve session")
    p.add_argument("--observer", choices=list(OBSERVERS), help="observer (default: the one recorded)")
    p.add_argument("--robot", metavar="FILE", help="robot description instead of the recorded one")
    p.add_argument("--json", action="store_true", help="print JSON instead of text")
    p.set_defaults(func=run)
    return p


def run(args) -> int:
    """Entry point of ``softtwin replay``: print the statistics; exit status.

    Parameters
    ----------
    args : argparse.Namespace
        Parsed by the parser of :func:`register`.
    """
    from softtwin.model.robot import load_robot

    robot = load_robot(args.robot) if args.robot else None
    try:
        res = replay_file(args.recording, args.observer, robot)
    except OSError as exc:
        raise ValueError(f"{args.recording}: cannot read: {exc.strerror or exc}") from None
    st = res.stats()
    if args.json:
        print(json.dumps(st, indent=1))
    else:
        print(format_stats(st, res.robot.rest_height()))
    return 0


def main(argv: list[str] | None = None) -> int:
    """``python -m softtwin.replay FILE [--observer NAME] [--json]``; exit status.

    Parameters
    ----------
    argv : list of str, optional
        The arguments (default ``sys.argv[1:]``).
    """
    parser = argparse.ArgumentParser(prog="softtwin")
    sub = parser.add_subparsers(dest="command")
    register(sub)
    args = parser.parse_args(["replay", *(argv if argv is not None else sys.argv[1:])])
    try:
        return run(args)
    except ValueError as exc:
        print(f"softtwin replay: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
