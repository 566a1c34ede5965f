"""`softtwin move --sim`: the closed loop on the twin from the command line."""

from __future__ import annotations

import json

import numpy as np
import pytest

from softtwin.cli import main
from softtwin.model import kinematics as kin

KEYS = {"reached", "time_s", "true_error_mm", "observed_error_mm", "pulses", "mode", "reason"}


def _target_mm(lengths_mm) -> str:
    from softtwin.model.robot import default_robot_path, load_robot

    geo = kin.Geometry.of(load_robot(default_robot_path()))
    p = kin.fk_lengths(geo, np.asarray(lengths_mm, float) * 1e-3).p_tip * 1e3
    return ",".join(f"{v:.3f}" for v in p)


def test_move_prints_exactly_the_json_keys_and_exits_0_when_reached(capsys):
    # the = form (X may be negative here; the space-separated form is tested below)
    code = main(["move", "--sim", f"--target-mm={_target_mm([54, 50, 52, 51, 55, 53])}", "--seed", "2", "--json"])
    out = json.loads(capsys.readouterr().out)
    assert set(out) == KEYS
    assert code == 0 and out["reached"] is True and out["mode"] == "reached"
    assert isinstance(out["reason"], str)
    assert out["true_error_mm"] <= 3.0 and out["observed_error_mm"] <= 3.0
    assert 0 < out["time_s"] < 15 and out["pulses"] > 0


def test_move_of_a_platform_prints_a_readable_line(capsys):
    code = main(["move", "--sim", "--target-mm", "2,-1,55", "--platform", "1", "--tolerance-mm", "3"])
    out = capsys.readouterr().out
    assert code == 0
    assert out.startswith("platform 1 reached in ") and "true error" in out and "pulses" in out


def test_move_exits_1_when_the_target_is_unreachable(capsys):
    code = main(["move", "--sim", "--target-mm", "0,0,300", "--json"])
    out = json.loads(capsys.readouterr().out)
    assert code == 1
    assert set(out) == KEYS and out["reached"] is False and out["pulses"] == 0
    assert out["mode"] == "refused" and out["reason"]  # why it did not start


def test_move_exits_1_on_a_time_out(capsys):
    code = main(
        ["move", "--sim", f"--target-mm={_target_mm([58, 47, 50, 57, 49, 52])}", "--timeout-s", "0.2", "--json"]
    )
    out = json.loads(capsys.readouterr().out)
    assert code == 1 and out["reached"] is False
    assert out["mode"] == "timeout" and "after 0.2 s" in out["reason"]  # why it ended


def test_a_negative_x_after_a_space_is_the_targets_value(capsys, monkeypatch):
    """`--target-mm -5,3,108`: argparse alone reads "-5,3,108" as an option ("expected one
    argument"); the CLI takes it as the value, as the = form."""
    from softtwin import move

    seen = []
    real = move.SimSession.move

    def spy(self, target_m, *args, **kwargs):
        seen.append(np.array(target_m, float))
        return real(self, target_m, *args, **kwargs)

    monkeypatch.setattr(move.SimSession, "move", spy)
    code = main(["move", "--sim", "--target-mm", "-5,3,108", "--timeout-s", "2", "--json"])
    out = json.loads(capsys.readouterr().out)
    assert code in (0, 1) and set(out) == KEYS
    assert len(seen) == 1 and np.allclose(seen[0], [-0.005, 0.003, 0.108])
    # the standalone entry point (python -m softtwin.move) too, and a refusal says why
    assert move.main(["--sim", "--target-mm", "-5,3,300", "--json"]) == 1
    out = json.loads(capsys.readouterr().out)
    assert np.allclose(seen[1], [-0.005, 0.003, 0.300]) and out["mode"] == "refused" and out["reason"]


