"""Closed-loop faults on the VirtualDevice (virtual clock): sensor faults (8). Random moves and
geometry edits (10): test_faults_random.py."""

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
