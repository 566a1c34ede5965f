"""``softtwin calibrate`` recovers the README's figures from the real files, and known parameters
from logs the twin itself generated."""

from __future__ import annotations

import argparse
import tomllib

import numpy as np
import pytest

from softtwin import calibrate as cal
from softtwin.model.actuator import ActuatorParams
from softtwin.peterdata import load_camera_heights, load_step_responses, require_peter_data_dir
from softtwin.twin.sensors import SensorParams


@pytest.fixture(scope="module")
def data_dir():
    return require_peter_data_dir()  # the repository's data/peter: never skipped


@pytest.fixture(scope="module")
def real(data_dir):
    logs = [cal.prepare_peter_log(x) for x in load_step_responses(data_dir)]
    cam = load_camera_heights(data_dir / "camera-heights" / "time_length_heights_filtered.csv")
    return cal.calibrate(logs, [cam])


def by_name(calib, stem):
    return next(lg for lg in calib.logs if lg.name.startswith(stem))


# --- the real files ----------------------------------------------------------------------


def test_logs_without_a_response_are_kept_for_the_noise_only(real):
    responsive = sorted(lg.name[:18] for lg in real.logs if lg.responsive)
    assert responsive == ["2024-10-3_12-37-20", "2024-10-3_12-40-28", "2024-10-3_12-58-57"]
    assert "did not respond" in " ".join(by_name(real, "2024-10-3_12-5-7").notes)
    assert "no fill commands" in " ".join(by_name(real, "2024-10-3_11-52-51").notes)


def test_the_unlogged_push_in_12_58_57_ends_the_part_used_for_the_actuator(real):
    lg = by_name(real, "2024-10-3_12-58-57")
    assert 130.5 < lg.t_s[lg.fit].max() < 131.9
    assert "unexplained jump" in " ".join(lg.notes)
    for other in ("2024-10-3_12-37-20", "2024-10-3_12-40-28"):
        assert by_name(real, other).fit.all()


def test_the_readme_actuator_figures_are_recovered_within_their_ranges(real):
    p = real.actuator.params
    assert 32.0 <= p.stroke_mm <= 41.0
    assert 0.55 <= p.tau_in_s <= 1.23
    assert 0.10 <= p.creep_fraction <= 0.30  # README: about 17 %
    assert 3.0 <= p.first_cycle_offset_mm * 0.66 <= 7.0  # what a 1 s cycle leaves: README +3..7 mm
    assert 0.0 <= p.dead_time_s <= 0.15  # README: about 0.04 s
    # tau_out: the README's ~1.4 s is what bare exponentials on the vents give; the plant,
    # which also models the creep recovery after each vent, needs a slower vent (docs/twin.md)
    assert 1.0 <= real.actuator.vents["tau_out_s"] <= 2.0
    assert 1.4 <= p.tau_out_s <= 3.5


def test_the_shipped_defaults_are_this_fit(real):
    p, d = real.actuator.params, ActuatorParams()
    for key in (
        "stroke_mm",
        "tau_in_s",
        "tau_out_s",
        "creep_fraction",
        "tau_creep_s",
        "first_cycle_offset_mm",
        "dead_time_s",
    ):
        assert getattr(d, key) == pytest.approx(getattr(p, key), rel=0.05), key


def test_the_readme_tof_figures_are_recovered(real):
    t = real.tof
    assert t.rate_hz == pytest.approx(7.02, abs=0.02)
    assert t.median_rate_hz == pytest.approx(6.99, abs=0.02)
    assert 0.026 <= t.sigma_rel <= 0.033  # README: 2.95 %
    assert t.outlier_prob < 0.01 and abs(t.kurtosis_moving) < 0.5  # no heavy tail in these files


def test_the_plant_replays_the_real_traces_within_3_5_mm_and_the_linear_model_misses_by_10(real):
    comp = real.comparison
    assert comp["overall"]["plant_mm"] <= 3.5
    assert 9.0 <= comp["overall"]["linear_measured_rest_mm"] <= 12.0
    for name, c in comp.items():
        assert c["plant_mm"] < 3.75, name  # 12-40-28, the noisiest file, is at 3.65
        assert c["plant_mm"] < c["linear_mm"] < c["linear_measured_rest_mm"] < c["linear_47_mm"], name
        assert c["plant_measured_rest_mm"] < c["linear_measured_rest_mm"], name


# --- synthetic round trip ----------------------------------------------------------------

TRUE = ActuatorParams(
    rest_length_mm=80.0,
    stroke_mm=36.0,
    tau_in_s=0.9,
    tau_out_s=1.5,
    creep_fraction=0.15,
    tau_creep_s=3.0,
    first_cycle_offset_mm=9.0,
    dead_time_s=0.05,
    burst_length_mm=200.0,
)
SENSORS = SensorParams(tof_sigma_rel=0.0295, tof_outlier_prob=0.01)


@pytest.fixture(scope="module")
def synthetic():
    rng = np.random.default_rng(2)
    logs = []
    for i in range(3):
        pulses = cal.protocol_pulses(rng.permutation([0.25, 0.5, 0.75, 1.0, 1.5, 2.0, 2.5]))
        logs.append(cal.simulate_log(TRUE, SENSORS, pulses, pulses[-1][0] + pulses[-1][2] + 3, rng, f"syn{i}"))
    return logs, cal.calibrate(logs, per_log=False)


