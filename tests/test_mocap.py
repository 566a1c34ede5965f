"""OptiTrack Motive CSV exports -> robot-frame ground truth -> the paper's table.

tests/data/optitrack-sample.csv is a Motive 3 style export (format 1.24: Type/Name/ID/Parent
rows, millimetres, quaternions, 120 Hz, 1.5 s) of a made-up PETER take: a rigid body
``peter_base`` on the base, yawed 30 deg, its pivot at (412.5, 87.3, -251.8) mm in Motive's
Y-up frame; a rigid body ``peter_tip`` whose pivot follows, in the robot frame,

    tip(t) = (12 sin(w t), 9 sin(w t + 1), 112 + 4 cos(w t)) mm,  w = 2 pi 0.6 rad/s,

with 0.05 mm noise; three markers on the tip platform; an unlabeled marker from frame 120 on.
Occlusions: ``peter_tip`` is missing at frames 40-45 (58 ms: not interpolated) and 100-101
(25 ms: interpolated), ``peter_tip:Marker1`` at frames 60-90.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from softtwin import mocap
from softtwin.mocap import MocapError

DATA = Path(__file__).resolve().parent / "data" / "optitrack-sample.csv"
W = 2 * math.pi * 0.6


def true_tip(t):
    t = np.asarray(t, float)
    return np.stack([0.012 * np.sin(W * t), 0.009 * np.sin(W * t + 1.0), 0.112 + 0.004 * np.cos(W * t)], axis=1)


@pytest.fixture(scope="module")
def take():
    return mocap.read_motive_csv(DATA)


def test_the_header_gives_version_rate_units_and_take_name(take):
    assert take.format_version == "1.24"
    assert take.meta["Take Name"] == "peter_sweep_01"
    assert take.meta["Length Units"] == "Millimeters"
    assert take.frame_rate_hz == 120.0
    assert take.t.shape == (180,) and take.frame[0] == 0 and take.t[-1] == pytest.approx(179 / 120)


def test_every_rigid_body_and_marker_is_found_with_its_columns(take):
    assert take.names("Rigid Body") == ["peter_base", "peter_tip"]
    assert take.names("Marker") == ["peter_tip:Marker1", "peter_tip:Marker2", "peter_tip:Marker3", "Unlabeled 1043"]
    tip = take.track("peter_tip")
    assert tip.position.shape == (180, 3) and tip.rotation.shape == (180, 4)
    assert tip.error is not None and np.nanmax(tip.error) < 0.5e-3  # mean marker error, in metres


def test_lengths_are_converted_to_metres(take):
    base = take.track("peter_base")
    assert np.allclose(np.nanmean(base.position, axis=0), [0.4125, 0.0873, -0.2518], atol=1e-4)


def test_occluded_cells_are_nan(take):
    tip = take.track("peter_tip")
    hidden = ~tip.visible
    assert np.flatnonzero(hidden).tolist() == [40, 41, 42, 43, 44, 45, 100, 101]
    assert np.all(np.isnan(tip.rotation[hidden]))
    m1 = take.track("peter_tip:Marker1")
    assert (~m1.visible).sum() == 31 + 6
    unl = take.track("Unlabeled 1043")
    assert not unl.visible[:120].any() and unl.visible[120:].all()


def test_y_up_maps_to_z_up_as_a_proper_rotation():
    A = mocap.axis_matrix("y-up")
    assert np.allclose(A @ [0, 1, 0], [0, 0, 1])  # Motive's up is the robot's +Z
    assert np.allclose(A @ [1, 0, 0], [1, 0, 0])
    assert np.allclose(A @ [0, 0, 1], [0, -1, 0])
    assert np.linalg.det(A) == pytest.approx(1.0)
    assert np.allclose(mocap.axis_matrix("z-up"), np.eye(3))


def test_a_left_handed_axis_mapping_is_refused():
    with pytest.raises(ValueError, match="reflection"):
        mocap.axis_matrix("x,z,y")
    with pytest.raises(ValueError):
        mocap.axis_matrix("x,x,y")


def test_the_base_body_calibration_puts_the_tip_on_its_true_robot_frame_path(take):
    cal = mocap.calibration_from_body(take, "peter_base")
    tip = take.track("peter_tip")
    p = mocap.to_robot(tip.position, "y-up", cal)
    ok = tip.visible
    err = np.linalg.norm(p[ok] - true_tip(take.t[ok]), axis=1)
    assert err.max() < 0.5e-3  # noise 0.05 mm, calibration from the averaged base pose


def test_a_rigid_transform_is_recovered_from_point_pairs():
    rng = np.random.default_rng(3)
    src = rng.normal(size=(10, 3))
    R = mocap.axis_matrix("y-up") @ np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])
    t = np.array([0.1, -0.2, 0.3])
    R_fit, t_fit = mocap.fit_rigid_transform(src, src @ R.T + t)
    assert np.allclose(R_fit, R) and np.allclose(t_fit, t)


def test_resampling_interpolates_short_occlusions_and_skips_long_ones(take):
    cal = mocap.calibration_from_body(take, "peter_base")
    p = mocap.to_robot(take.track("peter_tip").position, "y-up", cal)
    t = np.array([0.35, 100.5 / 120, 0.5, 5.0])  # inside the 58 ms gap, inside the 25 ms gap, seen, after
    r = mocap.resample(take.t, p, t, max_gap_s=0.05)
    assert np.isnan(r[0]).all() and np.isnan(r[3]).all()
    assert np.linalg.norm(r[1] - true_tip(t[1:2])[0]) < 0.3e-3
    assert np.linalg.norm(r[2] - true_tip(t[2:3])[0]) < 0.3e-3


def test_the_table_of_a_perfect_observer_is_all_but_zero(take):
    cal = mocap.calibration_from_body(take, "peter_base")
    p = mocap.to_robot(take.track("peter_tip").position, "y-up", cal)
    t_obs = np.arange(0.0, 1.49, 0.02)
    cmp = mocap.compare(t_obs, true_tip(t_obs), take.t, p, period_s=0.1)
    assert cmp.t.size >= 12
    assert cmp.table["3D"]["max"] < 0.3  # mm
    text = mocap.format_comparison(cmp, 0.115)
    assert "Global" in text and "MAE" in text


def test_the_table_shows_an_observer_offset_on_its_axis(take):
    cal = mocap.calibration_from_body(take, "peter_base")
    p = mocap.to_robot(take.track("peter_tip").position, "y-up", cal)
    t_obs = np.arange(0.0, 1.49, 0.02)
    est = true_tip(t_obs) + [0.002, 0.0, -0.001]
    cmp = mocap.compare(t_obs, est, take.t, p, period_s=None)
    assert cmp.table["X"]["mae"] == pytest.approx(2.0, abs=0.1)
    assert cmp.table["Z"]["mae"] == pytest.approx(1.0, abs=0.1)
    assert cmp.table["Y"]["mae"] < 0.1
    assert cmp.skipped > 0  # the instants inside the long occlusion


def test_a_time_offset_between_log_and_take_is_estimated(take):
    cal = mocap.calibration_from_body(take, "peter_base")
    p = mocap.to_robot(take.track("peter_tip").position, "y-up", cal)
    t_obs = np.arange(0.0, 1.2, 0.01)
    est = true_tip(t_obs + 0.15)  # the take started 0.15 s before the log
    off = mocap.estimate_time_offset(t_obs, est, take.t, p, max_lag_s=0.3, step_s=0.005)
    assert off == pytest.approx(0.15, abs=0.01)


def test_the_observe_csv_and_the_command_line_give_the_table(take, tmp_path, capsys):
    t_obs = np.arange(0.0, 1.49, 0.05)
    tip = true_tip(t_obs) * 1e3
    rows = ["t_s,m1_x_mm,m1_y_mm,m1_z_mm,m2_x_mm,m2_y_mm,m2_z_mm,tip_x_mm,tip_y_mm,tip_z_mm"]
    for t, (x, y, z) in zip(t_obs, tip, strict=True):
        rows.append(f"{t:.3f},0,0,50,0,0,105,{x + 1.0:.4f},{y:.4f},{z:.4f}")
    obs = tmp_path / "observed.csv"
    obs.write_text("\n".join(rows) + "\n")
    t, tip_m, plats = mocap.read_pose_csv(obs)
    assert plats.shape == (t.size, 2, 3) and np.allclose(tip_m[:, 0], true_tip(t)[:, 0] + 1e-3, atol=1e-6)
    rc = mocap.main([str(DATA), str(obs), "--body", "peter_tip", "--base", "peter_base", "--time-offset-s", "0"])
    out = capsys.readouterr().out
    assert rc == 0
    x_row = next(line for line in out.splitlines() if line.startswith("X"))
    assert float(x_row.split()[1]) == pytest.approx(1.0, abs=0.1)  # MAE X = the 1 mm offset


VARIANT = """\
Format Version,1.23,Take Name,legacy_take,Capture Frame Rate,100.000000,Export Frame Rate,100.000000,\
Rotation Type,XYZ,Length Units,Meters,Coordinate Space,Global