def test_only_a_value_that_starts_like_a_negative_number_is_joined():
    from softtwin.cli import join_negative_values

    opts = ("--target-mm",)
    assert join_negative_values(["move", "--target-mm", "-5,3,108"], opts) == ["move", "--target-mm=-5,3,108"]
    assert join_negative_values(["--target-mm", "-.5,0,100"], opts) == ["--target-mm=-.5,0,100"]
    assert join_negative_values(["--target-mm", "5,-3,108"], opts) == ["--target-mm", "5,-3,108"]
    assert join_negative_values(["--target-mm", "--json"], opts) == ["--target-mm", "--json"]
    assert join_negative_values(["--target-mm"], opts) == ["--target-mm"]
    assert join_negative_values(["--", "--target-mm", "-5"], opts) == ["--", "--target-mm", "-5"]
    assert join_negative_values(["--seed", "-5"], opts) == ["--seed", "-5"]


@pytest.mark.parametrize(
    "args, message",
    [
        (["--sim", "--target-mm", "1,2"], "--target-mm: expected X,Y,Z in mm, got '1,2'"),
        (["--sim", "--target-mm", "a,b,c"], "--target-mm: expected X,Y,Z in mm, got 'a,b,c'"),
        (["--sim", "--target-mm", "0,0,100", "--platform", "3"], "--platform: expected 1..2"),
        (["--sim", "--target-mm", "0,0,100", "--tolerance-mm", "0"], "--tolerance-mm: must be > 0"),
        (["--target-mm", "0,0,100"], "add --sim"),
        (["--sim", "--target-mm", "0,0,100", "--robot", "no/such/robot.toml"], "no/such/robot.toml"),
    ],
)
def test_bad_arguments_exit_2_with_a_clear_message(capsys, args, message):
    assert main(["move", *args]) == 2
    assert message in capsys.readouterr().err


def test_a_missing_target_is_an_argparse_error_with_exit_2(capsys):
    with pytest.raises(SystemExit) as e:
        main(["move", "--sim"])
    assert e.value.code == 2
    assert "--target-mm" in capsys.readouterr().err


def test_run_for_ends_when_less_than_a_nanosecond_is_left():
    """The virtual clock counts whole ns: a sub-ns remainder must not loop for ever."""
    import signal

    from softtwin.model.robot import default_robot_path, load_robot
    from softtwin.move import SimSession

    s = SimSession(load_robot(default_robot_path()), seed=0, preroll_s=0.0)
    signal.signal(signal.SIGALRM, lambda *_: (_ for _ in ()).throw(TimeoutError("run_for did not return")))
    signal.alarm(10)
    try:
        t0 = s.now
        s.run_for(0.0123456789012)
        s.run_for(3e-10)
    finally:
        signal.alarm(0)
    assert abs(s.now - (t0 + 0.0123456789012)) < 2e-9


def _tip(geo, lengths_mm):
    return kin.fk_lengths(geo, np.asarray(lengths_mm, float) * 1e-3).p_tip


def test_a_vent_cut_short_by_a_stop_leaves_no_room_the_firmware_lacks():
    """Regression (fault 10): the loop counts a pulse whole when it sends it, so a vent cut short
    by a stop gave back room the firmware never had; SimSession did not sync the loop's fill
    budget from STA as the server does, and the next INF was refused (NAK LIMIT)."""
    from softtwin.model.robot import default_robot_path, load_robot
    from softtwin.move import SimSession

    robot = load_robot(default_robot_path())
    geo = kin.Geometry.of(robot)
    s = SimSession(robot, seed=1, preroll_s=1.0, device_args={"firmware_args": {"fill_max_ms": 520}})
    assert s.move(_tip(geo, [56, 47, 47, 46.5, 46.5, 46.5])).reached  # actuator 1.0 fills ~0.4 s
    s.run_for(1.5)
    assert s.loop.start(_tip(geo, [47, 47, 47, 46.5, 46.5, 46.5]), None, s.now, s.feed.estimate(s.now)).ok
    s.run_for(0.06)  # a long vent of actuator 1.0 is running ...
    s.loop.stop()  # ... and cut short
    s.run_for(0.1)
    fw = s.device.firmware.fills_ms()[0] / 1e3
    assert fw > 0.35 and s.loop.budget.fill_s[0] >= fw - 1e-3  # the loop knows the air is still in
    res = s.move(_tip(geo, [59.7, 47, 47, 46.5, 46.5, 46.5]))  # needs more than the firmware's room
    assert s.device.counters.naks == 0, res.status.reason
    assert "refused" not in res.status.reason


