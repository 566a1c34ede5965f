import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from softtwin.model import kinematics as kin
from softtwin.model.robot import load_robot, parse_robot

ROBOTS = Path(__file__).resolve().parents[1] / "robots"

PAPER_MODULE = """
name = "paper"
[[modules]]
actuators = 3
radius_mm = 30.0
platform_height_mm = 5.0
length_min_mm = 30.0
length_max_mm = 70.0
imu_frame = "parent"
[[modules]]
actuators = 3
radius_mm = 30.0
platform_height_mm = 5.0
length_min_mm = 30.0
length_max_mm = 70.0
imu_frame = "parent"
"""


@pytest.fixture(scope="module")
def geo():
    return kin.Geometry.of(load_robot(ROBOTS / "peter.toml"))


angles = st.floats(-0.6, 0.6, allow_nan=False)


@settings(max_examples=60, deadline=None)
@given(roll=angles, pitch=angles, kx=angles, ky=angles)
def test_rotations_stay_orthonormal(roll, pitch, kx, ky):
    for R in (kin.rot_x(roll) @ kin.rot_y(pitch), kin.bend_rotation(kx, ky)):
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0)


@settings(max_examples=60, deadline=None)
@given(roll=angles, pitch=angles)
def test_roll_pitch_round_trip_through_the_normal(roll, pitch):
    n = kin.normal_from_roll_pitch(roll, pitch)
    assert np.allclose(n, (kin.rot_x(roll) @ kin.rot_y(pitch))[:, 2])  # n = Rx Ry e_z
    r2, p2 = kin.roll_pitch_from_normal(n)
    assert r2 == pytest.approx(roll, abs=1e-12) and p2 == pytest.approx(pitch, abs=1e-12)


def test_rigid_model_matches_the_papers_equations_by_hand():
    """One module, L = r = 30 mm, h = 50 mm, roll 0.1 rad, pitch -0.05 rad (parent IMU)."""
    geo = kin.Geometry.of(parse_robot(PAPER_MODULE))
    L, h, phi, theta = 0.030, 0.050, 0.1, -0.05
    c, s = math.cos, math.sin
    # Rx(phi) Ry(theta), written out
    R = [
        [c(theta), 0.0, s(theta)],
        [s(phi) * s(theta), c(phi), -s(phi) * c(theta)],
        [-c(phi) * s(theta), s(phi), c(phi) * c(theta)],
    ]
    bases = [[L, 0, 0], [-L / 2, math.sqrt(3) * L / 2, 0], [-L / 2, -math.sqrt(3) * L / 2, 0]]  # a0, b0, c0
    expect = []
    for p in bases:
        top = [sum(R[r][k] * p[k] for k in range(3)) + (h if r == 2 else 0.0) for r in range(3)]  # R p + [0,0,h]
        expect.append(math.dist(top, p))
    pose = kin.rigid_from_sensors(geo, [h, h], [phi, 0.0], [theta, 0.0])
    assert np.allclose(pose.lengths[:3], expect, atol=1e-12)
    assert np.allclose(pose.p_upper[0], [0, 0, h])
    n = [R[0][2], R[1][2], R[2][2]]
    base2 = [0 + 0.005 * n[0], 0 + 0.005 * n[1], h + 0.005 * n[2]]  # x_base = x_1 + d n
    assert np.allclose(pose.p_lower[1], base2)
    # module 2 with zero angles stays parallel to module 1: 0R_2 = 0R_1 1R_2
    assert np.allclose(pose.R_upper[1], R)
    assert np.allclose(pose.p_upper[1], np.array(base2) + h * np.array(n))


def test_rigid_model_with_a_world_imu_uses_the_imu_angles_as_world_orientation(geo):
    pose = kin.rigid_from_sensors(geo, [0.05, 0.05], [0.1, 0.1], [0.0, 0.0])
    # both platforms read the same world roll: module 2 is not bent relative to module 1
    assert np.allclose(pose.R_upper[0], pose.R_upper[1])
    assert np.allclose(pose.lengths[3:], 0.05)


