"""Closed-loop moves on the digital twin: the model-based loop against the paper's PID.

For every seed a fresh twin (``VirtualDevice``: firmware emulator + simulated robot with
variable-curvature ground truth and seeded sensor noise) starts at rest; the loop then moves the
tip to ``--moves`` random reachable targets in a row (reachable: the forward kinematics of
random actuator lengths inside the limits). The same targets and seeds are run with
:class:`softtwin.control.ClosedLoop` ("model") and :class:`softtwin.control.PIDLoop` ("pid").
``--perturbed`` also runs the model loop on twins whose actuators differ from the model
(stroke +-10 %, time constants +-20 %, creep +-0.03 / +-20 %, per actuator, seeded).

Each twin tares its IMUs on its first 1.5 s at rest (``--tare-s``; it starts vented and straight,
the IMU calibration pose).

Prints per controller: share reached, true error median / p99 / max (twin's true platform position
to the target when the move ends) and the moves beyond 3 mm, median and 90th-percentile simulated time, pulses and
iterations (median), true error 3 s after the end (creep), and how often a true actuator length
left [length_min, length_max] during the moves (``over_max`` events of the twin's limit log,
and lengths below length_min after having been inside), and the same error figures over the
*interior* targets: those with an IK solution 1.5 mm inside every length limit (the room the
safety bound needs near a limit).

Usage: python benchmarks/bench_closed_loop.py [--seeds 10] [--moves 5] [--perturbed] [--platform N]
       [--first-seed N] [--tare-s S] [--no-pid] [--json]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "src"))

from softtwin.model import kinematics as kin  # noqa: E402
from softtwin.model.actuator import ActuatorParams  # noqa: E402
from softtwin.model.robot import load_robot  # noqa: E402
from softtwin.move import TARE_S, SimSession  # noqa: E402


def targets_for(geo, seed: int, moves: int, platform: int | None):
    """``moves`` reachable targets (3,) [m] for a seed: FK of uniform random lengths."""
    rng = np.random.default_rng(1000 + seed)
    lo, hi = geo.flat_limits()
    k = geo.n_modules if platform is None else platform - 1
    return [kin.fk_lengths(geo, rng.uniform(lo, hi)).platform(k) for _ in range(moves)]


#: Room [m] inside the limits that the safety bound needs near a limit (``limit_room_m``).
ROOM_M = 1.5e-3


def room_of(geo, target, platform: int | None) -> float:
    """Largest room [m] of (0, 0.5, 1, 1.5, 2, 3) mm inside [length_min, length_max] that some IK
    solution of ``target`` keeps on every actuator (a target at the edge of the workspace: 0)."""
    from softtwin.control import boxed, solve_target

    lo, hi = geo.flat_limits()
    best = 0.0
    for r in (0.5e-3, 1e-3, 1.5e-3, 2e-3, 3e-3):
        ik = solve_target(boxed(geo, lo + r, hi - r), target, platform, (lo + hi) / 2, tries=12)
        if ik.residual > 0.15e-3:
            break
        best = r
    return best


def perturbed_params(robot, seed: int):
    """Per-actuator parameters that differ from the robot's table (seeded)."""
    base = ActuatorParams.from_table(robot.table("actuator"))
    rng = np.random.default_rng(5000 + seed)
    out = []
    for _ in range(robot.n_actuators):
        out.append(
            replace(
                base,
                stroke_mm=base.stroke_mm * rng.uniform(0.9, 1.1),
                tau_in_s=base.tau_in_s * rng.uniform(0.8, 1.2),
                tau_out_s=base.tau_out_s * rng.uniform(0.8, 1.2),
                creep_fraction=float(np.clip(base.creep_fraction + rng.uniform(-0.03, 0.03), 0.0, 0.9)),
                tau_creep_s=base.tau_creep_s * rng.uniform(0.8, 1.2),
            )
        )
    return out


