"""The parsers of the real PETER files read every artefact the files really have, and never crash."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from softtwin import peterdata as pd


@pytest.fixture(scope="module")
def data_dir():
    return pd.require_peter_data_dir()  # the repository's data/peter: never skipped


@pytest.fixture(scope="module")
def logs(data_dir):
    return {log.name[:18]: log for log in pd.load_step_responses(data_dir)}


# --- the real step-response files ------------------------------------------------------


def test_all_six_step_response_files_parse_into_si_arrays(logs):
    assert len(logs) == 6
    for log in logs.values():
        assert log.t_s.shape == log.tof_m.shape == log.stale.shape
        assert np.all(np.diff(log.t_s) >= 0)
        z_mm = log.tof_m * 1000
        assert np.allclose(z_mm, np.round(z_mm))  # whole millimetres, stored in metres
        assert 0.04 < np.median(log.tof_m) < 0.12


def test_board_reset_banners_are_recorded_and_never_read_as_readings(logs):
    assert logs["2024-10-3_12-37-20"].reset_t_s.size == 16
    assert logs["2024-10-3_12-58-57"].reset_t_s.size == 10
    for log in logs.values():
        assert not any("VL53L0X" in i.text for i in log.issues)


def test_the_file_with_a_byte_order_mark_keeps_its_first_line(logs):
    log = logs["2024-10-3_12-58-57"]
    assert log.reset_t_s[0] == pytest.approx(1.971945763)
    assert log.tof_m[0] == pytest.approx(0.082)


def test_the_opening_burst_of_stale_lines_is_flagged_not_dropped(logs):
    stale = {k: int(v.stale.sum()) for k, v in logs.items()}
    assert stale == {
        "2024-10-3_11-52-51": 54,
        "2024-10-3_12-37-20": 0,
        "2024-10-3_12-4-13_": 61,
        "2024-10-3_12-40-28": 36,
        "2024-10-3_12-5-7_l": 0,
        "2024-10-3_12-58-57": 0,
    }
    burst = logs["2024-10-3_12-4-13_"]
    assert np.all(burst.t_s[burst.stale] < burst.reset_t_s[0])
    assert np.ptp(burst.t_s[burst.stale]) < 0.1  # read out of a buffer within ms


def test_the_truncated_first_line_9_is_reported_with_its_line_number(logs):
    log = logs["2024-10-3_11-52-51"]
    cut = [i for i in log.issues if "truncated" in i.reason]
    assert len(cut) == 1 and cut[0].line == 1 and cut[0].text.endswith(";9")
    assert log.stale[0]


def test_the_command_timeline_is_reconstructed_from_the_since_columns(logs):
    log = logs["2024-10-3_12-37-20"]
    assert log.inflate_start_s == pytest.approx([14.4057, 23.0883, 32.4858], abs=2e-3)
    assert log.inflate_duration_s == pytest.approx([1.0, 1.0, 1.0])
    assert log.vent_start_s == pytest.approx([19.1059, 27.6491, 35.3383], abs=2e-3)
    assert log.vent_duration_s == pytest.approx([3.5, 3.5, 3.5])  # 3.5 x 1000 ms
    cmds = logs["2024-10-3_12-58-57"].commands()
    assert len(cmds) == 29
    assert sorted({d for _, v, d in cmds if v == 1}) == [0.5, 1.0, 2.0]


def test_a_cumulative_column_going_negative_means_vents_at_rest(logs):
    log = logs["2024-10-3_11-52-51"]
    assert log.inflate_start_s.size == 0
    assert log.vent_duration_s == pytest.approx([1.75] * 4)
    assert log.cumulative_inflation_s[-1] == pytest.approx(-2.0)


def test_the_readme_sampling_rate_is_re_derived(logs):
    dt = np.concatenate([np.diff(v.t_s[v.live]) for v in logs.values()])
    dt = dt[(dt > 0.1) & (dt < 0.2)]
    assert 1 / np.median(dt) == pytest.approx(6.99, abs=0.02)
    assert np.median(dt) == pytest.approx(0.143, abs=0.001)


def test_the_readme_rest_noise_of_about_3_percent_is_re_derived(logs):
    rel = []
    for log in logs.values():
        t, z = log.t_s[log.live], log.tof_m[log.live]
        first = min((c[0] for c in log.commands()), default=np.inf)
        rest = z[t < first - 0.2]
        if rest.size > 20:
            rel.append(rest.std(ddof=1) / rest.mean())
    assert 0.024 < np.mean(rel) < 0.032
    for log in logs.values():  # no sentinels in these files
        assert not np.isin(np.round(log.tof_m * 1000), pd.TOF_SENTINELS_MM).any()


# --- tof-stream and camera ---------------------------------------------------------------


def test_the_tof_stream_has_5429_readings_and_trailing_means_of_5_and_9(data_dir):
    raw = pd.load_tof_stream(data_dir / "tof-stream" / "2024-09-24-data.csv")
    filt = pd.load_tof_stream(data_dir / "tof-stream" / "2024-09-24-data-filters.csv")
    assert raw.tof_m.size == filt.tof_m.size == 5429
    assert np.array_equal(raw.tof_m, filt.tof_m)
    i = np.flatnonzero(np.isfinite(filt.mean5_m))
    assert np.allclose([raw.tof_m[j - 4 : j + 1].mean() for j in i], filt.mean5_m[i])
    i = np.flatnonzero(np.isfinite(filt.mean9_m))  # "Each10" is a mean of 9
    assert np.allclose([raw.tof_m[j - 8 : j + 1].mean() for j in i], filt.mean9_m[i], atol=1e-9)


def test_the_stream_inputs_separate_pulses_from_notes(data_dir):
    inputs = pd.load_stream_inputs(data_dir / "tof-stream" / "2024-09-24-inputs.txt")
    assert len(inputs) == 47
    assert inputs[0].pulses_ms == (1000,)
    assert inputs[4].pulses_ms == (500, 500)
    assert [i.text for i in inputs if i.is_note] == ["Empuje manual", "Cae el contrapeso"]


def test_camera_pixel_series_mark_lost_tracking_as_nan(data_dir):
    cam = pd.load_camera_heights(data_dir / "camera-heights" / "TwoSteps_heights.csv")
    assert cam.unit == "px" and cam.heights.shape == (2769, 1)
    assert cam.lost.sum() == 581
    assert cam.t_s[30] == pytest.approx(1.0)  # 30 fps


def test_the_camera_table_reports_its_two_stray_cells(data_dir):
    cam = pd.load_camera_heights(data_dir / "camera-heights" / "time_length_heights_filtered.csv")
    assert cam.unit == "m" and cam.heights.shape == (150, 10)
    assert [i.line for i in cam.issues] == [21, 22]
    assert cam.inflation_s[59] == pytest.approx(2.0)
    assert np.isnan(cam.inflation_s[60])  # holding rows have no time
    assert 0.040 <= cam.heights[0, 0] <= 0.047  # actuators start at 40-46 mm


# --- bad input: reported with line numbers, never a crash ---------------------------------


def test_bad_lines_are_skipped_and_reported_with_their_line_numbers(tmp_path):
    p = tmp_path / "bad_length-time.csv"
    p.write_bytes(
        b"1.0;1.0;1.0;0;VL53L0X test\r\n"
        b"2.0;2.0;2.0;0;80\r\n"
        b"\r\n"
        b"2.1;2.1;2.1;0\r\n"  # 4 fields
        b"2.2;2.2;2.2;0;abc\r\n"
        b"2.3;2.3;2.3;0;8190\r\n"  # out-of-range sentinel
        b"2.4;2.4;2.4;0;nan\r\n"
        b"1.5;1.5;1.5;0;81\r\n"  # time goes backwards
        b"\xff\xfe;2.6;2.6;0;81\r\n"  # undecodable bytes
        b"2.7;0.1;2.7;500;95\r\n"  # an inflate command of 500 ms
        b"2.8;0.2;2.8;500;96\r\n"
    )
    log = pd.load_step_response(p)
    assert log.t_s.tolist() == [2.0, 2.7, 2.8]
    assert [i.line for i in log.issues] == [4, 5, 6, 7, 8, 9]
    assert log.inflate_start_s == pytest.approx([2.6])
    assert log.inflate_duration_s == pytest.approx([0.5])


def test_an_empty_file_gives_an_empty_log(tmp_path):
    p = tmp_path / "empty.csv"
    p.write_text("")
    log = pd.load_step_response(p)
    assert log.t_s.size == 0 and log.n_commands == 0


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.binary(max_size=600))
def test_no_byte_soup_crashes_any_parser(tmp_path, blob):
    p = tmp_path / "soup.csv"
    p.write_bytes(blob)
    pd.load_step_response(p)
    pd.load_tof_stream(p)
    pd.load_stream_inputs(p)
    pd.load_camera_heights(p)


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    st.lists(
        st.tuples(
            st.floats(0, 100), st.floats(0, 100), st.sampled_from(["", "x", "0", "500", "-500"]), st.integers(0, 9000)
        ),
        max_size=40,
    )
)
def test_plausible_but_scrambled_rows_never_crash_the_step_parser(tmp_path, rows):
    p = tmp_path / "rows.csv"
    p.write_text("".join(f"{t};{s};{t};{c};{z}\n" for t, s, c, z in rows))
    log = pd.load_step_response(p)
    assert log.t_s.size <= len(rows)
    assert all(1 <= i.line <= max(len(rows), 1) for i in log.issues)
    assert np.all(log.inflate_duration_s > 0) and np.all(log.vent_duration_s > 0)


def test_the_data_folder_can_be_moved_with_an_environment_variable(tmp_path, monkeypatch):
    (tmp_path / "tof-step-responses").mkdir()
    monkeypatch.setenv("SOFTTWIN_PETER_DATA", str(tmp_path))
    assert pd.peter_data_dir() == tmp_path
    assert pd.step_response_files() == []
    monkeypatch.setenv("SOFTTWIN_PETER_DATA", str(tmp_path / "absent"))
    assert pd.peter_data_dir() is None
    with pytest.raises(FileNotFoundError, match=r"absent \(from \$SOFTTWIN_PETER_DATA\).*set SOFTTWIN_PETER_DATA"):
        pd.require_peter_data_dir()
    with pytest.raises(FileNotFoundError, match="SOFTTWIN_PETER_DATA"):
        pd.load_step_responses()


def test_by_default_the_data_are_the_repositorys_own(monkeypatch):
    from pathlib import Path

    monkeypatch.delenv("SOFTTWIN_PETER_DATA", raising=False)
    repo = Path(__file__).resolve().parents[1]
    assert pd.DEFAULT_DATA_DIR == repo / "data" / "peter"
    assert pd.peter_data_dir() == pd.require_peter_data_dir() == repo / "data" / "peter"
    assert len(pd.step_response_files()) == 6


def test_an_installed_package_without_the_data_says_where_it_looked(tmp_path, monkeypatch):
    monkeypatch.delenv("SOFTTWIN_PETER_DATA", raising=False)
    monkeypatch.setattr(pd, "DEFAULT_DATA_DIR", tmp_path / "site-packages" / "data" / "peter")
    assert pd.peter_data_dir() is None
    with pytest.raises(FileNotFoundError) as err:
        pd.require_peter_data_dir()
    msg = str(err.value)
    assert str(tmp_path / "site-packages" / "data" / "peter") in msg
    assert "export SOFTTWIN_PETER_DATA=" in msg
