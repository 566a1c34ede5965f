"""What a 3D view draws of the robot: the geometry and its one style, for every viewer.

The Foxglove scene (:func:`softtwin.viz.foxglove.scene_update`: recordings and the live view) and
the ROS 2 markers (:meth:`softtwin.ros2.node.BridgeNode.markers`) draw the same thing, with the
sizes and colours below:

- a **disc** at both ends of every module, where its actuators attach (the base B_1, then U_1,
  B_2, U_2, ...): diameter ``2 (r_i + DISC_MARGIN_M)`` (the module's radius plus 8 mm),
  ``DISC_THICKNESS_M`` (3 mm) thick, centred on the attachment plane; the base darker;
- an **actuator** as a straight segment (the chord of the bent actuator) from its attachment
  point on B_i to the one on U_i, ``ACTUATOR_THICKNESS_M`` (6 mm) thick, coloured by its valve
  (inflating red, venting blue, closed amber);
- the **target**, when there is one, as a ``TARGET_DIAMETER_M`` (8 mm) green sphere.

The tip is not drawn: it is a frame (``tip`` in ``/tf``) and a pose (``/tip_pose``) in every
viewer. Colours are RGBA in [0, 1]; lengths in metres, in the robot's world frame (Z up).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from softtwin.model import kinematics as kin
from softtwin.model.rotations import quaternion_from_matrix

__all__ = [
    "SceneGeometry",
    "scene_geometry",
    "actuator_colors",
    "disc_color",
    "DISC_MARGIN_M",
    "DISC_THICKNESS_M",
    "ACTUATOR_THICKNESS_M",
    "TARGET_DIAMETER_M",
    "BASE_COLOR",
    "PLATFORM_COLOR",
    "ACTUATOR_COLORS",
    "TARGET_COLOR",
]

#: A disc reaches this far beyond its module's actuator circle [m].
DISC_MARGIN_M = 0.008
#: Thickness of a disc [m].
DISC_THICKNESS_M = 0.003
#: Thickness of an actuator's line [m] (in world units: it scales with the distance).
ACTUATOR_THICKNESS_M = 0.006
#: Diameter of the target's sphere [m].
TARGET_DIAMETER_M = 0.008

#: RGBA of the base disc (module 1's lower platform).
BASE_COLOR = (0.55, 0.57, 0.6, 0.9)
#: RGBA of every other disc.
PLATFORM_COLOR = (0.85, 0.85, 0.88, 0.9)
#: RGBA of an actuator by its valve character in ``STA``'s valves string: ``I`` inflating,
#: ``V`` venting, ``-`` closed (also for anything else, or no valve known).
ACTUATOR_COLORS = {"I": (0.9, 0.35, 0.2, 1.0), "V": (0.2, 0.5, 0.95, 1.0), "-": (0.95, 0.75, 0.2, 1.0)}
#: RGBA of the target's sphere.
TARGET_COLOR = (0.1, 0.8, 0.2, 0.8)


@dataclass(frozen=True)
class SceneGeometry:
    """The robot as a viewer draws it, in the world frame.

    Attributes
    ----------
    positions_m : ndarray (2M, 3) [m]
        Disc centres: B_1, U_1, B_2, U_2, ..., U_M (the lower and upper platform of each module).
    quaternions : ndarray (2M, 4)
        Disc orientations (x, y, z, w): the platforms' frames (the disc's axis is their z).
    diameters_m : ndarray (2M,) [m]
        ``2 (r_i + DISC_MARGIN_M)`` of the disc's module.
    segments_m : ndarray (N, 2, 3) [m]
        Actuator k (modules in order, actuators in order) from its attachment point on its
        module's lower platform to the one on the upper platform.
    tip_m : ndarray (3,) [m]
    """

    positions_m: np.ndarray
    quaternions: np.ndarray
    diameters_m: np.ndarray
    segments_m: np.ndarray
    tip_m: np.ndarray

    @property
    def n_discs(self) -> int:
        return int(self.positions_m.shape[0])


def scene_geometry(geo: kin.Geometry, pose: kin.Pose) -> SceneGeometry | None:
    """The discs and actuator segments of a pose; None while the pose is unknown (NaN).

    Parameters
    ----------
    geo : softtwin.model.kinematics.Geometry
        The robot (radii, actuator angles).
    pose : softtwin.model.kinematics.Pose
        Unbatched: ``p_lower``, ``p_upper`` (M, 3) [m], ``R_lower``, ``R_upper`` (M, 3, 3).

    Returns
    -------
    SceneGeometry or None
    """
    p_up = np.asarray(pose.p_upper, float)
    p_lo = np.asarray(pose.p_lower, float)
    R_up = np.asarray(pose.R_upper, float)
    R_lo = np.asarray(pose.R_lower, float)
    if not (
        np.all(np.isfinite(p_up))
        and np.all(np.isfinite(p_lo))
        and np.all(np.isfinite(R_up))
        and np.all(np.isfinite(R_lo))
    ):
        return None
    M = geo.n_modules
    positions = np.stack([p_lo, p_up], axis=1).reshape(2 * M, 3)  # B_1, U_1, B_2, U_2, ...
    rotations = np.stack([R_lo, R_up], axis=1).reshape(2 * M, 3, 3)
    radii = np.repeat(np.asarray(geo.radius, float)[:M], 2)
    segments = []
    for i in range(M):
        anchors = geo.anchors(i)  # (n_i, 3) in the platform frames
        segments.append(np.stack([p_lo[i] + anchors @ R_lo[i].T, p_up[i] + anchors @ R_up[i].T], axis=1))
    return SceneGeometry(
        positions_m=positions,
        quaternions=quaternion_from_matrix(rotations),
        diameters_m=2.0 * (radii + DISC_MARGIN_M),
        segments_m=np.concatenate(segments, axis=0),
        tip_m=np.asarray(pose.p_tip, float).reshape(3),
    )


def disc_color(k: int) -> tuple[float, float, float, float]:
    """RGBA of a disc of :class:`SceneGeometry`.

    Parameters
    ----------
    k : int
        disc index (0: the base).
    """
    return BASE_COLOR if k == 0 else PLATFORM_COLOR


def actuator_colors(valves: str, n: int) -> list[tuple[float, float, float, float]]:
    """RGBA of each of ``n`` actuators from a valves string (one character per actuator).

    Parameters
    ----------
    valves : str
        ``STA``'s valve states, ``I`` / ``V`` / ``-`` per actuator in order; shorter (or empty:
        unknown) leaves the rest closed.
    n : int
    """
    closed = ACTUATOR_COLORS["-"]
    return [ACTUATOR_COLORS.get(valves[j], closed) if j < len(valves) else closed for j in range(n)]
