"""Plant speed: one ``Plant.step`` for robots of 1-300 actuators, and a whole-log ``replay``.

Prints, per actuator count, the median time of one step (the twin's path: valve states in,
lengths out, exact integration with dead time) and the simulated-to-wall time ratio at a 100 Hz
step; then the time of ``replay`` over the longest real step-response log (170 s, 29 pulses)
for 1 and 8 parameter sets (the vectorised fit evaluates 8 at once), and of one
``softtwin calibrate`` joint fit of the real files.

Usage: python benchmarks/bench_plant.py [--steps N]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from softtwin.model.actuator import ActuatorParams, Plant, replay


def bench_step(n: int, steps: int) -> float:
    plant = Plant(ActuatorParams(), n)
    rng = np.random.default_rng(0)
    valves = rng.integers(-1, 2, size=(steps, n))
    valves[rng.random((steps, n)) < 0.9] = 0  # valves mostly closed, as in use
    times = []
    for k in range(steps):
        t0 = time.perf_counter()
        plant.step(valves[k], 0.01)
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=2000)
    args = ap.parse_args()
    print("actuators  step [us]  real-time factor at 100 Hz")
    for n in (1, 6, 27, 300):
        s = bench_step(n, args.steps)
        print(f"{n:9d}  {s * 1e6:9.1f}  {0.01 / s:10.0f}x")

    from softtwin.peterdata import load_step_responses, peter_data_dir

    if peter_data_dir() is None:
        print("real PETER data not found: replay benchmark skipped")
        return
    from softtwin import calibrate as cal

    logs = [cal.prepare_peter_log(x) for x in load_step_responses()]
    longest = max(logs, key=lambda lg: lg.t_s.size)
    for p in (1, 8):
        params = [ActuatorParams()] * p
        t0 = time.perf_counter()
        for _ in range(20):
            replay(params, longest.pulses, longest.t_s)
        print(
            f"replay of {longest.name} ({longest.t_s.size} readings, {len(longest.pulses)} pulses), {p} parameter "
            f"set(s): {(time.perf_counter() - t0) / 20 * 1e3:.1f} ms"
        )
    t0 = time.perf_counter()
    tof = cal.fit_tof(logs)
    cal.fit_actuator(logs, tof.sigma_rel, per_log=False)
    print(f"joint fit of the real files: {time.perf_counter() - t0:.2f} s")


if __name__ == "__main__":
    main()
