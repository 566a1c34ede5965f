"""Observer accuracy: the paper's experiment on a robot richer and noisier than any observer's model.

Ground truth: robots/peter.toml with curvature varying +-30 % along each module; sensors as the
real ones (TOF 7 Hz, sigma 2.9 % of the reading, outliers while moving, whole mm; IMU 100 Hz with
noise and a constant bias); the robot rests straight for 2 s (the IMU calibration pose), then
follows a 60 s trajectory out to the workspace boundary. The tip is sampled every 100 ms after
2 s against the truth, as the paper did against OptiTrack. Prints the paper's table for both
observers and several seeds; --plot DIR writes the figures of docs/observer.md.

Usage: python benchmarks/bench_observer_accuracy.py [--seeds 5] [--plot docs/figures]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "src"))

from softtwin.estimation.observers import make_observer  # noqa: E402
from softtwin.evaluation import format_table, observer_accuracy, synthetic_run  # noqa: E402
from softtwin.model.robot import load_robot  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--plot", type=Path, help="folder for the figures")
    args = ap.parse_args()
    robot = load_robot(REPO / "robots" / "peter.toml")
    length = robot.rest_height()
    summary = {"cc": [], "rigid": []}
    for seed in range(args.seeds):
        for name in ("rigid", "cc"):
            table, n = observer_accuracy(robot, name, seed=seed)
            summary[name].append(table)
            if seed == 0:
                print(f"observer {name}, seed 0, {n} samples")
                print(format_table(table, length))
                print()
    print(f"over {args.seeds} seeds (mean of each figure):")
    for row in ("X", "Y", "Global", "3D"):
        cc = np.mean([t[row]["mae"] for t in summary["cc"]])
        rg = np.mean([t[row]["mae"] for t in summary["rigid"]])
        mx = max(t[row]["max"] for t in summary["cc"])
        print(f"  {row:7s} MAE cc {cc:5.2f} mm   rigid {rg:5.2f} mm   cc/rigid {cc / rg:4.2f}   cc max {mx:5.2f} mm")
    if args.plot:
        plot(robot, args.plot)


def plot(robot, folder: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from softtwin.estimation.filters import GatedKalmanFilter, KalmanFilter
    from softtwin.evaluation import run_filter, zero_phase_reference
    from softtwin.peterdata import load_step_responses

    folder.mkdir(parents=True, exist_ok=True)
    log = max(load_step_responses(), key=lambda lg: lg.live.sum())
    t, z = log.t_s[log.live], log.tof_m[log.live]
    sel = (t > t[0] + 40) & (t < t[0] + 80)
    fig, ax = plt.subplots(figsize=(8, 3.2))
    ax.plot(t[sel], 1e3 * z[sel], ".", ms=3, color="0.6", label="raw TOF")
    ax.plot(t[sel], 1e3 * zero_phase_reference(t, z)[sel], color="k", lw=1, label="zero-phase reference")
    ax.plot(
        t[sel], 1e3 * run_filter(KalmanFilter(), t, z)[sel], color="tab:red", label="paper's Kalman (Q=0.01, R=0.40)"
    )
    ax.plot(t[sel], 1e3 * run_filter(GatedKalmanFilter(), t, z)[sel], color="tab:blue", label="gated Kalman (default)")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("height [mm]")
    ax.set_title(f"real step responses ({log.name})")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(folder / "observer-filter-step.png", dpi=110)
    t, tof, roll, pitch, truth = synthetic_run(robot, 60.0, 0)
    fig, axes = plt.subplots(2, 1, figsize=(8, 5), sharex=True)
    for name, colour in (("rigid", "tab:red"), ("cc", "tab:blue")):
        pose, _ = make_observer(name, robot, 1.5).observe(t, tof, roll, pitch)
        for k, ax in enumerate(axes):
            ax.plot(t, 1e3 * pose.p_tip[:, k], color=colour, lw=1, label=f"observed ({name})")
    for k, ax in enumerate(axes):
        ax.plot(t, 1e3 * truth.p_tip[:, k], color="k", lw=1, ls="--", label="real")
        ax.set_ylabel(f"tip {'XY'[k]} [mm]")
    axes[0].legend(fontsize=7, ncol=3)
    axes[1].set_xlabel("time [s]")
    fig.tight_layout()
    fig.savefig(folder / "observer-xy.png", dpi=110)
    print(f"figures written to {folder}")


if __name__ == "__main__":
    main()
