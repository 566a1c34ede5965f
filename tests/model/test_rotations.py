"""Rotation matrices <-> quaternions (softtwin.model.rotations): Shepperd's method, w >= 0."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from softtwin.model.kinematics import rot_x, rot_y, rot_z
from softtwin.model.rotations import matrix_from_quaternion, quaternion_from_matrix


def random_rotations(n, seed=0):
    rng = np.random.default_rng(seed)
    q = rng.normal(size=(n, 4))
    return matrix_from_quaternion(q)


def canonical(q):
    """q with w >= 0 (the sign convention)."""
    q = np.asarray(q, float)
    return np.where(q[..., 3:] < 0, -q, q)


def test_quaternions_round_trip_through_rotation_matrices():
    R = random_rotations(200)
    q = quaternion_from_matrix(R)
    assert np.allclose(np.linalg.norm(q, axis=-1), 1.0)
    assert np.all(q[:, 3] >= 0)
    assert np.allclose(matrix_from_quaternion(q), R, atol=1e-12)


def test_matrices_round_trip_through_quaternions():
    q = canonical(np.random.default_rng(1).normal(size=(500, 4)))
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    assert np.allclose(quaternion_from_matrix(matrix_from_quaternion(q)), q, atol=1e-12)


def test_quaternions_of_half_turns_are_exact():
    for axis in range(3):
        R = np.diag([-1.0, -1.0, -1.0])
        R[axis, axis] = 1.0
        q = quaternion_from_matrix(R)
        expected = np.zeros(4)
        expected[axis] = 1.0
        assert np.allclose(q, expected)


@pytest.mark.parametrize("pivot", [0, 1, 2, 3], ids=["x", "y", "z", "w"])
def test_each_of_the_four_branches_of_shepperds_method(pivot):
    # quaternions whose component ``pivot`` is the largest: the branch that divides by it
    rng = np.random.default_rng(10 + pivot)
    q = rng.uniform(-0.3, 0.3, size=(100, 4))
    q[:, pivot] = rng.choice([-1.0, 1.0], size=100) * rng.uniform(0.6, 1.0, size=100)
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    R = matrix_from_quaternion(q)
    diag = np.stack(
        [
            1 + R[:, 0, 0] - R[:, 1, 1] - R[:, 2, 2],
            1 - R[:, 0, 0] + R[:, 1, 1] - R[:, 2, 2],
            1 - R[:, 0, 0] - R[:, 1, 1] + R[:, 2, 2],
            1 + R[:, 0, 0] + R[:, 1, 1] + R[:, 2, 2],
        ],
        -1,
    )
    assert np.all(np.argmax(diag, axis=-1) == pivot)  # this branch is the one taken
    got = quaternion_from_matrix(R)
    assert np.allclose(got, canonical(q), atol=1e-12)
    assert np.all(got[:, 3] >= 0)


def test_near_half_turns_stay_accurate():
    # the trace formula alone divides by w ~ 0 here; Shepperd's pivot does not
    for axis, rot in enumerate((rot_x, rot_y, rot_z)):
        for angle in (math.pi - 1e-9, math.pi, -math.pi + 1e-7):
            R = rot(angle)
            q = quaternion_from_matrix(R)
            assert np.allclose(matrix_from_quaternion(q), R, atol=1e-12)
            assert abs(q[axis]) == pytest.approx(1.0, abs=1e-12) and q[3] >= 0


def test_quarter_turns_and_the_identity():
    assert np.allclose(quaternion_from_matrix(np.eye(3)), [0, 0, 0, 1])
    s = math.sqrt(0.5)
    assert np.allclose(quaternion_from_matrix(rot_z(math.pi / 2)), [0, 0, s, s])
    assert np.allclose(quaternion_from_matrix(rot_x(-math.pi / 2)), [-s, 0, 0, s])


def test_agrees_with_scipy():
    rot = Rotation.random(1000, random_state=1234)
    R = rot.as_matrix()
    assert np.allclose(quaternion_from_matrix(R), canonical(rot.as_quat()), atol=1e-12)
    q = np.random.default_rng(5).normal(size=(1000, 4))
    assert np.allclose(matrix_from_quaternion(q), Rotation.from_quat(q).as_matrix(), atol=1e-12)


def test_batches_of_any_shape():
    R = random_rotations(24, seed=3).reshape(2, 3, 4, 3, 3)
    q = quaternion_from_matrix(R)
    assert q.shape == (2, 3, 4, 4)
    assert np.allclose(q[1, 2, 3], quaternion_from_matrix(R[1, 2, 3]))
    assert matrix_from_quaternion(q).shape == (2, 3, 4, 3, 3)
    assert quaternion_from_matrix(np.zeros((0, 3, 3))).shape == (0, 4)
    with pytest.raises(ValueError):
        quaternion_from_matrix(np.eye(4))
    with pytest.raises(ValueError):
        matrix_from_quaternion([0, 0, 1])


def test_a_slightly_non_orthogonal_matrix_gives_a_unit_quaternion():
    R = rot_y(0.3) + 1e-6 * np.random.default_rng(2).normal(size=(3, 3))
    q = quaternion_from_matrix(R)
    assert np.linalg.norm(q) == pytest.approx(1.0, abs=1e-15)
    assert np.allclose(q, quaternion_from_matrix(rot_y(0.3)), atol=1e-5)


def test_nan_in_gives_nan_out_without_warnings():
    R = np.stack([np.eye(3), np.full((3, 3), np.nan)])
    R[0, 0, 1] = 0.0
    with np.errstate(all="raise"):
        q = quaternion_from_matrix(R)
        assert np.allclose(q[0], [0, 0, 0, 1]) and np.all(np.isnan(q[1]))
        assert np.all(np.isnan(matrix_from_quaternion([0.0, 0.0, 0.0, 0.0])))


def test_the_foxglove_dict_adapter_is_the_same_quaternion():
    from softtwin.viz.foxglove import quaternion
    from softtwin.viz.foxglove import quaternion as as_dict

    R = random_rotations(5, seed=9)
    for Ri, qi in zip(R, quaternion_from_matrix(R)):
        d = quaternion(Ri)
        assert [d["x"], d["y"], d["z"], d["w"]] == pytest.approx(list(qi), abs=1e-15)
        assert as_dict(Ri) == d