Type,,,Rigid Body,Rigid Body,Rigid Body,Rigid Body,Rigid Body,Rigid Body,Marker,Marker,Marker
Name,,,tip,tip,tip,tip,tip,tip,Unlabeled 7,Unlabeled 7,Unlabeled 7
ID,,,1,1,1,1,1,1,7,7,7
,,,Rotation,Rotation,Rotation,Position,Position,Position,Position,Position,Position
Frame,Time (Seconds),TimeCode,X,Y,Z,X,Y,Z,X,Y,Z
0,0.000000,15:26:46:12.02,0,90,0,0.1,0.2,0.3,1,2,3
1,0.010000,15:26:46:12.03,,,,,,,1.5,2,3
2,0.020000,15:26:46:12.04,0,0,0,0.12,0.2,0.3,,,
"""


def test_a_1_23_export_with_timecode_metres_euler_and_first_cell_labels_is_read():
    take = mocap.parse_motive_csv(VARIANT, "variant.csv")
    assert take.format_version == "1.23" and take.frame_rate_hz == 100.0
    tip = take.track("tip")
    assert tip.kind == "Rigid Body"
    assert np.allclose(tip.position[0], [0.1, 0.2, 0.3]) and np.isnan(tip.position[1]).all()
    # 90 deg about Y as a quaternion (x, y, z, w)
    assert np.allclose(tip.rotation[0], [0, math.sin(math.pi / 4), 0, math.cos(math.pi / 4)], atol=1e-9)
    m = take.track("Unlabeled 7")
    assert np.allclose(m.position[1], [1.5, 2, 3]) and np.isnan(m.position[2]).all()


@pytest.mark.parametrize(
    "text, what",
    [
        ("t_s,x\n1,2\n", "Format Version"),
        ("Format Version,1.23,Length Units,Furlongs\n\nFrame,Time (Seconds),X\n", "Length Units"),
        (VARIANT.replace("0.020000", "0.005000"), "time does not increase"),
        (VARIANT.replace("0.12,0.2", "0.12,abc"), "not a number"),
    ],
)
def test_a_broken_export_is_refused_with_the_reason(text, what):
    with pytest.raises(MocapError, match=what):
        mocap.parse_motive_csv(text, "broken.csv")


def test_an_unknown_body_names_the_ones_there_are(take):
    with pytest.raises(MocapError, match="peter_tip"):
        take.track("nope")
