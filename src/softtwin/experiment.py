"""``softtwin experiment --sim``: the paper's observer evaluation, rerun on the digital twin.

The paper moves PETER for a minute, samples its observer every 100 ms against motion capture
and reports MAE, RMSE, std, max, Q1 and Q3 of the X, Y and "Global" (horizontal) error. Here:

- **the robot** is a :class:`~softtwin.twin.device.VirtualDevice`: the simulated robot
  (pneumatic plant, variable-curvature geometry, optional payload sag, seeded sensor noise)
  behind the firmware emulator, on a virtual clock. Everything goes through serial protocol
  v1 (HELLO, heartbeats, INF/VNT pulses answered by ACK/NAK, TOF/IMU/STA telemetry), exactly
  as the server would see a real robot.
- **the motion**: every actuator follows a smooth target (:func:`softtwin.evaluation.
  lengths_trajectory`, sums of sinusoids reaching out to 95 % of each actuator's range, so the
  robot sweeps its workspace out to the boundary). A simple per-actuator feedback on the twin's
  *true* plant lengths sends the valve pulses (each control period, the pulse that the plant
  inverse :func:`~softtwin.model.actuator.pulse_for_elongation` says brings the actuator to where
  the target will be one period later). This is "the robot moving", not the subject: the
  observer is.
- **the observer** (:func:`softtwin.estimation.observers.make_observer`) runs on the telemetry samples,
  in the order of their firmware sample times, with those times; it is sampled every
  ``period_s`` of host time against the twin's true tip position (the "motion capture").
  A warm-up (``warmup_s``, at rest then moving to the trajectory's start) precedes the
  ``duration_s`` that is evaluated.
- **the result**: :func:`softtwin.evaluation.error_table` (mm; "Global" = horizontal XY
  error), the robot length, and the Global error binned by the tip's true distance from the
  robot's axis (the rigid model's error grows towards the workspace boundary).

Everything runs on a :class:`~softtwin.twin.clock.VirtualClock`: a 60 s experiment takes a few
seconds and the same seed gives the same numbers.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from softtwin.model.robot import Robot, default_robot_path, load_robot

# The twin, the link and the observers are imported when an experiment runs, so that
# ``softtwin --help`` (which imports every subcommand's module) stays fast.

__all__ = [
    "ExperimentResult",
    "run_experiment",
    "run_experiments",
    "result_json",
    "format_result",
    "plot_result",
    "register",
    "main",
    "REACH_BINS",
]

#: Number of bins of the tip's distance from the axis for the error-vs-reach summary.
REACH_BINS = 4
#: Control period of the trajectory-following feedback [s].
CONTROL_PERIOD_S = 0.05
#: No pulse below this length error [m].
DEADBAND_M = 0.15e-3
#: IMU tare window at the start of the warm-up (robot at rest, straight) [s]; the robot starts
#: moving 0.2 s after it.
TARE_S = 1.0
#: Warm-up before the evaluated window: tare, then move to the trajectory's start [s].
WARMUP_S = 4.0


@dataclass
class ExperimentResult:
    """What one experiment measured.

    Attributes
    ----------
    observer : str
    seed : int
    duration_s, period_s : float [s]
    t_s : ndarray (T,) [s]
        Evaluation instants (host clock, from the start of the evaluated window).
    estimate, truth : ndarray (T, 3) [m]
        Observed and true tip positions.
    table : dict
        :func:`softtwin.evaluation.error_table` of estimate vs truth [mm].
    robot_length_m : float [m]
    reach_m : ndarray (T,) [m]
        True horizontal distance of the tip from the robot's axis.
    bend_rad : ndarray (T,) [rad]
        True total bend of the robot (angle between the tip's axis and Z).
    by_reach : list of dict
        Global error binned by ``reach_m`` (``REACH_BINS`` bins of equal sample count).
    commands : dict
        Counts of the pulses sent: ``sent``, ``acked``, and one entry per NAK reason.
    wall_s : float [s]
        Wall-clock time of the run.
    """

    observer: str
    seed: int
    duration_s: float
    period_s: float
    t_s: np.ndarray
    estimate: np.ndarray
    truth: np.ndarray
    table: dict
    robot_length_m: float
    reach_m: np.ndarray
    bend_rad: np.ndarray
    by_reach: list
    commands: dict = field(default_factory=dict)
    wall_s: float = 0.0

    @property
    def samples(self) -> int:
        return int(len(self.t_s))


class _Tracker:
    """Per-actuator feedback on the true plant lengths: INF/VNT pulses through the device."""

    def __init__(self, dev, sim, target: Callable[[float], np.ndarray]):
        self.dev = dev
        self.sim = sim
        self.target = target
        geo = sim.geo
        self.params = sim.actuator_params
        self.where = [(m + 1, a) for m in range(geo.n_modules) for a in range(geo.counts[m])]
        self.commands: dict[str, int] = {"sent": 0, "acked": 0}
        self.pulse_max_s = dev.info.pulse_max_s if dev.info else 2.0

    def step(self, t: float) -> None:
        from softtwin.model.actuator import Valve, pulse_for_elongation

        L = self.sim.lengths()
        goal = self.target(t + CONTROL_PERIOD_S)  # where the target will be one period on
        for j, (module, act) in enumerate(self.where):
            err = goal[j] - L[j]
            if abs(err) < DEADBAND_M:
                continue
            pulse = pulse_for_elongation(
                L[j] * 1e3,
                goal[j] * 1e3,
                self.params[j],
                max_pulse_s=min(self.pulse_max_s, 2 * CONTROL_PERIOD_S),
                settled=False,
                tolerance_mm=DEADBAND_M * 1e3,
            )
            dur = round(pulse.duration_s, 3)
            if pulse.valve == Valve.CLOSED or dur < 0.002:
                continue
            send = self.dev.inflate if pulse.valve == Valve.INFLATE else self.dev.vent
            r = send(module, act, dur)
            self.commands["sent"] += 1
            if r.ok:
                self.commands["acked"] += 1
            else:
                self.commands[r.reason] = self.commands.get(r.reason, 0) + 1


class _Feeder:
    """Telemetry samples -> observer updates, in sample-time order, grouped by sample time.

    Several observers can watch the same stream (the same run, compared fairly).
    """

    def __init__(self, observers: dict, n_modules: int):
        from softtwin.serial.link import ImuSample, TofSample

        self._tof, self._imu = TofSample, ImuSample
        self.observers = observers
        self.M = n_modules
        self.buffer: list = []
        self.estimates: dict = {name: None for name in observers}

    def __call__(self, sample) -> None:
        if isinstance(sample, (self._tof, self._imu)):
            self.buffer.append(sample)

    def flush(self) -> None:
        """Feed every sample received so far (sorted by sample time)."""
        if not self.buffer:
            return
        imu_cls = self._imu
        buf = sorted(self.buffer, key=lambda s: (s.t_s, isinstance(s, imu_cls)))
        self.buffer = []
        M = self.M
        i = 0
        while i < len(buf):
            t = buf[i].t_s
            tof = np.full(M, np.nan)
            roll = np.full(M, np.nan)
            pitch = np.full(M, np.nan)
            any_tof = any_imu = False
            while i < len(buf) and buf[i].t_s == t:
                s = buf[i]
                i += 1
                if not isinstance(s, imu_cls):
                    if s.ok and s.distance_m is not None:
                        tof[s.module - 1] = s.distance_m
                        any_tof = True
                elif s.ok:
                    roll[s.module - 1] = s.roll_rad
                    pitch[s.module - 1] = s.pitch_rad
                    any_imu = True
            if any_tof or any_imu:
                for name, obs in self.observers.items():
                    self.estimates[name] = obs.update(
                        t, tof if any_tof else None, roll if any_imu else None, pitch if any_imu else None
                    )


def _bend(pose) -> float:
    """Angle [rad] between the last upper platform's axis and the world Z axis."""
    n = pose.R_upper[-1][:, 2]
    return float(np.arccos(np.clip(n[2], -1.0, 1.0)))


def _by_reach(reach_m: np.ndarray, est: np.ndarray, truth: np.ndarray, bins: int) -> list:
    """Global (horizontal) error binned by reach, bins of equal sample count."""
    g = np.hypot(*(est[:, :2] - truth[:, :2]).T) * 1e3
    if len(reach_m) < bins:
        return []
    edges = np.quantile(reach_m, np.linspace(0, 1, bins + 1))
    out = []
    idx = np.clip(np.searchsorted(edges, reach_m, side="right") - 1, 0, bins - 1)
    for b in range(bins):
        sel = idx == b
        out.append(
            {
                "reach_mm_lo": float(edges[b] * 1e3),
                "reach_mm_hi": float(edges[b + 1] * 1e3),
                "samples": int(sel.sum()),
                "global_mae_mm": float(g[sel].mean()) if sel.any() else float("nan"),
            }
        )
    return out


def run_experiment(
    robot: Robot, observer: str | None = None, duration_s: float = 60.0, period_s: float = 0.1, seed: int = 0, **kw
) -> ExperimentResult:
    """Run the evaluation of one observer on the twin (virtual time).

    Parameters
    ----------
    robot : Robot
    observer : str, optional
        A name of :data:`softtwin.estimation.observers.OBSERVERS` (default: the default observer).
    duration_s : float [s]
        Evaluated window (after the warm-up).
    period_s : float [s]
        Sampling period of the observer against the ground truth.
    seed : int
        Seeds the trajectory, the sensor noise and timing.
    **kw
        ``payload_g``, ``warmup_s``, ``reach``, ``progress``: see :func:`run_experiments`.

    Returns
    -------
    ExperimentResult
    """
    if observer is None:
        from softtwin.estimation.observers import DEFAULT_OBSERVER as observer
    return run_experiments(robot, (observer,), duration_s, period_s, seed, **kw)[observer]


def run_experiments(
    robot: Robot,
    observers=("cc", "rigid"),
    duration_s: float = 60.0,
    period_s: float = 0.1,
    seed: int = 0,
    *,
    payload_g: float | None = None,
    warmup_s: float = WARMUP_S,
    reach: float = 0.95,
    progress: Callable[[float], None] | None = None,
) -> dict:
    """Run the evaluation on the twin for several observers watching the same run.

    The robot's motion does not depend on the observers (the tracking feedback uses the true
    lengths), so each result is the same as :func:`run_experiment` with the same seed.

    Parameters
    ----------
    robot : Robot
    observers : sequence of str
    duration_s, period_s : float [s]
    seed : int
    payload_g : float [g], optional
        Tip payload of the twin (default: the robot's ``[twin] payload_g``).
    warmup_s : float [s]
        Tare + move to the start before the evaluated window.
    reach : float
        Share of each actuator's range the trajectory spans (0..1).
    progress : callable (fraction 0..1) -> None, optional

    Returns
    -------
    dict
        observer name -> :class:`ExperimentResult`.
    """
    from softtwin import evaluation as ev
    from softtwin.estimation.observers import OBSERVERS, make_observer
    from softtwin.model.kinematics import Geometry
    from softtwin.twin.clock import VirtualClock
    from softtwin.twin.device import VirtualDevice
    from softtwin.twin.robot import SimulatedRobot

    observers = tuple(observers)
    for name in observers:
        if name not in OBSERVERS:
            raise ValueError(f"unknown observer {name!r}; choose one of {', '.join(OBSERVERS)}")
    for name, v in (("duration_s", duration_s), ("period_s", period_s)):
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
            raise ValueError(f"{name} {v!r} must be a finite number > 0 [s]")
    if period_s > duration_s:
        raise ValueError(f"period_s {period_s} is longer than duration_s {duration_s}")
    if not (isinstance(warmup_s, (int, float)) and warmup_s >= TARE_S + 1.0):
        raise ValueError(f"warmup_s {warmup_s!r} must be at least {TARE_S + 1.0} s")
    wall0 = time.perf_counter()
    clock = VirtualClock()
    sim = SimulatedRobot(robot, seed, payload_g=payload_g, t0_s=clock.now())
    feeder = _Feeder({n: make_observer(n, robot, tare_s=TARE_S) for n in observers}, robot.n_modules)
    dev = VirtualDevice(robot, seed, clock, sim=sim, on_telemetry=feeder, queue_size=64)
    if not dev.open():
        raise RuntimeError(f"the twin did not answer the handshake: {dev.last_error}")
    geo = Geometry.of(robot)
    # the target: the trajectory of the evaluated window, blended in from the rest lengths
    # during the warm-up (straight at rest for the IMU tare, then a smooth blend)
    dt = CONTROL_PERIOD_S / 2
    ctrl_t = np.arange(0.0, warmup_s + duration_s + 2 * CONTROL_PERIOD_S, dt)
    traj = ev.lengths_trajectory(geo, ctrl_t, seed=seed, reach=reach)
    lo, hi = geo.flat_limits()
    start = np.clip(sim.lengths(), lo, hi)

    def target(t: float) -> np.ndarray:
        goal = traj[min(int(round(t / dt)), len(ctrl_t) - 1)]
        if t < warmup_s:
            a = float(np.clip((t - TARE_S - 0.2) / (warmup_s - TARE_S - 0.7), 0.0, 1.0))
            a = a * a * (3 - 2 * a)  # smoothstep
            goal = start + a * (goal - start)
        return np.clip(goal, lo, hi)

    tracker = _Tracker(dev, sim, target)
    n_eval = int(math.floor(duration_s / period_s + 1e-9))
    next_ctrl = TARE_S + 0.2
    k_eval = 0
    next_eval = warmup_s + period_s
    ts, tru, reach_m, bend = [], [], [], []
    est: dict[str, list[np.ndarray]] = {n: [] for n in observers}
    while k_eval < n_eval:
        dev.advance_to(min(next_ctrl, next_eval))
        now = clock.now()
        if now >= next_eval - 1e-9:  # sample first: the commands below take (virtual) time
            feeder.flush()
            pose = sim.truth()
            ts.append(next_eval - warmup_s)
            for n in observers:
                e = feeder.estimates[n]
                est[n].append(e.pose.p_tip if e is not None and e.valid else np.full(3, np.nan))
            tru.append(pose.p_tip.copy())
            reach_m.append(float(np.hypot(pose.p_tip[0], pose.p_tip[1])))
            bend.append(_bend(pose))
            k_eval += 1
            next_eval = warmup_s + (k_eval + 1) * period_s
            if progress is not None:
                progress(k_eval / n_eval)
        if now >= next_ctrl - 1e-9:
            tracker.step(now)
            next_ctrl += CONTROL_PERIOD_S
    dev.close()
    tru_a, reach_a, bend_a, ts_a = np.array(tru), np.array(reach_m), np.array(bend), np.array(ts)
    wall = time.perf_counter() - wall0
    out = {}
    for n in observers:
        est_a = np.array(est[n])
        ok = np.all(np.isfinite(est_a), axis=1)
        if not ok.all():
            raise RuntimeError(f"observer {n} had no estimate at {int((~ok).sum())} of {len(ok)} samples")
        out[n] = ExperimentResult(
            n,
            int(seed),
            float(duration_s),
            float(period_s),
            ts_a,
            est_a,
            tru_a,
            ev.error_table(est_a, tru_a),
            robot.rest_height(),
            reach_a,
            bend_a,
            _by_reach(reach_a, est_a, tru_a, REACH_BINS),
            dict(tracker.commands),
            wall,
        )
    return out


def result_json(res: ExperimentResult) -> dict:
    """The ``--json`` object (see docs/experiment.md).

    Parameters
    ----------
    res : ExperimentResult
        What :func:`run_experiment` returned.
    """
    return {
        "observer": res.observer,
        "samples": res.samples,
        "table": res.table,
        "robot_length_mm": res.robot_length_m * 1e3,
        "seed": res.seed,
        "duration_s": res.duration_s,
        "period_s": res.period_s,
        "error_by_reach": res.by_reach,
    }


def format_result(res: ExperimentResult) -> str:
    """The paper's table as text, with a header and the error-vs-reach summary.

    Parameters
    ----------
    res : ExperimentResult
        What :func:`run_experiment` returned.
    """
    from softtwin.evaluation import format_table

    L_mm = res.robot_length_m * 1e3
    pct = {row: {k: 100.0 * v / L_mm for k, v in vals.items()} for row, vals in res.table.items()}
    lines = [
        f"softtwin experiment --sim: observer {res.observer}, seed {res.seed}, "
        f"{res.duration_s:g} s sampled every {res.period_s:g} s ({res.samples} samples), "
        "tip error vs the twin's ground truth",
        format_table(res.table, res.robot_length_m),
        "The same in % of the robot length:",
        format_table(pct),
    ]
    if res.by_reach:
        lines.append("Global MAE by the tip's distance from the axis:")
        for b in res.by_reach:
            lines.append(
                f"  {b['reach_mm_lo']:6.1f} - {b['reach_mm_hi']:6.1f} mm: "
                f"{b['global_mae_mm']:6.2f} mm ({b['samples']} samples)"
            )
    return "\n".join(lines)


def plot_result(res: ExperimentResult, path: str | Path, extra: ExperimentResult | None = None) -> None:
    """X and Y of the tip over time, observed vs real (PNG, matplotlib Agg).

    Parameters
    ----------
    res : ExperimentResult
    path : str or Path
    extra : ExperimentResult, optional
        A second observer on the same run (same seed) drawn in the same axes.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 1, figsize=(9, 5.5), sharex=True, constrained_layout=True)
    for ax, i, name in zip(axes, (0, 1), ("X", "Y")):
        ax.plot(res.t_s, res.truth[:, i] * 1e3, color="black", lw=1.6, label="real (twin)")
        ax.plot(res.t_s, res.estimate[:, i] * 1e3, color="tab:blue", lw=1.0, label=f"observed ({res.observer})")
        if extra is not None:
            ax.plot(
                extra.t_s, extra.estimate[:, i] * 1e3, color="tab:red", lw=1.0, label=f"observed ({extra.observer})"
            )
        ax.set_ylabel(f"tip {name} [mm]")
        ax.grid(True, alpha=0.3)
    axes[0].legend(loc="upper right", fontsize=8, ncol=3)
    axes[-1].set_xlabel("time [s]")
    g = res.table["Global"]
    axes[0].set_title(
        f"softtwin experiment --sim: seed {res.seed}, observer {res.observer}: Global MAE {g['mae']:.2f} mm",
        fontsize=10,
    )
    fig.savefig(path, dpi=110)
    plt.close(fig)


class _Progress:
    """A one-line progress bar on stderr."""

    def __init__(self, stream) -> None:
        self.stream = stream
        self.last = -1

    def __call__(self, frac: float) -> None:
        pct = int(frac * 100)
        if pct == self.last:
            return
        self.last = pct
        n = pct // 4
        self.stream.write(f"\rexperiment [{'#' * n}{'.' * (25 - n)}] {pct:3d} %")
        if pct >= 100:
            self.stream.write("\n")
        self.stream.flush()


def _cmd(args) -> int:
    if not args.sim:
        print(
            "softtwin experiment: error: only --sim is available (the real robot needs a motion-capture reference)",
            file=sys.stderr,
        )
        return 2
    robot = load_robot(args.robot)
    progress = _Progress(sys.stderr) if sys.stderr.isatty() else None
    res = run_experiment(
        robot, args.observer, args.duration_s, args.period_s, args.seed, payload_g=args.payload_g, progress=progress
    )
    if args.plot:
        plot_result(res, args.plot)
    if args.json:
        print(json.dumps(result_json(res)))
    else:
        print(format_result(res))
    return 0


def register(subparsers) -> argparse.ArgumentParser:
    """Add ``experiment`` to the ``softtwin`` subcommands (``set_defaults(func=...)``).

    Parameters
    ----------
    subparsers : argparse._SubParsersAction
        What ``ArgumentParser.add_subparsers`` returned.
    """
    from softtwin.estimation.observers import DEFAULT_OBSERVER, OBSERVERS

    ap = subparsers.add_parser(
        "experiment",
        help="rerun the paper's observer evaluation on the digital twin",
        description="Move the twin along a smooth trajectory to its workspace boundary, run an "
        "observer on its telemetry and compare it every PERIOD with the twin's ground truth: "
        "the paper's error table (MAE, RMSE, std, max, Q1, Q3 of X, Y, Global; mm).",
    )
    ap.add_argument("--sim", action="store_true", help="run on the digital twin (required)")
    ap.add_argument(
        "--robot", default=str(default_robot_path()), help="robot description (TOML; default robots/peter.toml)"
    )
    ap.add_argument(
        "--observer",
        default=DEFAULT_OBSERVER,
        choices=list(OBSERVERS),
        help=f"observer (default {DEFAULT_OBSERVER}; rigid = the paper's)",
    )
    ap.add_argument("--duration-s", type=float, default=60.0, help="evaluated time [s] (default 60)")
    ap.add_argument("--period-s", type=float, default=0.1, help="sampling period [s] (default 0.1)")
    ap.add_argument("--seed", type=int, default=0, help="seed (default 0)")
    ap.add_argument(
        "--payload-g",
        type=float,
        default=None,
        help="tip payload of the twin [g] (default: the robot's [twin] payload_g)",
    )
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--plot", metavar="FILE.png", help="draw X and Y over time, observed vs real")
    ap.set_defaults(func=_cmd)
    return ap


def main(argv: list[str] | None = None) -> int:
    """``python -m softtwin.experiment`` (the same as ``softtwin experiment``); exit status.

    Parameters
    ----------
    argv : list of str, optional
        The arguments after ``experiment`` (default ``sys.argv[1:]``).
    """
    parser = argparse.ArgumentParser(prog="softtwin")
    sub = parser.add_subparsers(dest="command", required=True)
    register(sub)
    args = parser.parse_args(["experiment", *(sys.argv[1:] if argv is None else argv)])
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
