"""Closed-loop faults on the VirtualDevice (virtual clock): sensor faults (8); and a frozen sensor
on the real server. Random moves and geometry edits (10): test_faults_random.py."""

from __future__ import annotations

import time

import numpy as np
import pytest
from faults_helpers import NEAR, WsClient, ensure_idle, fault_server, figure, reachable_tip_mm, start_actuating_move  # noqa: F401

from softtwin.model import kinematics as kin
from softtwin.model.actuator import Valve
from softtwin.move import SimSession

MM = 1e-3


@pytest.fixture(scope="module")
def robot():
    from softtwin.model.robot import default_robot_path, load_robot

    return load_robot(default_robot_path())


def _target(robot, seed):
    geo = kin.Geometry.of(robot)
    lo, hi = geo.flat_limits()
    return kin.fk_lengths(geo, np.random.default_rng(seed).uniform(lo + 0.5 * (hi - lo), hi)).p_tip


@pytest.mark.parametrize(
    "sensor,fault",
    [("tof", "zero"), ("tof", "max"), ("tof", "freeze"), ("tof", "outliers_x10"), ("imu", "freeze"), ("imu", "silent")],
)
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
    over = [e for e in s.sim.limit_log if e.kind in ("over_max", "burst")]
    detect = (s.loop.t_end - t_fault) * 1e3 if s.loop.t_end is not None else float("nan")
    figure(
        f"8 {sensor} {fault}",
        f"move ended {str(status.mode)!r} {detect:.0f} ms after the fault "
        f"({status.reason[:60]!r}); inflations started "
        f">50 ms after the fault: {len(late_inf)}; over-limit events {len(over)}; "
        f"max length {s.sim.lengths().max() * 1e3:.1f} mm (limit {hi.max() * 1e3:.1f})",
    )
    assert over == [] and np.all(s.sim.lengths() <= hi + 0.1 * MM)
    assert status.mode == "failed" and late_inf == []
    if fault == "freeze":  # the loop names the sensor (the server marks it frozen)
        assert status.suspect == ("imu" if sensor == "imu" else "module", 2)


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
    figure(
        "8 tof outliers x10 rate",
        f"move ended {str(status.mode)!r} in {status.elapsed_s:.1f} s, true error "
        f"{true_err * 1e3:.2f} mm, over-limit events {len(over)}",
    )
    assert status.mode == "reached" and true_err <= 3.0 * MM
    assert over == [] and np.all(s.sim.lengths() <= hi + 0.1 * MM)


@pytest.mark.parametrize("sensor", ["imu", "tof"])
def test_f08_a_frozen_sensor_is_marked_invalid_on_the_server_until_its_reading_changes(fault_server, sensor):
    """On the real server (the twin behind a pty): a sensor frozen mid-move stops the move
    (``sensor_invalid``), is shown not OK in the state and makes it invalid, so the next move is
    refused ``not_ready``; once the sensor reads again (fault cleared) the state is valid and a
    move starts."""
    srv = fault_server
    op = WsClient(srv.ws_url, srv.token, "operator")
    try:
        start_actuating_move(op, srv)
        t_fault = time.monotonic()
        srv.twin.set_sensor_fault(sensor, 2, "freeze")
        ev = op.seen(lambda m: m["type"] == "event" and m["kind"] == "sensor_invalid", timeout=6)
        detect = time.monotonic() - t_fault
        name = {"imu": "IMU", "tof": "TOF"}[sensor]
        marked = op.seen(
            lambda m: m["type"] == "event" and m["kind"] == "sensor_invalid" and f"(frozen: {name} 2" in m["message"],
            timeout=2,
        )
        assert marked["data"]["modules"] == [2]
        st = op.state(lambda s: s["mode"] != "moving" and not s["sensors"][1][f"{sensor}_ok"], timeout=2)
        assert not st["valid"] and st["sensors"][0][f"{sensor}_ok"]
        assert srv.service.sensors.frozen() == [1]
        time.sleep(0.3)
        assert not srv.service.valid, "a frozen sensor stays invalid while it repeats itself"
        op.send({"type": "move", "position_mm": reachable_tip_mm(srv.service.robot, NEAR)})
        err = op.recv_until(lambda m: m["type"] == "error", 3)
        assert err["code"] == "not_ready", err
        srv.twin.set_sensor_fault(sensor, 2, None)
        t_clear = time.monotonic()
        op.state(lambda s: s["valid"] and s["sensors"][1][f"{sensor}_ok"], timeout=4)
        back = time.monotonic() - t_clear
        figure(
            f"8 {sensor} frozen, server",
            f"move stopped {detect * 1e3:.0f} ms after the freeze ({ev['message'][:50]!r}); "
            f"{marked['message']!r}; the next move refused not_ready; valid again {back * 1e3:.0f} ms after it "
            "read again",
        )
        op.send({"type": "move", "position_mm": reachable_tip_mm(srv.service.robot, NEAR)})
        ev = op.recv_until(lambda m: m["type"] in ("event", "error") and m.get("kind") != "geometry", 5)
        assert ev["type"] == "event" and ev["kind"] == "move_started", ev
    finally:
        ensure_idle(srv, op)
        op.close()


def test_f08_move_sim_marks_a_frozen_imu_invalid_until_it_reads_again(robot):
    """``softtwin move --sim`` (SimSession) applies the server's rule: the sensor the loop found
    frozen is invalid until its reading changes (softtwin.estimation.health)."""
    s = SimSession(robot, seed=2, preroll_s=1.0)
    s.sim.set_sensor_fault("imu", 2, "freeze")
    r = s.move(_target(robot, 41))
    assert not r.reached and r.status.suspect == ("imu", 2), r.status
    s.run_for(0.2)
    assert not s.feed.estimate(s.now).valid
    assert s.move(_target(robot, 42)).start_reason.startswith("sensor invalid")
    s.sim.set_sensor_fault("imu", 2, None)
    s.run_for(0.2)
    assert s.feed.estimate(s.now).valid
