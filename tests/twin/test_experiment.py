"""``softtwin experiment --sim``: the paper's evaluation on the twin, its JSON, its figures."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from softtwin import experiment as ex
from softtwin.evaluation import TABLE_KEYS, TABLE_ROWS
from softtwin.model.robot import load_robot

PETER = str(Path(__file__).resolve().parents[2] / "robots" / "peter.toml")


@pytest.fixture(scope="module")
def both():
    """Both observers on the same 30 s run (seed 0)."""
    return ex.run_experiments(load_robot(PETER), ("cc", "rigid"), duration_s=30.0, seed=0)


def test_the_default_observer_beats_the_papers_by_at_least_35_percent_in_global_mae(both):
    cc, rigid = both["cc"].table["Global"]["mae"], both["rigid"].table["Global"]["mae"]
    assert cc <= 0.65 * rigid
    assert 1.0 < rigid < 10.0  # the rigid model: a few mm


def test_the_rigid_error_grows_towards_the_workspace_boundary(both):
    bins = both["rigid"].by_reach
    assert len(bins) == ex.REACH_BINS and sum(b["samples"] for b in bins) == both["rigid"].samples
    mae = [b["global_mae_mm"] for b in bins]
    assert mae[-1] > 1.3 * mae[0] and mae[-1] == max(mae)
    # and with the bend: the rigid model ignores the sideways shift of a bending module
    r = both["rigid"]
    g = np.hypot(*(r.estimate[:, :2] - r.truth[:, :2]).T)
    bent = r.bend_rad > np.median(r.bend_rad)
    assert g[bent].mean() > g[~bent].mean()


def test_the_run_reaches_towards_the_boundary_and_every_command_is_accepted(both):
    r = both["cc"]
    assert r.reach_m.max() > 0.012 and np.degrees(r.bend_rad.max()) > 10
    assert r.commands["sent"] > 100 and r.commands["acked"] == r.commands["sent"]


def test_both_observers_see_the_same_run(both):
    assert np.array_equal(both["cc"].truth, both["rigid"].truth)
    assert not np.array_equal(both["cc"].estimate, both["rigid"].estimate)


def run_cli(capsys, *args) -> tuple[int, str, str]:
    rc = ex.main(list(args))
    out, err = capsys.readouterr()
    return rc, out, err


def test_json_is_one_object_with_the_papers_table(capsys):
    rc, out, err = run_cli(capsys, "--sim", "--robot", PETER, "--duration-s", "2", "--seed", "3", "--json")
    assert rc == 0 and err == ""  # no progress bar when stderr is not a terminal
    doc = json.loads(out)
    assert {"observer", "samples", "table", "robot_length_mm", "seed", "duration_s"} <= set(doc)
    assert doc["observer"] == "cc" and doc["samples"] == 20 and doc["seed"] == 3
    assert doc["duration_s"] == 2.0 and doc["robot_length_mm"] == pytest.approx(111.0)
    assert set(doc["table"]) == set(TABLE_ROWS)
    for row in TABLE_ROWS:
        assert set(doc["table"][row]) == set(TABLE_KEYS)
        assert all(isinstance(v, float) and v >= 0 for v in doc["table"][row].values())


def test_the_same_seed_gives_the_same_numbers_and_another_seed_others(capsys):
    runs = [
        run_cli(capsys, "--sim", "--robot", PETER, "--duration-s", "1.5", "--seed", s, "--observer", "rigid", "--json")[
            1
        ]
        for s in ("5", "5", "6")
    ]
    assert runs[0] == runs[1] and runs[0] != runs[2]


def test_text_output_is_the_papers_table_and_plot_writes_a_png(capsys, tmp_path):
    png = tmp_path / "xy.png"
    rc, out, _ = run_cli(capsys, "--sim", "--robot", PETER, "--duration-s", "1.5", "--plot", str(png))
    assert rc == 0
    assert "MAE" in out and "Global" in out and "% of the robot length" in out
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_without_sim_it_refuses(capsys):
    rc, _, err = run_cli(capsys)
    assert rc == 2 and "--sim" in err


def test_bad_arguments_are_refused():
    robot = load_robot(PETER)
    with pytest.raises(ValueError, match="observer"):
        ex.run_experiment(robot, "nope", duration_s=1.0)
    with pytest.raises(ValueError, match="period_s"):
        ex.run_experiment(robot, "cc", duration_s=1.0, period_s=0.0)
