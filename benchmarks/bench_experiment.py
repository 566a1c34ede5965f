"""Speed of `softtwin experiment --sim`: wall and CPU time of a 60 s experiment on the twin.

Runs the whole command path (robot + firmware emulator + VirtualDevice on a virtual clock,
the trajectory feedback, the observer on the telemetry, the error table) once per observer,
in-process, both observers on one run, and the `softtwin experiment --sim --json` process end
to end (imports included), with the virtual-to-wall speed-up.

Usage: python benchmarks/bench_experiment.py [--duration-s 60] [--robot robots/peter.toml]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "src"))

from softtwin import experiment as ex  # noqa: E402
from softtwin.model.robot import load_robot  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration-s", type=float, default=60.0)
    ap.add_argument("--robot", default=str(REPO / "robots" / "peter.toml"))
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    robot = load_robot(args.robot)
    virtual = args.duration_s + ex.WARMUP_S
    print(
        f"robot {robot.name} ({robot.n_modules} modules), {args.duration_s:g} s evaluated "
        f"+ {ex.WARMUP_S:g} s warm-up, seed {args.seed}, {os.cpu_count()} CPUs"
    )
    print(f"{'run':34s} {'wall [s]':>9s} {'cpu [s]':>8s} {'x real time':>11s} {'Global MAE [mm]':>16s}")
    for obs in ("cc", "rigid"):
        w0, c0 = time.perf_counter(), time.process_time()
        res = ex.run_experiment(robot, obs, args.duration_s, 0.1, args.seed)
        wall, cpu = time.perf_counter() - w0, time.process_time() - c0
        print(
            f"{'run_experiment ' + obs:34s} {wall:9.2f} {cpu:8.2f} {virtual / wall:11.1f} "
            f"{res.table['Global']['mae']:16.2f}"
        )
    w0, c0 = time.perf_counter(), time.process_time()
    both = ex.run_experiments(robot, ("cc", "rigid"), args.duration_s, 0.1, args.seed)
    wall, cpu = time.perf_counter() - w0, time.process_time() - c0
    print(
        f"{'run_experiments cc+rigid':34s} {wall:9.2f} {cpu:8.2f} {virtual / wall:11.1f} "
        f"{both['cc'].table['Global']['mae']:8.2f} {both['rigid'].table['Global']['mae']:7.2f}"
    )
    env = dict(os.environ, PYTHONPATH=str(REPO / "src"))
    cmd = [
        sys.executable,
        "-m",
        "softtwin.experiment",
        "--sim",
        "--robot",
        args.robot,
        "--duration-s",
        str(args.duration_s),
        "--seed",
        str(args.seed),
        "--json",
    ]
    w0 = time.perf_counter()
    r = subprocess.run(cmd, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - w0
    if r.returncode != 0:
        raise SystemExit(r.stderr)
    print(f"{'softtwin experiment --sim (process)':34s} {wall:9.2f} {'':>8s} {virtual / wall:11.1f}")
    print(
        f"commands sent: {res.commands.get('sent', 0)}, all acknowledged: "
        f"{res.commands.get('acked') == res.commands.get('sent')}"
    )


if __name__ == "__main__":
    main()
