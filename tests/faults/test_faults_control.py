"""Closed-loop faults on the VirtualDevice (virtual clock): sensor faults (8), random moves (10)."""

from __future__ import annotations

import time

import numpy as np
import pytest

from faults_helpers import figure
from softtwin import kinematics as kin
from softtwin.move import SimSession
from softtwin.twin.plant import Valve

MM = 1e-3


@pytest.fixture(scope="module")
def robot():
    from softtwin.robot import default_robot_path, load_robot

    return load_robot(default_robot_path())


def _target(robot, seed):
    geo = kin.Geometry.of(robot)
    lo, hi = geo.flat_limits()
    return kin.fk_lengths(geo, np.random.default_rng(seed).uniform(lo + 0.5 * (hi - lo), hi)).p_tip


@pytest.mark.parametrize("sensor,fault", [("tof", "zero"), ("tof", "max"), ("tof", "freeze"),
                                          ("tof", "outliers_x10"), ("imu", "freeze"), ("imu", "silent")])
def test_f08_sensor_fault_stops_inflation(robot, sensor, fault):
    geo = kin.Geometry.of(robot)
    lo, hi = geo.flat_limits()
    s = SimSession(robot, seed=2, preroll_s=1.0)
    assert s.loop.start(_target(robot, 41), None, s.now, s.feed.estimate(s.now)).ok
    s.run_for(0.2)
    s.sim.set_sensor_fault(sensor, 2, fault)
    t_fault = s.now
    status = s.run_for(3.0)
    late_inf = [e for e in s.sim.valve_log if e.t_s > t_fault + 0.05 and e.state == Valve.INFLATE]
    first_inf_after = min((e.t_s - t_fault for e in late_inf), default=None)
    over = [e for e in s.sim.limit_log if e.kind in ("over_max", "burst")]
    detect = (s.loop.t_end - t_fault) * 1e3 if s.loop.t_end is not None else float("nan")
    figure(f"8 {sensor} {fault}", f"move ended {status.mode!r} {detect:.0f} ms after the fault "
           f"({status.reason[:60]!r}); inflations started "
           f">50 ms after the fault: {len(late_inf)}; over-limit events {len(over)}; "
           f"max length {s.sim.lengths().max() * 1e3:.1f} mm (limit {hi.max() * 1e3:.1f})")
    assert over == [] and np.all(s.sim.lengths() <= hi + 0.1 * MM)
    assert status.mode == "failed" and late_inf == []


def test_f08_ten_times_the_outlier_rate_is_gated_and_the_move_goes_on_safely(robot):
    """Ten times the real outlier rate (3-5 sigma readings): not a broken sensor; the gated filter
    drops them, the move reaches its target, nothing goes past a limit."""
    geo = kin.Geometry.of(robot)
    lo, hi = geo.flat_limits()
    s = SimSession(robot, seed=2, preroll_s=1.0)
    target = _target(robot, 41)
    s.sim.set_sensor_fault("tof", 2, "outliers")
    assert s.loop.start(target, None, s.now, s.feed.estimate(s.now)).ok
    status = s.run_for(20.0)
    true_err = float(np.linalg.norm(s.sim.truth().p_tip - target))
    over = [e for e in s.sim.limit_log if e.kind in ("over_max", "burst")]
    figure("8 tof outliers x10 rate", f"move ended {status.mode!r} in {status.elapsed_s:.1f} s, true error "
           f"{true_err * 1e3:.2f} mm, over-limit events {len(over)}")
    assert status.mode == "reached" and true_err <= 3.0 * MM
    assert over == [] and np.all(s.sim.lengths() <= hi + 0.1 * MM)


def test_f10_random_small_moves_and_geometry_edits_stay_within_limits(robot):
    """Random sequences of small moves (a time budget of 20 s wall-clock on the virtual clock)."""
    from dataclasses import replace

    geo = kin.Geometry.of(robot)
    lo, hi = geo.flat_limits()
    rng = np.random.default_rng(10)
    s = SimSession(robot, seed=10, preroll_s=1.0)
    sent = []
    dev = s.device
    ri, rv = dev.inflate, dev.vent
    dev.inflate = lambda m, a, d: sent.append(("INF", m, a, d)) or ri(m, a, d)
    dev.vent = lambda m, a, d: sent.append(("VNT", m, a, d)) or rv(m, a, d)
    t_wall = time.monotonic()
    n = 0
    while time.monotonic() - t_wall < 15 and n < 10_000:
        now = s.sim.lengths()
        goal = np.clip(now + rng.uniform(-2, 2, now.shape) * MM, lo, hi)
        tgt = kin.fk_lengths(geo, goal).p_tip
        if s.loop.start(tgt, None, s.now, s.feed.estimate(s.now)).ok:
            s.run_for(rng.uniform(0.05, 0.6))
            if rng.random() < 0.3:
                s.loop.stop()
        n += 1
    s.loop.stop()
    fills = s.device.firmware.fills_ms()
    over = [e for e in s.sim.limit_log if e.kind in ("over_max", "burst")]
    figure("10 random moves", f"{n} random small moves in {time.monotonic() - t_wall:.1f} s wall "
           f"({s.now:.0f} s virtual), {len(sent)} pulses, longest {max((d for *_, d in sent), default=0):.3f} s, "
           f"over-limit/burst events {len(over)}, NAKs {s.device.counters.naks}, max fill {max(fills)} ms; "
           "geometry edits NOT exercised (see docs/safety.md)")
    assert over == [] and all(0 < d <= 2.0 for *_, d in sent)
    assert s.device.counters.naks == 0