def run(
    robot,
    controller: str,
    seeds: int,
    moves: int,
    platform: int | None,
    perturbed: bool = False,
    after_s: float = 3.0,
    loop_args: dict | None = None,
    tare_s: float = TARE_S,
    first_seed: int = 0,
) -> dict:
    geo = kin.Geometry.of(robot)
    lo, hi = geo.flat_limits()
    rows = []
    over = 0
    under = 0
    wall = time.perf_counter()
    for seed in range(first_seed, first_seed + seeds):
        sim_args = {"actuator_params": perturbed_params(robot, seed)} if perturbed else None
        s = SimSession(robot, seed, controller, loop_args=loop_args, sim_args=sim_args, tare_s=tare_s)
        n_log = len(s.sim.limit_log)
        for target in targets_for(geo, seed, moves, platform):
            inside = s.sim.lengths() >= lo - 1e-9
            r = s.move(target, platform, settle_after_s=after_s)
            rows.append(
                (
                    r.reached,
                    r.time_s,
                    r.true_error_m,
                    r.pulses,
                    r.status.iterations if r.status else 0,
                    r.true_error_after_m,
                    room_of(geo, target, platform),
                )
            )
            if r.min_length_m < lo.min() - 1e-4 and inside.all():
                under += 1
        over += sum(1 for e in s.sim.limit_log[n_log:] if e.kind == "over_max")
    a = np.array(rows, float)
    return {
        "controller": controller + (" (perturbed twin)" if perturbed else ""),
        "moves": len(rows),
        "reached_share": float(a[:, 0].mean()),
        "true_error_median_mm": float(np.median(a[:, 2]) * 1e3),
        "true_error_p99_mm": float(np.percentile(a[:, 2], 99) * 1e3),
        "true_error_max_mm": float(a[:, 2].max() * 1e3),
        "over_3mm": int(np.sum(a[:, 2] > 3e-3)),
        "interior_moves": int(np.sum(a[:, 6] >= ROOM_M - 1e-9)),
        "interior_true_error_max_mm": float(a[a[:, 6] >= ROOM_M - 1e-9, 2].max() * 1e3),
        "interior_over_3mm": int(np.sum((a[:, 2] > 3e-3) & (a[:, 6] >= ROOM_M - 1e-9))),
        "true_error_max_reached_mm": float(a[a[:, 0] > 0, 2].max() * 1e3) if a[:, 0].any() else float("nan"),
        "time_median_s": float(np.median(a[:, 1])),
        "time_p90_s": float(np.percentile(a[:, 1], 90)),
        "pulses_median": float(np.median(a[:, 3])),
        "iterations_median": float(np.median(a[:, 4])),
        "iterations_max": int(a[:, 4].max()),
        "true_error_after_median_mm": float(np.nanmedian(a[:, 5]) * 1e3),
        "true_error_after_max_mm": float(np.nanmax(a[:, 5]) * 1e3),
        "over_max_events": int(over),
        "under_min_moves": int(under),
        "wall_s": time.perf_counter() - wall,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--robot", default=str(REPO / "robots" / "peter.toml"))
    ap.add_argument("--seeds", type=int, default=10, help="fresh twins (default 10)")
    ap.add_argument("--moves", type=int, default=5, help="moves in a row per twin (default 5)")
    ap.add_argument("--platform", type=int, default=None, help="upper platform 1..M (default the tip)")
    ap.add_argument("--perturbed", action="store_true", help="also: twins whose actuators differ from the model")
    ap.add_argument("--no-pid", action="store_true", help="skip the PID baseline")
    ap.add_argument("--json", action="store_true", help="print the figures as JSON")
    ap.add_argument(
        "--tare-s",
        type=float,
        default=TARE_S,
        help=f"IMU calibration window at the start of each twin (default {TARE_S} s; 0: none)",
    )
    ap.add_argument("--first-seed", type=int, default=0, help="first seed (default 0)")
    ap.add_argument("--loop-args", default="{}", help="JSON keyword arguments for ClosedLoop (tuning)")
    args = ap.parse_args()
    robot = load_robot(args.robot)
    loop_args = json.loads(args.loop_args)
    kw = {"tare_s": args.tare_s, "first_seed": args.first_seed}
    results = [run(robot, "model", args.seeds, args.moves, args.platform, loop_args=loop_args, **kw)]
    if not args.no_pid:
        results.append(run(robot, "pid", args.seeds, args.moves, args.platform, **kw))
    if args.perturbed:
        results.append(
            run(robot, "model", args.seeds, args.moves, args.platform, perturbed=True, loop_args=loop_args, **kw)
        )
    if args.json:
        print(json.dumps(results, indent=2))
        return
    where = "tip" if args.platform is None else f"platform {args.platform}"
    print(
        f"{robot.name}: {args.seeds} twins x {args.moves} moves of the {where} to reachable random targets, "
        "tolerance 3 mm, "
        f"IMU tare {args.tare_s:g} s"
    )
    head = (
        f"{'controller':26s} {'reached':>7s} {'true err med/p99/max [mm]':>25s} {'>3mm':>4s} {'time med/p90 [s]':>16s} "
        f"{'pulses':>6s} {'iter med/max':>12s} {'err +3 s med/max':>16s} {'>max':>4s} {'<min':>4s} {'wall':>6s}"
        f"  interior: moves, max [mm], >3mm"
    )
    print(head)
    for r in results:
        print(
            f"{r['controller']:26s} {100 * r['reached_share']:6.0f}% "
            f"{r['true_error_median_mm']:8.2f} / {r['true_error_p99_mm']:5.2f} / {r['true_error_max_mm']:5.2f} "
            f"{r['over_3mm']:4d}    "
            f"{r['time_median_s']:6.2f} / {r['time_p90_s']:5.2f}   {r['pulses_median']:6.0f} "
            f"{r['iterations_median']:7.0f} / {r['iterations_max']:2d}  "
            f"{r['true_error_after_median_mm']:8.2f} / {r['true_error_after_max_mm']:5.2f} "
            f"{r['over_max_events']:4d} {r['under_min_moves']:4d} {r['wall_s']:5.0f}s"
            f"  {r['interior_moves']:4d} {r['interior_true_error_max_mm']:5.2f} {r['interior_over_3mm']:2d}"
        )
    print(
        f"interior: targets with an IK solution {ROOM_M * 1e3:g} mm inside every length limit (the room the "
        "safety bound needs); the others need an actuator closer to a limit than the loop may take it"
    )


if __name__ == "__main__":
    main()