def test_set_geometry_applies_an_edit_as_the_server_does():
    """SimSession.set_geometry: validated like the server's set_geometry, refused while moving or
    for other actuators; a new observer (primed: the pose stays known) and a new loop; the twin
    keeps the physical robot."""
    from softtwin.model.robot import RobotError, default_robot_path, load_robot
    from softtwin.move import SimSession

    robot = load_robot(default_robot_path())
    geo = kin.Geometry.of(robot)
    s = SimSession(robot, seed=2, preroll_s=1.0)
    edit = robot.to_dict()
    edit["modules"][1]["length_max_mm"] = 55.0
    edit["modules"][0]["radius_mm"] = 31.0
    assert s.loop.start(_tip(geo, [52, 50, 50, 50, 51, 50]), None, s.now, s.feed.estimate(s.now)).ok
    with pytest.raises(RuntimeError, match=r"refused while moving \(stop first\)"):
        s.set_geometry(edit)
    s.loop.stop()
    bad = robot.to_dict()
    bad["modules"][1]["length_max_mm"] = 40.0
    with pytest.raises(RobotError, match=r"^set_geometry: modules\[1\]\.length_max_mm: must be greater than"):
        s.set_geometry(bad)
    other = robot.to_dict()
    other["modules"][0]["actuators"] = 4
    with pytest.raises(RobotError, match="the connected robot has 2 modules with 3,3 actuators"):
        s.set_geometry(other)
    loop, sim = s.loop, s.sim
    assert s.robot is robot
    s.run_for(0.3)
    new = s.set_geometry(edit)
    assert s.robot is new and s.feed.robot is new and s.loop is not loop and s.loop.robot is new
    assert np.allclose(s.loop.hi[3:], 0.055) and np.allclose(s.feed.observer.geo.radius, [0.031, 0.030])
    est = s.feed.estimate(s.now)
    assert est is not None and est.valid  # primed with the latest readings
    assert np.allclose(s.loop.budget.fill_s, np.asarray(s.device.last_status.fills_s))  # from STA
    assert s.sim is sim and s.sim.robot is robot  # the twin keeps the real robot
    res = s.move(_tip(kin.Geometry.of(new), [52, 50, 50, 50, 51, 50]))
    assert res.status is not None and s.device.counters.naks == 0


def test_an_edit_that_lowers_length_max_below_an_actuator_lets_the_next_move_vent_it_back():
    """Not a sensor fault: the actuator really is longer than the new limit; the loop vents it."""
    from softtwin.model.robot import default_robot_path, load_robot
    from softtwin.move import SimSession

    robot = load_robot(default_robot_path())
    # venting 11.5 mm down to the vent floor of a freshly stretched actuator, which a vent only
    # approaches, takes 25-35 s: more than the default 30 s time-out
    s = SimSession(robot, seed=3, preroll_s=1.0, loop_args={"timeout_s": 60.0})
    geo = kin.Geometry.of(robot)
    assert s.move(_tip(geo, [58, 47, 47, 46.5, 46.5, 46.5])).reached
    assert s.sim.lengths()[0] > 0.055  # 8 mm beyond the limit about to be set
    edit = robot.to_dict()
    edit["modules"][0]["length_max_mm"] = 47.0
    new = s.set_geometry(edit)
    res = s.move(_tip(kin.Geometry.of(new), [46.5] * 6))
    assert res.reached, res.start_reason or res.status.reason
    assert s.sim.lengths()[0] < 0.048 and s.device.counters.naks == 0


def test_a_new_observer_after_an_edit_starts_from_the_filtered_heights_not_one_raw_reading():
    from softtwin.model.robot import default_robot_path, load_robot
    from softtwin.move import SimSession

    robot = load_robot(default_robot_path())
    s = SimSession(robot, seed=4, preroll_s=2.0)
    old = s.feed.observer
    filtered = [f.x for f in old.filters]
    assert not np.allclose(filtered, s.feed.tof_raw - old.geo.tof_offset, atol=1e-5)  # they differ
    edit = robot.to_dict()
    edit["modules"][0]["radius_mm"] = 31.0
    s.set_geometry(edit)
    assert s.feed.observer is not old
    assert np.allclose([f.x for f in s.feed.observer.filters], filtered, atol=1e-12)
