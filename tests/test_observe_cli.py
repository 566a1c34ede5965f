from pathlib import Path

import numpy as np
import pytest

from softtwin.cli import main
from softtwin.sensorlog import LogError, format_sensor_csv, parse_sensor_csv, pose_header
from test_observers import noisy_log

ROBOTS = Path(__file__).resolve().parents[1] / "robots"

PETER = str(ROBOTS / "peter.toml")
HEADER = "t_s,m1_tof_mm,m1_roll_deg,m1_pitch_deg,m2_tof_mm,m2_roll_deg,m2_pitch_deg"


def write(tmp_path, text, name="s.csv"):
    p = tmp_path / name
    p.write_text(text)
    return str(p)


def test_observe_writes_one_row_per_input_row_with_the_contract_header(tmp_path, peter, capsys):
    t, tof, roll, pitch, truth = noisy_log(peter, duration=5.0)
    src = write(tmp_path, format_sensor_csv(t, tof, roll, pitch))
    assert main(["observe", "--robot", PETER, src]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0] == ",".join(pose_header(2))
    assert lines[0] == "t_s,m1_x_mm,m1_y_mm,m1_z_mm,m2_x_mm,m2_y_mm,m2_z_mm,tip_x_mm,tip_y_mm,tip_z_mm"
    assert len(lines) == len(t) + 1
    last = np.array(lines[-1].split(","), dtype=float)
    assert np.linalg.norm(last[-3:] - truth.p_tip[-1] * 1e3) < 5.0


def test_empty_cells_are_predicted_through(tmp_path, capsys):
    text = HEADER + "\n0.0,50,0,0,50,0,0\n0.01,,0.5,,,,\n0.02,51,,,,,\n"
    assert main(["observe", "--robot", PETER, write(tmp_path, text)]) == 0
    rows = capsys.readouterr().out.splitlines()[1:]
    assert len(rows) == 3 and all(r.count(",") == 9 and ",," not in r for r in rows)


def test_positions_are_left_empty_until_their_sensors_have_reported(tmp_path, capsys):
    text = HEADER + "\n0.0,50,0,0,,,\n0.01,,,,50,0,0\n"
    assert main(["observe", "--robot", PETER, write(tmp_path, text)]) == 0
    rows = capsys.readouterr().out.splitlines()[1:]
    assert rows[0] == "0.0000,0.000,0.000,50.000" + "," * 6  # module 1 known, module 2 and tip not yet
    assert "," * 2 not in rows[1]


@pytest.mark.parametrize(
    "text, match",
    [
        (HEADER + ",m3_speed\n", r"s.csv:1: column m3_speed: unknown column"),
        (HEADER.replace(",m2_pitch_deg", "") + "\n", r"s.csv:1: column m2_pitch_deg: missing column"),
        (HEADER + ",m3_tof_mm,m3_roll_deg,m3_pitch_deg\n", r"s.csv:1: the log has 3 modules, the robot has 2"),
        ("m1_tof_mm,t_s\n", r"s.csv:1: column m1_tof_mm: the first column must be t_s"),
        (HEADER + ",m1_tof_mm\n", r"column m1_tof_mm: duplicate column"),
        (HEADER + "\n0,50,0,0,50,0,0\n0.1,5O,0,0,50,0,0\n", r"s.csv:3: column m1_tof_mm: not a number: '5O'"),
        (HEADER + "\n0,50,0,0,50,0,0\n0.1,50,nan,0,50,0,0\n", r"s.csv:3: column m1_roll_deg: not a finite number"),
        (HEADER + "\n0,50,0,0,50,0,inf\n", r"s.csv:2: column m2_pitch_deg: not a finite number"),
        (
            HEADER + "\n0,50,0,0,50,0,0\n0.2,50,0,0,50,0,0\n0.1,50,0,0,50,0,0\n",
            r"s.csv:4: column t_s: time goes backwards",
        ),
        (HEADER + "\n0,50,0,0,50,0\n", r"s.csv:2: expected 7 cells, got 6"),
        (HEADER + "\n,50,0,0,50,0,0\n", r"s.csv:2: column t_s: the time must not be empty"),
        (HEADER + "\n0,50,0,0,50,0,0\n\n0.2,50,0,0,50,0,0\n", r"s.csv:3: empty line"),
        ("", r"s.csv:1: empty file"),
    ],
)
def test_bad_logs_are_refused_with_line_column_and_reason(tmp_path, text, match):
    with pytest.raises(LogError, match=match):
        parse_sensor_csv(text, str(tmp_path / "s.csv"), n_modules=2)


def test_a_refused_log_leaves_no_output_file(tmp_path, capsys):
    out = tmp_path / "out.csv"
    bad = write(tmp_path, HEADER + "\n0,50,0,0,50,0,0\n0.1,x,0,0,50,0,0\n")
    assert main(["observe", "--robot", PETER, "-o", str(out), bad]) == 2
    assert "s.csv:3: column m1_tof_mm: not a number" in capsys.readouterr().err
    assert not out.exists() and list(tmp_path.iterdir()) == [tmp_path / "s.csv"]


def test_output_file_is_written_whole(tmp_path):
    out = tmp_path / "out.csv"
    good = write(tmp_path, HEADER + "\n0,50,0,0,50,0,0\n0.1,51,1,0,50,0,0\n")
    assert main(["observe", "--robot", PETER, "--observer", "rigid", "-o", str(out), good]) == 0
    assert len(out.read_text().splitlines()) == 3


def test_fast_and_slow_parsers_agree(tmp_path, peter):
    from softtwin.sensorlog import _slow_parse

    t, tof, roll, pitch, _ = noisy_log(peter, duration=2.0)
    text = format_sensor_csv(t, tof, roll, pitch)
    log = parse_sensor_csv(text)
    lines = text.splitlines()
    slow = _slow_parse(lines[1:], "x", 7, lines[0].split(","))
    assert np.array_equal(np.isnan(slow[:, 1]), np.isnan(log.tof[:, 0]))
    assert np.allclose(slow[:, 1] * 1e-3, log.tof[:, 0], equal_nan=True)


def test_every_subcommand_has_help(capsys):
    from softtwin.cli import _EXTRA_COMMANDS, _register_extras, build_parser

    _EXTRA_COMMANDS[:] = _register_extras()
    sub = next(a for a in build_parser()._actions if a.__class__.__name__ == "_SubParsersAction")
    assert "observe" in sub.choices
    for cmd in sub.choices:
        with pytest.raises(SystemExit) as exit_:
            main([cmd, "--help"])
        assert exit_.value.code == 0
        assert f"usage: softtwin {cmd}" in capsys.readouterr().out
