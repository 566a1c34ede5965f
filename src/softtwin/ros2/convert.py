"""Robot state -> the numbers of the ROS 2 messages, without ROS (testable anywhere).

Conventions (REP-103, REP-105 style, docs/design.md):

- metres, radians, seconds; right-handed; Z up; the robot's world frame = its base frame;
- frame ids are ``<ns>/world``, ``<ns>/platform_<i>`` (upper platform U_i of module i, 1-based),
  ``<ns>/tip`` and ``<ns>/tof_<i>`` (TOF i: at the origin of the lower platform B_i, its **x**
  axis along B_i's z axis, since a ``sensor_msgs/Range`` measures along the frame's x axis);
  every frame is a child of ``<ns>/world`` (a flat tree, published on ``/tf``);
- quaternions are (x, y, z, w), as in ``geometry_msgs/Quaternion``, w >= 0
  (:mod:`softtwin.model.rotations`);
- joint names are ``m<i>_a<j>`` (module i 1-based, actuator j 0-based, as on the wire), joint
  positions are actuator lengths [m].

Every function here takes numpy arrays and plain numbers and returns them; :mod:`.node`
fills the ROS messages from them. What the markers draw (and their sizes and colours) is
:mod:`softtwin.viz.scene`'s, shared with the Foxglove scene.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

import numpy as np

from softtwin.model import kinematics as kin
from softtwin.model.robot import Robot
from softtwin.model.rotations import quaternion_from_matrix

__all__ = [
    "FrameNames",
    "sanitize_namespace",
    "imu_orientation",
    "imu_orientation_covariance",
    "UNKNOWN_COVARIANCE",
    "tof_frame_rotation",
    "frame_transforms",
    "joint_names",
    "parse_target_frame",
    "pose_from_state",
    "R_TOF",
]

#: ``sensor_msgs/Imu``: element 0 = -1 marks a quantity the sensor does not measure (REP-145).
UNKNOWN_COVARIANCE = (-1.0,) + (0.0,) * 8

#: Orientation of a TOF frame in its lower platform frame: x (the ray) along z, Ry(-pi/2).
R_TOF = kin.rot_y(-math.pi / 2)


def sanitize_namespace(name: str) -> str:
    """A valid ROS 2 namespace token from any name: ``"PETER 2"`` -> ``"peter_2"``.

    ROS names are ``[A-Za-z_][A-Za-z0-9_]*`` per token; tokens are separated by ``/``.
    Leading and trailing slashes are dropped (frame ids must not start with ``/``).

    Parameters
    ----------
    name : str
        any name, e.g. the robot's.
    """
    tokens = []
    for tok in str(name).strip().strip("/").split("/"):
        tok = re.sub(r"[^A-Za-z0-9_]", "_", tok.strip()).lower()
        tok = re.sub(r"_+", "_", tok).strip("_")
        if not tok:
            continue
        if tok[0].isdigit():
            tok = "r" + tok
        tokens.append(tok)
    if not tokens:
        raise ValueError(f"namespace {name!r} has no usable characters")
    return "/".join(tokens)


@dataclass(frozen=True)
class FrameNames:
    """The frame ids and topic names of one robot namespace.

    Parameters
    ----------
    ns : str
        Namespace without leading slash (``"peter"``, ``"lab/peter_2"``).
    world : str, optional
        Frame id of the base frame (default ``<ns>/world``).
    """

    ns: str
    world: str = ""

    def __post_init__(self) -> None:
        if not self.world:
            object.__setattr__(self, "world", f"{self.ns}/world")

    def platform(self, i: int) -> str:
        """Frame id of the upper platform of module ``i``.

        Parameters
        ----------
        i : int
            1-based module index.
        """
        return f"{self.ns}/platform_{i}"

    @property
    def tip(self) -> str:
        return f"{self.ns}/tip"

    def tof(self, i: int) -> str:
        """Frame id of the TOF of module ``i``.

        Parameters
        ----------
        i : int
            1-based module index.
        """
        return f"{self.ns}/tof_{i}"

    def imu(self, i: int) -> str:
        """Frame id of the IMU of module ``i``: on the upper platform, so that platform's.

        Parameters
        ----------
        i : int
            1-based module index.
        """
        return self.platform(i)

    def topic(self, name: str) -> str:
        """``/<ns>/<name>`` (absolute, so a node namespace cannot double it).

        Parameters
        ----------
        name : str
            topic name within the namespace, e.g. ``"joint_states"``.
        """
        return f"/{self.ns}/{name}"


def imu_orientation(roll_rad: float, pitch_rad: float) -> np.ndarray:
    """Quaternion (x, y, z, w) of R = Rx(roll) Ry(pitch), yaw 0 (docs/design.md's IMU convention).

    R e_z = [sin p, -sin r cos p, cos r cos p] is the reported platform normal, so this is the
    orientation of the IMU (= its platform) in the IMU's reference frame (the world for a
    gravity-referenced IMU) with the unmeasured yaw set to 0. Closed form: q = q_x(roll) q_y(pitch).

    Parameters
    ----------
    roll_rad, pitch_rad : float [rad]
        the IMU's angles.
    """
    sr, cr = math.sin(roll_rad / 2), math.cos(roll_rad / 2)
    sp, cp = math.sin(pitch_rad / 2), math.cos(pitch_rad / 2)
    return np.array([sr * cp, cr * sp, sr * sp, cr * cp])


def imu_orientation_covariance(sigma_rad: float, yaw_var_rad2: float = 1e6) -> tuple[float, ...]:
    """Row-major 3x3 covariance of (roll, pitch, yaw) about the fixed axes [rad^2].

    Roll and pitch get ``sigma_rad**2``; yaw is not measured (platforms do not twist, and the
    IMUs' yaw is not used), so it gets a huge variance: the orientation carries no yaw
    information, as REP-145 asks for a quantity that is partly unknown.

    Parameters
    ----------
    sigma_rad : float [rad]
        standard deviation of roll and pitch.
    yaw_var_rad2 : float [rad^2]
        variance given to the unmeasured yaw.
    """
    v = float(sigma_rad) ** 2
    return (v, 0.0, 0.0, 0.0, v, 0.0, 0.0, 0.0, float(yaw_var_rad2))


def tof_frame_rotation(R_lower) -> np.ndarray:
    """World orientation (..., 3, 3) of TOF frames from their lower platforms' orientations.

    Parameters
    ----------
    R_lower : array_like (..., 3, 3)
        world orientation of the lower platforms.
    """
    return np.asarray(R_lower, float) @ R_TOF


def frame_transforms(pose: kin.Pose, names: FrameNames) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """(child frame id, translation (3,) [m], quaternion (4,)) of every frame, parent = world.

    Frames: ``platform_1..M`` (upper platforms), ``tip`` (oriented like the last platform),
    ``tof_1..M`` (at the lower platform centres, x along their z axes). Rows with a NaN pose
    (not yet observable) are left out.

    Parameters
    ----------
    pose : softtwin.model.kinematics.Pose
        unbatched: p_upper (M, 3) [m], ...
    names : FrameNames
        the robot namespace's frame ids.
    """
    p_up = np.asarray(pose.p_upper, float)
    R_up = np.asarray(pose.R_upper, float)
    p_lo = np.asarray(pose.p_lower, float)
    R_lo = np.asarray(pose.R_lower, float)
    M = p_up.shape[0]
    q_up = quaternion_from_matrix(R_up)
    q_tof = quaternion_from_matrix(tof_frame_rotation(R_lo))
    out = []
    for i in range(M):
        if np.all(np.isfinite(p_up[i])) and np.all(np.isfinite(q_up[i])):
            out.append((names.platform(i + 1), p_up[i], q_up[i]))
    tip = np.asarray(pose.p_tip, float)
    if np.all(np.isfinite(tip)) and np.all(np.isfinite(q_up[-1])):
        out.append((names.tip, tip, q_up[-1]))
    for i in range(M):
        if np.all(np.isfinite(p_lo[i])) and np.all(np.isfinite(q_tof[i])):
            out.append((names.tof(i + 1), p_lo[i], q_tof[i]))
    return out


def joint_names(robot: Robot) -> list[str]:
    """``m1_a0, m1_a1, ..., mM_a(n-1)``: one joint per actuator, modules in order.

    Parameters
    ----------
    robot : Robot
        the robot description.
    """
    return [f"m{i + 1}_a{j}" for i, m in enumerate(robot.modules) for j in range(m.actuators)]


def parse_target_frame(frame_id: str, names: FrameNames, n_modules: int) -> int | None:
    """Which platform a target names: its ``frame_id`` -> 1..M, or None for the tip.

    Accepted: ``<ns>/platform_<i>`` or ``platform_<i>`` (module i's upper platform),
    ``<ns>/tip``, ``tip`` or an empty frame id (the tip). The position itself is always in the
    world frame.

    Parameters
    ----------
    frame_id : str
        the target message's ``header.frame_id``.
    names : FrameNames
        the robot namespace's frame ids.
    n_modules : int
        number of modules M.

    Raises
    ------
    ValueError
        For any other frame id, or a platform outside 1..M.
    """
    f = frame_id.strip().lstrip("/")
    prefix = names.ns + "/"
    local = f[len(prefix) :] if f.startswith(prefix) else f
    if local in ("", "tip"):
        return None
    m = re.fullmatch(r"platform_(\d+)", local)
    if not m:
        raise ValueError(
            f"target frame_id {frame_id!r}: expected {names.platform(1)!r}..."
            f"{names.platform(n_modules)!r} or {names.tip!r}"
        )
    i = int(m.group(1))
    if not 1 <= i <= n_modules:
        raise ValueError(f"target frame_id {frame_id!r}: platform {i} outside 1..{n_modules}")
    return i


def pose_from_state(robot: Robot, positions_m, normals, lengths_m, tip_m) -> kin.Pose:
    """Rebuild a :class:`~softtwin.model.kinematics.Pose` from what a ``state`` message carries.

    The WebSocket state gives each upper platform's position and normal; platforms do not twist
    (docs/design.md), so U_i's orientation is the bend without twist that takes e_z to its normal,
    and B_{i+1} = U_i moved d_i along that normal.

    Parameters
    ----------
    robot : Robot
        the robot description (module count, platform heights).
    positions_m : array_like (M, 3) [m]
    normals : array_like (M, 3)
    lengths_m : array_like (N,) [m] (NaN allowed)
    tip_m : array_like (3,) [m]
    """
    P = np.asarray(positions_m, float).reshape(-1, 3)
    Nn = np.asarray(normals, float).reshape(-1, 3)
    M = robot.n_modules
    if P.shape[0] != M or Nn.shape[0] != M:
        raise ValueError(f"state has {P.shape[0]} platforms, the robot {M} modules")
    norms = np.linalg.norm(Nn, axis=1, keepdims=True)
    Nn = Nn / np.where(norms > 0, norms, 1.0)
    R_up = np.empty((M, 3, 3))
    for i in range(M):
        kx, ky = kin.curvature_from_normal(Nn[i])
        R_up[i] = kin.bend_rotation(kx, ky)
    p_lo = np.zeros((M, 3))
    R_lo = np.empty((M, 3, 3))
    R_lo[0] = np.eye(3)
    for i in range(1, M):
        p_lo[i] = P[i - 1] + robot.modules[i - 1].platform_height * R_up[i - 1][:, 2]
        R_lo[i] = R_up[i - 1]
    return kin.Pose(p_lo, R_lo, P, R_up, np.asarray(tip_m, float).reshape(3), np.asarray(lengths_m, float).reshape(-1))
