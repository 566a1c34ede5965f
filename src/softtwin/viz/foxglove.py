"""Foxglove messages of the robot, built once: for recordings, the live view and the layout.

Plain data in Foxglove's schemas (the JSON layout of ``foxglove.FrameTransform``,
``foxglove.PoseInFrame``, ``foxglove.SceneUpdate``: same field names as the protobuf and the
foxglove-sdk classes), so that one builder serves

- the recordings (:mod:`softtwin.recording`: JSON messages with :data:`FOXGLOVE_SCHEMAS`),
- the live view (:mod:`softtwin.foxglove_live`: the same dicts as foxglove-sdk messages),

and both show the same scene in ``docs/foxglove-layout.json``'s 3D panel. What the scene draws,
and its sizes and colours, is :mod:`softtwin.viz.scene`'s (shared with the ROS 2 markers).

Frames: ``world`` (the robot base, Z up) -> ``platform_i`` (upper platform U_i, i from 1) and
``tip`` (oriented like the last platform), each id behind an optional ``prefix``
(``"peter/"`` -> ``peter/world``). Metres, quaternions (x, y, z, w); times as
``{"sec", "nsec"}`` from integer nanoseconds.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from softtwin.model import kinematics as kin
from softtwin.model.rotations import quaternion_from_matrix
from softtwin.viz.scene import (
    ACTUATOR_COLORS,
    ACTUATOR_THICKNESS_M,
    DISC_THICKNESS_M,
    TARGET_COLOR,
    TARGET_DIAMETER_M,
    actuator_colors,
    disc_color,
    scene_geometry,
)

__all__ = [
    "FOXGLOVE_SCHEMAS",
    "LINE_LIST",
    "foxglove_time",
    "quaternion",
    "frame_transforms",
    "tip_pose",
    "scene_update",
]

#: ``foxglove.LinePrimitive.type``: pairs of points, one segment each.
LINE_LIST = 2

# --- JSON Schemas (recordings) ----------------------------------------------------------------

_NUM = {"type": "number"}
_TIME = {
    "type": "object",
    "title": "time",
    "properties": {
        "sec": {"type": "integer", "minimum": 0},
        "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999},
    },
}
_DURATION = {
    "type": "object",
    "title": "duration",
    "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}},
}
_FVEC3 = {"title": "foxglove.Vector3", "type": "object", "properties": {"x": _NUM, "y": _NUM, "z": _NUM}}
_FPOINT3 = {"title": "foxglove.Point3", "type": "object", "properties": {"x": _NUM, "y": _NUM, "z": _NUM}}
_FQUAT = {"title": "foxglove.Quaternion", "type": "object", "properties": {"x": _NUM, "y": _NUM, "z": _NUM, "w": _NUM}}
_FPOSE = {"title": "foxglove.Pose", "type": "object", "properties": {"position": _FVEC3, "orientation": _FQUAT}}
_FCOLOR = {"title": "foxglove.Color", "type": "object", "properties": {"r": _NUM, "g": _NUM, "b": _NUM, "a": _NUM}}

#: Foxglove's schemas (the subset of fields softtwin writes, same names and layout).
FOXGLOVE_SCHEMAS: dict[str, dict] = {
    "foxglove.FrameTransform": {
        "title": "foxglove.FrameTransform",
        "description": "A transform between two reference frames in 3D space",
        "type": "object",
        "properties": {
            "timestamp": _TIME,
            "parent_frame_id": {"type": "string"},
            "child_frame_id": {"type": "string"},
            "translation": _FVEC3,
            "rotation": _FQUAT,
        },
    },
    "foxglove.PoseInFrame": {
        "title": "foxglove.PoseInFrame",
        "description": "A timestamped pose for an object or reference frame in 3D space",
        "type": "object",
        "properties": {"timestamp": _TIME, "frame_id": {"type": "string"}, "pose": _FPOSE},
    },
    "foxglove.SceneUpdate": {
        "title": "foxglove.SceneUpdate",
        "description": "An update to the entities displayed in a 3D scene",
        "type": "object",
        "properties": {
            "deletions": {
                "type": "array",
                "items": {
                    "title": "foxglove.SceneEntityDeletion",
                    "type": "object",
                    "properties": {"timestamp": _TIME, "type": {"type": "integer"}, "id": {"type": "string"}},
                },
            },
            "entities": {
                "type": "array",
                "items": {
                    "title": "foxglove.SceneEntity",
                    "type": "object",
                    "properties": {
                        "timestamp": _TIME,
                        "frame_id": {"type": "string"},
                        "id": {"type": "string"},
                        "lifetime": _DURATION,
                        "frame_locked": {"type": "boolean"},
                        "metadata": {
                            "type": "array",
                            "items": {
                                "title": "foxglove.KeyValuePair",
                                "type": "object",
                                "properties": {"key": {"type": "string"}, "value": {"type": "string"}},
                            },
                        },
                        "cylinders": {
                            "type": "array",
                            "items": {
                                "title": "foxglove.CylinderPrimitive",
                                "type": "object",
                                "properties": {
                                    "pose": _FPOSE,
                                    "size": _FVEC3,
                                    "bottom_scale": _NUM,
                                    "top_scale": _NUM,
                                    "color": _FCOLOR,
                                },
                            },
                        },
                        "spheres": {
                            "type": "array",
                            "items": {
                                "title": "foxglove.SpherePrimitive",
                                "type": "object",
                                "properties": {"pose": _FPOSE, "size": _FVEC3, "color": _FCOLOR},
                            },
                        },
                        "lines": {
                            "type": "array",
                            "items": {
                                "title": "foxglove.LinePrimitive",
                                "type": "object",
                                "properties": {
                                    "type": {
                                        "type": "integer",
                                        "description": "0 LINE_STRIP, 1 LINE_LOOP, 2 LINE_LIST",
                                    },
                                    "pose": _FPOSE,
                                    "thickness": _NUM,
                                    "scale_invariant": {"type": "boolean"},
                                    "points": {"type": "array", "items": _FPOINT3},
                                    "color": _FCOLOR,
                                    "colors": {"type": "array", "items": _FCOLOR},
                                    "indices": {"type": "array", "items": {"type": "integer", "minimum": 0}},
                                },
                            },
                        },
                    },
                },
            },
        },
    },
}


# --- builders -----------------------------------------------------------------------------------


def foxglove_time(t_ns: int) -> dict[str, int]:
    """``{"sec", "nsec"}`` of a time (negative times clamp to 0 s).

    Parameters
    ----------
    t_ns : int [ns]
        the time.
    """
    sec, nsec = divmod(int(t_ns), 1_000_000_000)
    return {"sec": max(0, sec), "nsec": nsec}


def quaternion(R) -> dict[str, float]:
    """``{"x", "y", "z", "w"}`` of one rotation matrix: a ``foxglove.Quaternion``.

    The format adapter of :func:`softtwin.model.rotations.quaternion_from_matrix` (w >= 0).

    Parameters
    ----------
    R : array_like (3, 3)
        the rotation matrix.
    """
    x, y, z, w = (float(v) for v in quaternion_from_matrix(R))
    return {"x": x, "y": y, "z": z, "w": w}


def _vec(p) -> dict[str, float]:
    return {"x": float(p[0]), "y": float(p[1]), "z": float(p[2])}


def _quat(q) -> dict[str, float]:
    return {"x": float(q[0]), "y": float(q[1]), "z": float(q[2]), "w": float(q[3])}


def _color(rgba) -> dict[str, float]:
    return {"r": float(rgba[0]), "g": float(rgba[1]), "b": float(rgba[2]), "a": float(rgba[3])}


_IDENTITY = {"position": {"x": 0.0, "y": 0.0, "z": 0.0}, "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}


def frame_transforms(pose: kin.Pose, t_ns: int, prefix: str = "") -> list[dict[str, Any]]:
    """``foxglove.FrameTransform`` s: ``world`` -> ``platform_1..M`` and ``world`` -> ``tip``.

    Parameters
    ----------
    pose : softtwin.model.kinematics.Pose
        Unbatched, finite.
    t_ns : int
        Timestamp [ns].
    prefix : str
        Prepended to every frame id.

    Returns
    -------
    list of M + 1 dicts
    """
    ts = foxglove_time(t_ns)
    P = np.asarray(pose.p_upper, float)
    q = quaternion_from_matrix(np.asarray(pose.R_upper, float))  # (M, 4)
    frames = [(f"platform_{i + 1}", P[i], q[i]) for i in range(P.shape[0])]
    frames.append(("tip", np.asarray(pose.p_tip, float), q[-1]))
    return [
        {
            "timestamp": ts,
            "parent_frame_id": f"{prefix}world",
            "child_frame_id": f"{prefix}{name}",
            "translation": _vec(p),
            "rotation": _quat(qi),
        }
        for name, p, qi in frames
    ]


def tip_pose(pose: kin.Pose, t_ns: int, prefix: str = "") -> dict[str, Any]:
    """``foxglove.PoseInFrame`` of the tip in ``world`` (oriented like the last platform).

    Parameters
    ----------
    pose : softtwin.model.kinematics.Pose
        Unbatched, finite.
    t_ns : int
        Timestamp [ns].
    prefix : str
        Prepended to the frame id.
    """
    q = quaternion_from_matrix(np.asarray(pose.R_upper, float)[-1])
    return {
        "timestamp": foxglove_time(t_ns),
        "frame_id": f"{prefix}world",
        "pose": {"position": _vec(np.asarray(pose.p_tip, float)), "orientation": _quat(q)},
    }


def scene_update(
    geo: kin.Geometry, pose: kin.Pose, t_ns: int, target_m=None, valves: str = "", prefix: str = ""
) -> dict[str, Any] | None:
    """A ``foxglove.SceneUpdate`` drawing the robot (one entity, ``robot``).

    What is drawn, its sizes and colours: :mod:`softtwin.viz.scene` (a disc at both ends of
    every module, 2 (r + 8 mm) wide and 3 mm thick; the actuators as 6 mm lines coloured by
    their valves; the target as an 8 mm sphere).

    Parameters
    ----------
    geo : softtwin.model.kinematics.Geometry
    pose : softtwin.model.kinematics.Pose
        Unbatched.
    t_ns : int
        Timestamp [ns].
    target_m : array_like (3,) [m], optional
        Drawn as a sphere.
    valves : str
        ``I`` / ``V`` / ``-`` per actuator (``STA``'s valves); empty: all drawn closed.
    prefix : str
        Prepended to the frame id.

    Returns
    -------
    dict, or None while the pose is unknown (NaN)
    """
    g = scene_geometry(geo, pose)
    if g is None:
        return None
    cylinders = [
        {
            "pose": {"position": _vec(g.positions_m[k]), "orientation": _quat(g.quaternions[k])},
            "size": {"x": float(g.diameters_m[k]), "y": float(g.diameters_m[k]), "z": DISC_THICKNESS_M},
            "bottom_scale": 1.0,
            "top_scale": 1.0,
            "color": _color(disc_color(k)),
        }
        for k in range(g.n_discs)
    ]
    points, colors = [], []
    for (a, b), rgba in zip(g.segments_m, actuator_colors(valves, g.segments_m.shape[0])):
        points += [_vec(a), _vec(b)]
        colors += [_color(rgba)] * 2
    spheres = []
    if target_m is not None:
        d = TARGET_DIAMETER_M
        spheres.append(
            {
                "pose": {
                    "position": _vec(np.asarray(target_m, float).reshape(3)),
                    "orientation": dict(_IDENTITY["orientation"]),
                },
                "size": {"x": d, "y": d, "z": d},
                "color": _color(TARGET_COLOR),
            }
        )
    entity = {
        "timestamp": foxglove_time(t_ns),
        "frame_id": f"{prefix}world",
        "id": "robot",
        "lifetime": {"sec": 0, "nsec": 0},
        "frame_locked": False,
        "cylinders": cylinders,
        "lines": [
            {
                "type": LINE_LIST,
                "pose": {k: dict(v) for k, v in _IDENTITY.items()},
                "thickness": ACTUATOR_THICKNESS_M,
                "scale_invariant": False,
                "points": points,
                "color": _color(ACTUATOR_COLORS["-"]),
                "colors": colors,
            }
        ],
        "spheres": spheres,
    }
    return {"deletions": [], "entities": [entity]}