def test_cc_lengths_have_the_closed_form_of_a_circular_arc(geo):
    s, kx, ky = 0.05, 0.2, -0.1
    l = geo.lengths_from_arc(s, kx, ky, 0)
    theta, phi = math.hypot(kx, ky), math.atan2(ky, kx)
    for j in range(3):
        a = 2 * math.pi * j / 3
        # arc of radius s/theta offset by r cos(a - phi) towards the centre of curvature
        assert l[j] == pytest.approx(theta * (s / theta - 0.030 * math.cos(a - phi)))
    assert np.allclose(geo.arc_from_lengths(l, 0), (s, kx, ky))


def test_cc_platform_moves_sideways_by_the_arc_sagitta(geo):
    s, theta = 0.05, 0.3
    p = kin.arc_position(s, theta, 0.0)
    assert p[0] == pytest.approx(s * (1 - math.cos(theta)) / theta)
    assert p[2] == pytest.approx(s * math.sin(theta) / theta)
    assert np.allclose(kin.arc_position(s, 0.0, 0.0), [0, 0, s])


def test_vc_with_zero_skew_is_cc_and_with_skew_keeps_the_end_orientation(geo):
    rng = np.random.default_rng(1)
    lo, hi = geo.flat_limits()
    L = rng.uniform(lo, hi, (20, 6))
    cc, vc0, vc = kin.fk_lengths(geo, L), kin.fk_lengths(geo, L, 1e-12), kin.fk_lengths(geo, L, 0.4)
    assert np.allclose(cc.p_tip, vc0.p_tip, atol=1e-9)
    assert np.allclose(cc.R_upper[:, 0], vc.R_upper[:, 0])
    assert not np.allclose(cc.p_tip, vc.p_tip, atol=1e-5)


@settings(max_examples=40, deadline=None)
@given(st.lists(st.floats(0.0, 1.0), min_size=6, max_size=6))
def test_cc_observer_inverts_the_ideal_sensors_of_a_cc_robot(u):
    geo = kin.Geometry.of(load_robot(ROBOTS / "peter.toml"))
    lo, hi = geo.flat_limits()
    L = lo + np.array(u) * (hi - lo)
    truth = kin.fk_lengths(geo, L)
    tof, roll, pitch = kin.sensor_readings(geo, truth)
    est = kin.cc_from_sensors(geo, tof - geo.tof_offset, roll, pitch)
    assert np.allclose(est.p_upper, truth.p_upper, atol=1e-9)
    assert np.allclose(est.lengths, L, atol=1e-9)


def test_sensor_readings_of_a_parent_frame_imu_are_relative_to_the_lower_platform():
    robot = load_robot(ROBOTS / "square-4.toml")
    geo = kin.Geometry.of(robot)
    lo, hi = geo.flat_limits()
    L = np.concatenate([[lo[0], hi[0], hi[0], lo[0]], np.full(4, lo[4])])  # bend module 1 only
    pose = kin.fk_lengths(geo, L)
    tof, roll, pitch = kin.sensor_readings(geo, pose)
    assert abs(roll[0]) + abs(pitch[0]) > 0.1
    assert roll[1] == pytest.approx(0, abs=1e-12) and pitch[1] == pytest.approx(0, abs=1e-12)
    assert tof[1] == pytest.approx(lo[4] + 0.002)  # straight module: distance = length, + offset


@settings(max_examples=40, deadline=None)
@given(st.lists(st.floats(0.05, 0.95), min_size=6, max_size=6), st.integers(0, 2))
def test_fk_ik_fk_round_trips_inside_the_workspace(u, platform):
    geo = kin.Geometry.of(load_robot(ROBOTS / "peter.toml"))
    lo, hi = geo.flat_limits()
    L = lo + np.array(u) * (hi - lo)
    target = kin.fk_lengths(geo, L).platform(platform)
    res = kin.inverse_kinematics(geo, target, platform)
    assert res.success, res.reason
    assert np.linalg.norm(kin.fk_lengths(geo, res.lengths).platform(platform) - target) < 1e-4


