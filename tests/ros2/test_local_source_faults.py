"""The server's fault rules in the ROS 2 bridge's local mode (``softtwin ros2 --sim``):
``LocalSource`` on the twin behind a pty, in this process (no ROS needed)."""

from __future__ import annotations

import time

import numpy as np
import pytest

from softtwin.model.kinematics import Geometry, fk_lengths
from softtwin.model.robot import default_robot_path, load_robot
from softtwin.ros2.source import LocalSource

FAR = [55, 50, 52, 50, 56, 51]  # actuator lengths [mm] of a target a few seconds away


def _wait(cond, timeout_s: float, step_s: float = 0.01):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        v = cond()
        if v:
            return v
        time.sleep(step_s)
    return cond()


@pytest.fixture
def source():
    robot = load_robot(default_robot_path())
    src = LocalSource(robot, None, tolerance_m=3e-3).start()
    assert _wait(lambda: src.snapshot().valid, 10), "the bridge never saw valid sensors"
    yield src
    src.close()


def _far_target(src) -> np.ndarray:
    return fk_lengths(Geometry.of(src.robot), np.asarray(FAR, float) * 1e-3).p_tip


def _moving(src) -> None:
    ok, why = src.move(_far_target(src), None)
    assert ok, why
    assert _wait(lambda: src.snapshot().mode == "moving", 3), src.snapshot()
    assert _wait(lambda: src.snapshot().valves != "------", 3), "the move sent no pulse"


def test_a_frozen_imu_stops_the_move_and_stays_invalid_until_it_reads_again(source):
    _moving(source)
    source.twin.set_sensor_fault("imu", 2, "freeze")
    assert _wait(lambda: source.snapshot().mode == "failed", 5), source.snapshot()
    assert "frozen" in source.snapshot().reason
    assert _wait(lambda: source.snapshot().valves == "------", 1)
    assert source.health.imu_frozen[1] is not None
    assert not source.snapshot().valid
    source.twin.set_sensor_fault("imu", 2, None)
    assert _wait(lambda: source.snapshot().valid, 3), "valid again once the IMU reads again"


def test_an_estop_latches_and_a_reset_closes_the_valves_and_starts_a_new_loop(source):
    _moving(source)
    before = source.controller
    ok, _ = source.estop()
    assert ok
    assert _wait(lambda: source.snapshot().valves == "VVVVVV", 0.5)
    ok, why = source.move(_far_target(source), None)
    assert not ok and "e-stop" in why
    time.sleep(0.1)
    ok, _ = source.reset()
    assert ok
    assert _wait(lambda: source.snapshot().valves == "------", 0.3), source.snapshot().valves
    assert _wait(lambda: source.controller is not before, 1)
    ok, _ = source.move(_far_target(source), None)
    assert ok
    assert _wait(lambda: source.snapshot().mode in ("reached", "failed", "timeout"), 30)
    assert source.snapshot().mode == "reached", source.snapshot().reason


def test_a_blocked_loop_closes_the_valves_from_the_watchdog(source, monkeypatch):
    _moving(source)
    step = source._step
    blocked = {"done": False}

    def stuck():
        if not blocked["done"]:
            blocked["done"] = True
            time.sleep(0.6)
        step()

    monkeypatch.setattr(source, "_step", stuck)
    assert _wait(lambda: blocked["done"], 1)
    assert _wait(lambda: source.snapshot().valves == "------" and source.snapshot().mode == "stopped", 2), (
        source.snapshot()
    )
    assert "stalled" in source.snapshot().reason
