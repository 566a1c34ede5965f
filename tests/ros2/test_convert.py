"""Pose -> ROS message numbers (no ROS needed): IMU quaternions, frames, targets.

The rotations are tested in tests/model/test_rotations.py, the markers' geometry (shared with the
Foxglove scene) in tests/viz/test_scene.py.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from softtwin.model import kinematics as kin
from softtwin.model.robot import default_robot_path, load_robot
from softtwin.model.rotations import matrix_from_quaternion
from softtwin.ros2 import convert as cv
from softtwin.ros2.source import parse_server_url
from softtwin.viz.scene import scene_geometry


@pytest.fixture(scope="module")
def robot():
    return load_robot(default_robot_path())


@pytest.fixture(scope="module")
def bent_pose(robot):
    geo = kin.Geometry.of(robot)
    lengths = np.array([0.058, 0.049, 0.047, 0.050, 0.056, 0.048])
    return kin.fk_lengths(geo, lengths)


def test_imu_orientation_is_rx_roll_times_ry_pitch_with_no_yaw():
    for roll, pitch in [(0.0, 0.0), (0.1, -0.2), (-0.3, 0.25), (1.2, -0.9)]:
        q = cv.imu_orientation(roll, pitch)
        R = matrix_from_quaternion(q)
        assert np.allclose(R, kin.rot_x(roll) @ kin.rot_y(pitch), atol=1e-12)
        assert np.allclose(R[:, 2], kin.normal_from_roll_pitch(roll, pitch))


def test_imu_covariance_leaves_yaw_uninformative():
    cov = np.array(cv.imu_orientation_covariance(math.radians(0.2))).reshape(3, 3)
    assert cov[0, 0] == cov[1, 1] == pytest.approx(math.radians(0.2) ** 2)
    assert cov[2, 2] >= 1e3
    assert cv.UNKNOWN_COVARIANCE[0] == -1.0


def test_frames_cover_platforms_tip_and_tofs_with_the_pose_values(robot, bent_pose):
    names = cv.FrameNames("peter")
    frames = {child: (xyz, q) for child, xyz, q in cv.frame_transforms(bent_pose, names)}
    assert set(frames) == {"peter/platform_1", "peter/platform_2", "peter/tip", "peter/tof_1", "peter/tof_2"}
    for i in range(2):
        xyz, q = frames[f"peter/platform_{i + 1}"]
        assert np.allclose(xyz, bent_pose.p_upper[i])
        assert np.allclose(matrix_from_quaternion(q), bent_pose.R_upper[i], atol=1e-12)
    xyz, q = frames["peter/tof_2"]
    assert np.allclose(xyz, bent_pose.p_lower[1])
    # a Range measures along x: the TOF frame's x axis is the lower platform's z axis
    assert np.allclose(matrix_from_quaternion(q)[:, 0], bent_pose.R_lower[1][:, 2], atol=1e-12)


def test_frames_leave_out_what_is_not_observable_yet(robot, bent_pose):
    nan_pose = kin.Pose(
        *(
            np.full_like(np.asarray(a, float), np.nan)
            for a in (
                bent_pose.p_lower,
                bent_pose.R_lower,
                bent_pose.p_upper,
                bent_pose.R_upper,
                bent_pose.p_tip,
                bent_pose.lengths,
            )
        )
    )
    assert cv.frame_transforms(nan_pose, cv.FrameNames("peter")) == []
    assert scene_geometry(kin.Geometry.of(robot), nan_pose) is None


def test_joint_names_count_modules_from_one_and_actuators_from_zero(robot):
    assert cv.joint_names(robot) == ["m1_a0", "m1_a1", "m1_a2", "m2_a0", "m2_a1", "m2_a2"]


@pytest.mark.parametrize(
    "frame, platform",
    [
        ("peter/platform_1", 1),
        ("/peter/platform_2", 2),
        ("platform_2", 2),
        ("peter/tip", None),
        ("tip", None),
        ("", None),
    ],
)
def test_a_target_frame_names_the_platform_to_move(frame, platform):
    assert cv.parse_target_frame(frame, cv.FrameNames("peter"), 2) == platform


@pytest.mark.parametrize("frame", ["peter/platform_3", "peter/platform_0", "other/thing", "peter/world"])
def test_a_target_frame_of_no_platform_is_refused(frame):
    with pytest.raises(ValueError):
        cv.parse_target_frame(frame, cv.FrameNames("peter"), 2)


@pytest.mark.parametrize(
    "name, ns",
    [("PETER", "peter"), ("PETER 2", "peter_2"), ("/lab/Peter-9/", "lab/peter_9"), ("9 modules", "r9_modules")],
)
def test_namespaces_are_valid_ros_names(name, ns):
    assert cv.sanitize_namespace(name) == ns


def test_a_pose_rebuilt_from_a_state_message_keeps_positions_and_normals(robot, bent_pose):
    pose = cv.pose_from_state(robot, bent_pose.p_upper, bent_pose.normals, bent_pose.lengths, bent_pose.p_tip)
    assert np.allclose(pose.p_upper, bent_pose.p_upper)
    assert np.allclose(pose.normals, bent_pose.normals, atol=1e-9)
    assert np.allclose(pose.p_lower, bent_pose.p_lower, atol=1e-9)


@pytest.mark.parametrize(
    "url, token, expected",
    [
        ("http://127.0.0.1:8080/?token=abc", None, ("ws://127.0.0.1:8080/ws", "abc")),
        ("https://robot.local:8443/?token=abc", "xyz", ("wss://robot.local:8443/ws", "xyz")),
        ("ws://10.0.0.2:8080/ws", "t", ("ws://10.0.0.2:8080/ws", "t")),
        ("127.0.0.1:8080", "t", ("ws://127.0.0.1:8080/ws", "t")),
    ],
)
def test_the_server_url_printed_by_serve_is_understood(url, token, expected):
    assert parse_server_url(url, token) == expected


def test_a_server_url_without_a_token_is_refused():
    with pytest.raises(ValueError, match="token"):
        parse_server_url("http://127.0.0.1:8080/")