@settings(max_examples=60, deadline=None)
@given(st.tuples(st.floats(-0.2, 0.2), st.floats(-0.2, 0.2), st.floats(-0.1, 0.3)), st.integers(0, 2))
def test_no_ik_result_is_outside_the_length_limits(target, platform):
    geo = kin.Geometry.of(load_robot(ROBOTS / "peter.toml"))
    lo, hi = geo.flat_limits()
    res = kin.inverse_kinematics(geo, target, platform)
    assert np.all(res.lengths >= lo) and np.all(res.lengths <= hi)
    assert res.success == (res.residual <= 1e-4)


def test_an_unreachable_target_gives_the_closest_reachable_lengths_and_says_so(geo):
    lo, hi = geo.flat_limits()
    res = kin.inverse_kinematics(geo, [0.0, 0.0, 0.5])  # far above the tip's reach
    assert not res.success and "unreachable" in res.reason
    assert np.allclose(res.lengths, hi)  # stretched straight up as far as allowed
    assert res.residual == pytest.approx(0.5 - kin.fk_lengths(geo, hi).p_tip[2], abs=1e-6)


def test_ik_keeps_the_modules_above_the_chosen_platform(geo):
    lo, hi = geo.flat_limits()
    initial = (lo + hi) / 2
    initial[3:] = lo[3:]
    target = kin.fk_lengths(geo, initial).platform(0) + [0.002, 0.0, 0.002]
    res = kin.inverse_kinematics(geo, target, 0, initial=initial)
    assert res.success and np.allclose(res.lengths[3:], lo[3:])


def test_ik_refuses_a_non_finite_target_or_a_wrong_platform(geo):
    with pytest.raises(ValueError, match="finite"):
        kin.inverse_kinematics(geo, [np.nan, 0, 0.1])
    with pytest.raises(ValueError, match="platform must be in 0..2"):
        kin.inverse_kinematics(geo, [0, 0, 0.1], 5)


def test_kinematics_handle_many_modules_and_time_batches():
    geo = kin.Geometry.of(load_robot(ROBOTS / "peter-9.toml"))
    lo, hi = geo.flat_limits()
    L = np.random.default_rng(2).uniform(lo, hi, (7, 4, geo.n_actuators))
    pose = kin.fk_lengths(geo, L)
    assert pose.p_upper.shape == (7, 4, 9, 3) and pose.p_tip.shape == (7, 4, 3)
    single = kin.fk_lengths(geo, L[3, 2])
    assert np.allclose(single.p_tip, pose.p_tip[3, 2])


@pytest.mark.parametrize("robot_file", ["peter.toml", "square-4.toml", "peter-5.toml"])
def test_one_sample_models_equal_the_vectorised_ones(robot_file):
    geo = kin.Geometry.of(load_robot(ROBOTS / robot_file))
    rng = np.random.default_rng(3)
    M = geo.n_modules
    for _ in range(20):
        h, roll, pitch = rng.uniform(0.045, 0.06, M), rng.uniform(-0.3, 0.3, M), rng.uniform(-0.3, 0.3, M)
        for one, many in (
            (kin.cc_from_sensors_1, kin.cc_from_sensors),
            (kin.rigid_from_sensors_1, kin.rigid_from_sensors),
        ):
            a, b = one(geo, h, roll, pitch), many(geo, h, roll, pitch)
            for field in ("p_lower", "R_lower", "p_upper", "R_upper", "p_tip", "lengths"):
                assert np.allclose(getattr(a, field), getattr(b, field), atol=1e-12), field
