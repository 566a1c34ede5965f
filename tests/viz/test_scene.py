"""The one 3D scene of the robot (softtwin.viz): its geometry, the Foxglove messages built from it."""

from __future__ import annotations

import json

import numpy as np
import pytest

from softtwin.model import kinematics as kin
from softtwin.model.robot import default_robot_path, load_robot
from softtwin.model.rotations import matrix_from_quaternion
from softtwin.viz import foxglove as fx
from softtwin.viz import scene


@pytest.fixture(scope="module")
def robot():
    return load_robot(default_robot_path())


@pytest.fixture(scope="module")
def geo(robot):
    return kin.Geometry.of(robot)


@pytest.fixture(scope="module")
def bent_pose(geo):
    return kin.fk_lengths(geo, np.array([0.058, 0.049, 0.047, 0.050, 0.056, 0.048]))


def nan_pose(pose):
    return kin.Pose(
        *(
            np.full_like(np.asarray(a, float), np.nan)
            for a in (pose.p_lower, pose.R_lower, pose.p_upper, pose.R_upper, pose.p_tip, pose.lengths)
        )
    )


def test_a_disc_at_both_ends_of_every_module_and_a_segment_per_actuator(robot, geo, bent_pose):
    g = scene.scene_geometry(geo, bent_pose)
    M = robot.n_modules
    assert g.n_discs == 2 * M
    assert np.allclose(g.positions_m[0::2], bent_pose.p_lower) and np.allclose(g.positions_m[1::2], bent_pose.p_upper)
    assert np.allclose(matrix_from_quaternion(g.quaternions[1::2]), bent_pose.R_upper, atol=1e-12)
    assert np.allclose(g.diameters_m, [2 * (m.radius + scene.DISC_MARGIN_M) for m in robot.modules for _ in (0, 1)])
    assert g.segments_m.shape == (robot.n_actuators, 2, 3)
    seg_len = np.linalg.norm(g.segments_m[:, 1] - g.segments_m[:, 0], axis=-1)
    assert np.allclose(seg_len, bent_pose.lengths, atol=2e-3)  # chords of the bent actuators
    assert np.allclose(g.tip_m, bent_pose.p_tip)


def test_nothing_is_drawn_while_the_pose_is_unknown(geo, bent_pose):
    assert scene.scene_geometry(geo, nan_pose(bent_pose)) is None
    assert fx.scene_update(geo, nan_pose(bent_pose), 0) is None


def test_actuators_are_coloured_by_their_valves():
    c = scene.actuator_colors("IV-x", 6)
    A = scene.ACTUATOR_COLORS
    assert c == [A["I"], A["V"], A["-"], A["-"], A["-"], A["-"]]
    assert scene.actuator_colors("", 2) == [A["-"]] * 2


def test_the_foxglove_scene_is_the_scene_geometry_with_the_one_style(robot, geo, bent_pose):
    g = scene.scene_geometry(geo, bent_pose)
    up = fx.scene_update(geo, bent_pose, 1_500_000_000, target_m=[0.0, 0.01, 0.1], valves="I-V---", prefix="peter/")
    json.dumps(up)  # plain JSON
    (e,) = up["entities"]
    assert e["frame_id"] == "peter/world" and e["timestamp"] == {"sec": 1, "nsec": 500_000_000}
    assert len(e["cylinders"]) == g.n_discs
    c = e["cylinders"][2]
    assert c["size"] == {
        "x": pytest.approx(g.diameters_m[2]),
        "y": pytest.approx(g.diameters_m[2]),
        "z": scene.DISC_THICKNESS_M,
    }
    assert [c["pose"]["position"][k] for k in "xyz"] == pytest.approx(list(g.positions_m[2]))
    (line,) = e["lines"]
    assert line["type"] == fx.LINE_LIST and line["thickness"] == scene.ACTUATOR_THICKNESS_M
    pts = np.array([[p[k] for k in "xyz"] for p in line["points"]]).reshape(-1, 2, 3)
    assert np.allclose(pts, g.segments_m)
    assert line["colors"][0] == line["colors"][1] == dict(zip("rgba", scene.ACTUATOR_COLORS["I"]))
    assert line["colors"][4] == dict(zip("rgba", scene.ACTUATOR_COLORS["V"]))
    (sphere,) = e["spheres"]
    assert sphere["size"]["x"] == scene.TARGET_DIAMETER_M
    assert [sphere["pose"]["position"][k] for k in "xyz"] == pytest.approx([0.0, 0.01, 0.1])
    assert fx.scene_update(geo, bent_pose, 0)["entities"][0]["spheres"] == []


def test_the_transforms_and_the_tip_pose(robot, bent_pose):
    frames = fx.frame_transforms(bent_pose, 7, prefix="p/")
    assert [f["child_frame_id"] for f in frames] == ["p/platform_1", "p/platform_2", "p/tip"]
    assert all(f["parent_frame_id"] == "p/world" for f in frames)
    for i, f in enumerate(frames[:-1]):
        q = [f["rotation"][k] for k in "xyzw"]
        assert np.allclose(matrix_from_quaternion(q), bent_pose.R_upper[i], atol=1e-12)
        assert [f["translation"][k] for k in "xyz"] == pytest.approx(list(bent_pose.p_upper[i]))
    tip = fx.tip_pose(bent_pose, 7)
    assert tip["frame_id"] == "world" and tip["timestamp"] == {"sec": 0, "nsec": 7}
    assert [tip["pose"]["position"][k] for k in "xyz"] == pytest.approx(list(bent_pose.p_tip))
    assert tip["pose"]["orientation"] == frames[-1]["rotation"]


def test_the_recording_schemas_cover_the_fields_the_builders_write(geo, bent_pose):
    def keys_ok(obj, schema):
        if isinstance(obj, dict):
            props = schema.get("properties", {})
            return all(k in props and keys_ok(v, props[k]) for k, v in obj.items())
        if isinstance(obj, list):
            return all(keys_ok(v, schema.get("items", {})) for v in obj)
        return True

    S = fx.FOXGLOVE_SCHEMAS
    up = fx.scene_update(geo, bent_pose, 0, target_m=[0, 0, 0.1])
    assert keys_ok(up, S["foxglove.SceneUpdate"])
    assert all(keys_ok(f, S["foxglove.FrameTransform"]) for f in fx.frame_transforms(bent_pose, 0))
    assert keys_ok(fx.tip_pose(bent_pose, 0), S["foxglove.PoseInFrame"])


def test_the_live_view_sends_the_same_scene_as_sdk_messages(geo, bent_pose):
    pytest.importorskip("foxglove", exc_type=ImportError, reason="foxglove-sdk is not installed")
    from softtwin.foxglove_live import _sdk

    up = fx.scene_update(geo, bent_pose, 5, target_m=[0, 0, 0.1], valves="IV")
    msg = _sdk("SceneUpdate", up)
    text = repr(msg)  # the SDK's messages have no attributes to read back, only their repr
    e = up["entities"][0]
    assert text.count("CylinderPrimitive {") == len(e["cylinders"]) and text.count("SpherePrimitive {") == 1
    assert "type: LineList" in text and text.count("Point3 {") == 12
    assert f"x: {e['cylinders'][1]['size']['x']}" in text
    assert len(msg.encode()) > 100
    tf = repr(_sdk("FrameTransform", fx.frame_transforms(bent_pose, 5)[-1]))
    assert 'child_frame_id="tip"' in tf and 'parent_frame_id="world"' in tf
