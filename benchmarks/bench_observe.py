"""Observer speed: offline `softtwin observe` throughput and one online update's latency.

Prints, for robots of 2, 9 and 100 modules:
- offline throughput of the whole `softtwin observe` process (parse CSV, filter, kinematics,
  write CSV), in module-samples per second;
- the same log through a straightforward per-sample loop (filters, then the vectorised
  kinematics called on one row at a time), and the speed-up of the offline path over it;
- latency of one online update (Observer.update, the server's path: plain-float kinematics),
  median and p99.

Usage: python benchmarks/bench_observe.py [--rows N]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "src"))

from softtwin.estimation.observers import make_observer  # noqa: E402
from softtwin.evaluation import lengths_trajectory  # noqa: E402
from softtwin.model import kinematics as kin  # noqa: E402
from softtwin.model.robot import load_robot, robot_from_dict  # noqa: E402
from softtwin.sensorlog import format_sensor_csv  # noqa: E402


def robot_of(n_modules: int):
    base = load_robot(REPO / "robots" / "peter.toml").to_dict()
    base["modules"] = [base["modules"][0]] * n_modules
    base["name"] = f"PETER-{n_modules}"
    return robot_from_dict(base, f"<{n_modules} modules>")


def synthetic_log(robot, rows: int, seed: int = 0):
    geo = kin.Geometry.of(robot)
    rng = np.random.default_rng(seed)
    t = np.arange(rows) * 0.01
    truth = kin.fk_lengths(geo, lengths_trajectory(geo, t, seed))
    tof, roll, pitch = kin.sensor_readings(geo, truth)
    tof = np.round(tof * (1 + 0.0295 * rng.standard_normal(tof.shape)), 3)
    tof[(np.arange(rows)[:, None] + np.arange(geo.n_modules)) % 14 != 0] = np.nan  # 7 Hz, staggered
    return t, tof, roll, pitch


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rows", type=int, default=60000, help="rows per log (100 Hz; default 10 minutes)")
    args = ap.parse_args()
    exe = [sys.executable, "-m", "softtwin.cli"]
    env = dict(os.environ, PYTHONPATH=str(REPO / "src"))
    print(
        f"{'modules':>7s} {'rows':>7s} {'offline [Msamp/s]':>18s} {'loop [Msamp/s]':>15s} {'speed-up':>8s} "
        f"{'update p50 [us]':>15s} {'p99 [us]':>9s}"
    )
    with tempfile.TemporaryDirectory() as tmp:
        for M in (2, 9, 100):
            robot = robot_of(M)
            rows = args.rows if M < 100 else max(args.rows // 10, 1000)
            t, tof, roll, pitch = synthetic_log(robot, rows)
            robot_path = Path(tmp) / f"r{M}.toml"
            robot_path.write_text(_toml(robot))
            log_path = Path(tmp) / f"s{M}.csv"
            log_path.write_text(format_sensor_csv(t, tof, roll, pitch))
            out_path = Path(tmp) / f"o{M}.csv"
            t0 = time.perf_counter()
            subprocess.run(
                exe + ["observe", "--robot", str(robot_path), "-o", str(out_path), str(log_path)], check=True, env=env
            )
            offline = rows * M / (time.perf_counter() - t0)
            n_loop = min(rows, 2000)
            naive = make_observer("cc", robot)
            naive.model_1 = naive.model  # the straightforward loop: numpy kinematics per row
            t0 = time.perf_counter()
            for k in range(n_loop):
                naive.update(t[k], tof[k], roll[k], pitch[k])
            loop = n_loop * M / (time.perf_counter() - t0)
            obs = make_observer("cc", robot)
            lat = np.empty(n_loop)
            for k in range(n_loop):
                s = time.perf_counter()
                obs.update(t[k], tof[k], roll[k], pitch[k])
                lat[k] = time.perf_counter() - s
            print(
                f"{M:7d} {rows:7d} {offline / 1e6:18.3f} {loop / 1e6:15.3f} {offline / loop:8.1f} "
                f"{np.median(lat) * 1e6:15.0f} {np.percentile(lat, 99) * 1e6:9.0f}"
            )


def _toml(robot) -> str:
    d = robot.to_dict()
    out = [f'name = "{d["name"]}"']
    for m in d["modules"]:
        out.append("[[modules]]")
        out += [f'{k} = "{v}"' if isinstance(v, str) else f"{k} = {v}" for k, v in m.items()]
    return "\n".join(out) + "\n"


if __name__ == "__main__":
    main()
