"""`softtwin move --sim`: the closed loop on the twin from the command line."""

from __future__ import annotations

import json

import numpy as np
import pytest

from softtwin import kinematics as kin
from softtwin.cli import main

KEYS = {"reached", "time_s", "true_error_mm", "observed_error_mm", "pulses"}


def _target_mm(lengths_mm) -> str:
    from softtwin.robot import default_robot_path, load_robot

    geo = kin.Geometry.of(load_robot(default_robot_path()))
    p = kin.fk_lengths(geo, np.asarray(lengths_mm, float) * 1e-3).p_tip * 1e3
    return ",".join(f"{v:.3f}" for v in p)


def test_move_prints_exactly_the_json_keys_and_exits_0_when_reached(capsys):
    # the = form: X may be negative (argparse would take "-1.2,..." for an option)
    code = main(["move", "--sim", f"--target-mm={_target_mm([54, 50, 52, 51, 55, 53])}", "--seed", "2", "--json"])
    out = json.loads(capsys.readouterr().out)
    assert set(out) == KEYS
    assert code == 0 and out["reached"] is True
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


def test_move_exits_1_on_a_time_out(capsys):
    code = main(["move", "--sim", f"--target-mm={_target_mm([58, 47, 50, 57, 49, 52])}", "--timeout-s", "0.2", "--json"])
    out = json.loads(capsys.readouterr().out)
    assert code == 1 and out["reached"] is False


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

    from softtwin.move import SimSession
    from softtwin.robot import default_robot_path, load_robot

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