def test_a_synthetic_log_round_trips_to_its_parameters_within_tolerance(synthetic):
    _, c = synthetic
    p, se = c.actuator.params, c.actuator.stderr
    tolerances = {  # stated in docs/twin.md: 10-20 %, creep time constant 60 %
        "stroke_mm": 0.10,
        "tau_in_s": 0.10,
        "tau_out_s": 0.15,
        "creep_fraction": 0.35,
        "tau_creep_s": 0.6,
        "first_cycle_offset_mm": 0.15,
    }
    for key, rel in tolerances.items():
        assert getattr(p, key) == pytest.approx(getattr(TRUE, key), rel=rel), key
        assert abs(getattr(p, key) - getattr(TRUE, key)) < 3.5 * se[key], key  # honest errors
    assert p.dead_time_s == pytest.approx(TRUE.dead_time_s, abs=0.03)
    assert p.rest_length_mm == pytest.approx(80.0, abs=1.0)
    assert c.actuator.rms_mm["overall"] == pytest.approx(0.0295 * 90, rel=0.15)  # the noise alone


def test_a_synthetic_log_round_trips_to_its_sensor_model(synthetic):
    _, c = synthetic
    assert c.tof.rate_hz == pytest.approx(7.02, rel=0.01)
    assert c.tof.jitter_s == pytest.approx(0.0017, rel=0.1)
    assert c.tof.sigma_rel == pytest.approx(0.0295, rel=0.1)
    assert 0.0 < c.tof.outlier_prob < 0.03


def test_the_softtwin_csv_round_trips_through_a_file(synthetic, tmp_path):
    lg = synthetic[0][0]
    valve = []
    for t0, v, d in lg.pulses:
        valve += [(t0, v), (t0 + d, 0)]
    path = tmp_path / "bench.csv"
    cal.write_softtwin_csv(path, lg.t_s, valve, lg.tof_m)
    back = cal.load_softtwin_csv(path)
    assert back.tof_m == pytest.approx(lg.tof_m)
    assert back.t_s == pytest.approx(lg.t_s, abs=1e-4)
    assert [(round(a, 4), v, round(d, 4)) for a, v, d in back.pulses] == [
        (round(a, 4), v, round(d, 4)) for a, v, d in lg.pulses
    ]
    assert back.responsive and not back.issues


def test_bad_lines_of_our_csv_are_reported_and_a_bad_header_refuses_the_file(tmp_path):
    path = tmp_path / "bad.csv"
    path.write_text("# a comment\nt_s,valve,tof_mm\n0.0,0,\n0.1,,80\n0.2,,x\n0.3,2,\n0.05,,81\n0.4,,8190\n0.5,,81\n")
    lg = cal.load_softtwin_csv(path)
    assert [i.line for i in lg.issues] == [5, 6, 7, 8]
    assert lg.tof_m.tolist() == pytest.approx([0.080, 0.081])
    path.write_text("time,valve,tof_mm\n")
    with pytest.raises(ValueError, match=r"bad.csv:1: header"):
        cal.load_softtwin_csv(path)
    path.write_text("t_s,valve,tof_mm,extra\n")
    with pytest.raises(ValueError, match="unknown column 'extra'"):
        cal.load_softtwin_csv(path)


# --- command line ------------------------------------------------------------------------


def test_main_prints_toml_tables_ready_to_paste(synthetic, tmp_path, capsys):
    logs, _ = synthetic
    paths = []
    for i, lg in enumerate(logs):
        valve = [(a, v) for t0, v, d in lg.pulses for a, v in ((t0, v), (t0 + d, 0))]
        paths.append(tmp_path / f"bench{i}.csv")
        cal.write_softtwin_csv(paths[-1], lg.t_s, valve, lg.tof_m)
    assert cal.main(["--no-per-log", "--tof-offset-mm", "35", *map(str, paths)]) == 0
    out = capsys.readouterr().out
    doc = tomllib.loads(out)
    assert set(doc) == {"actuator", "sensors"}
    assert list(doc["actuator"]) == list(ActuatorParams().to_table())
    assert set(doc["sensors"]) == set(SensorParams().to_table())
    assert ActuatorParams.from_table(doc["actuator"]).rest_length_mm == pytest.approx(45.0, abs=1.0)
    SensorParams.from_table(doc["sensors"])


def test_main_reads_the_real_files_and_can_hold_a_parameter(data_dir, capsys):
    files = sorted(str(p) for p in (data_dir / "tof-step-responses").glob("*.csv"))
    assert cal.main(["-q", "--no-per-log", "--fix", "tau_in_s=0.94", *files]) == 0
    doc = tomllib.loads(capsys.readouterr().out)
    assert doc["actuator"]["tau_in_s"] == 0.94
    assert 32 <= doc["actuator"]["stroke_mm"] <= 41


def test_main_fails_cleanly_on_bad_arguments(tmp_path, capsys):
    assert cal.main([str(tmp_path / "missing.csv")]) == 2
    assert "no such file" in capsys.readouterr().err
    assert cal.main(["--fix", "stroke=3", str(tmp_path / "missing.csv")]) == 2
    assert "unknown [actuator] key" in capsys.readouterr().err


def test_the_subcommand_registers_itself_with_the_softtwin_parser():
    parser = argparse.ArgumentParser(prog="softtwin")
    cal.register(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["calibrate", "--format", "peter", "a.csv", "b.csv"])
    assert args.files == ["a.csv", "b.csv"] and args.format == "peter" and callable(args.func)


def test_without_a_responsive_log_only_the_sensors_are_fitted(data_dir):
    logs = [cal.prepare_peter_log(x) for x in load_step_responses(data_dir) if x.name.startswith("2024-10-3_11-52-51")]
    c = cal.calibrate(logs)
    assert c.actuator is None
    text = cal.format_toml(c)
    assert "[actuator]" not in text.replace("# [actuator]", "") and "[sensors]" in text
    tomllib.loads(text)
