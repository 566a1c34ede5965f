"""Kinematics of modular parallel soft robots, vectorised over time (any leading batch shape).

Conventions are those of docs/design.md: world = base frame, Z up, +X towards actuator 0 of module 1;
module i has a lower platform frame B_i and an upper platform frame U_i; actuator j of a module
with n actuators is attached at p_j = r [cos a_j, sin a_j, 0], a_j = 2 pi j / n, in both;
B_{i+1} = U_i moved d_i along U_i's z axis; the tip is U_N moved ``tool_offset`` along its z.

Three models of one module (its upper platform relative to its lower one):

``rigid``
    The paper's: the platform rotates by R = Rx(roll) Ry(pitch) about its centre, which sits at
    (0, 0, h) with h the TOF height; actuator lengths are chord lengths |R p_j + h e_z - p_j|.
``constant curvature`` (CC)
    The module bends as one circular arc of length s, bending angle theta in the direction phi.
    With the curvature vector k = theta [cos phi, sin phi] the actuator lengths are exactly
    l_j = s - r (k_x cos a_j + k_y sin a_j); the platform centre moves sideways by
    s (1 - cos theta) / theta, which the rigid model ignores.
``variable curvature`` (VC)
    Like CC, but the curvature varies linearly along the module,
    kappa(u) = kappa_mean (1 + c (2 u / s - 1)); same lengths and end orientation as CC for the
    same (s, k), a different end position. The twin uses it as ground truth: it is richer than
    what any observer assumes.

All functions take and return SI units (m, rad).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from softtwin.model.robot import Robot

# Gauss-Legendre nodes on [0, 1] for the VC position integral (exact for the smooth integrands).
_GL_X, _GL_W = np.polynomial.legendre.leggauss(8)
_GL_X = 0.5 * (_GL_X + 1.0)
_GL_W = 0.5 * _GL_W


def _sinc(x):
    """sin(x) / x, 1 at 0 (Taylor below 1e-4 rad, where sin(x)/x loses digits)."""
    x = np.asarray(x, dtype=float)
    small = np.abs(x) < 1e-4
    with np.errstate(invalid="ignore", divide="ignore"):
        out = np.sin(x) / x
    return np.where(small, 1.0 - x * x / 6.0, out)


def rot_x(a):
    """Rotations about X, shape (..., 3, 3).

    Parameters
    ----------
    a : array_like (...) [rad]
    """
    a = np.asarray(a, dtype=float)
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([o, z, z, z, c, -s, z, s, c], axis=-1).reshape(a.shape + (3, 3))


def rot_y(a):
    """Rotations about Y, shape (..., 3, 3).

    Parameters
    ----------
    a : array_like (...) [rad]
    """
    a = np.asarray(a, dtype=float)
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([c, z, s, z, o, z, -s, z, c], axis=-1).reshape(a.shape + (3, 3))


def rot_z(a):
    """Rotations about Z, shape (..., 3, 3).

    Parameters
    ----------
    a : array_like (...) [rad]
    """
    a = np.asarray(a, dtype=float)
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([c, -s, z, s, c, z, z, z, o], axis=-1).reshape(a.shape + (3, 3))


def normal_from_roll_pitch(roll, pitch):
    """n = Rx(roll) Ry(pitch) e_z = [sin p, -sin r cos p, cos r cos p], shape (..., 3).

    Parameters
    ----------
    roll, pitch : array_like (...) [rad]
    """
    roll, pitch = np.asarray(roll, dtype=float), np.asarray(pitch, dtype=float)
    cp = np.cos(pitch)
    return np.stack([np.sin(pitch), -np.sin(roll) * cp, np.cos(roll) * cp], axis=-1)


def roll_pitch_from_normal(n):
    """Inverse of :func:`normal_from_roll_pitch`: (roll, pitch) [rad], each (...).

    Parameters
    ----------
    n : array_like (..., 3)
        Unit normals.
    """
    n = np.asarray(n, dtype=float)
    pitch = np.arcsin(np.clip(n[..., 0], -1.0, 1.0))  # n_x = sin(pitch)
    roll = np.arctan2(-n[..., 1], n[..., 2])  # n_y / n_z = -tan(roll)
    return roll, pitch


def bend_rotation(kx, ky):
    """Rotation of a bend without twist, from the curvature vector k = theta [cos phi, sin phi].

    R = Rz(phi) Ry(theta) Rz(-phi), computed by Rodrigues about the axis w = [-k_y, k_x, 0]
    so that it is smooth through theta = 0. Shape (..., 3, 3).

    Parameters
    ----------
    kx, ky : array_like (...) [rad]
        Curvature vector times arc length: the bend angle theta along [cos phi, sin phi].
    """
    kx, ky = np.asarray(kx, dtype=float), np.asarray(ky, dtype=float)
    theta = np.hypot(kx, ky)
    a = _sinc(theta)  # sin(theta) / theta
    b = 0.5 * _sinc(0.5 * theta) ** 2  # (1 - cos theta) / theta^2
    wx, wy = -ky, kx
    # R = I + a [w]x + b [w]x^2 with w = (wx, wy, 0)
    R = np.empty(kx.shape + (3, 3))
    R[..., 0, 0] = 1 - b * wy * wy
    R[..., 0, 1] = b * wx * wy
    R[..., 0, 2] = a * wy
    R[..., 1, 0] = b * wx * wy
    R[..., 1, 1] = 1 - b * wx * wx
    R[..., 1, 2] = -a * wx
    R[..., 2, 0] = -a * wy
    R[..., 2, 1] = a * wx
    R[..., 2, 2] = 1 - b * (wx * wx + wy * wy)
    return R


def curvature_from_normal(n_rel):
    """Curvature vector (k_x, k_y) [rad] of the no-twist bend taking e_z to a normal.

    Parameters
    ----------
    n_rel : array_like (..., 3)
        Unit normal, in the frame the bend starts from.
    """
    n_rel = np.asarray(n_rel, dtype=float)
    theta = np.arccos(np.clip(n_rel[..., 2], -1.0, 1.0))
    sc = _sinc(theta)
    return n_rel[..., 0] / sc, n_rel[..., 1] / sc  # n_xy = sin(theta) [cos phi, sin phi]


def arc_position(s, kx, ky, skew=0.0):
    """Upper platform centre in the lower frame for an arc of length s (...) [m].

    ``skew`` = c of the VC model (0 = constant curvature). With q(sigma) = sigma + c (sigma^2 - sigma)
    the bend angle at sigma = u / s is theta q(sigma), and
    p = s [k_x I, k_y I, J], I = int_0^1 q sinc(theta q) dsigma, J = int_0^1 cos(theta q) dsigma.

    Parameters
    ----------
    s : array_like (...) [m]
        Arc length.
    kx, ky : array_like (...) [rad]
        Curvature vector (see :func:`bend_rotation`).
    skew : float or array_like (...)
        c of the VC model.

    Returns
    -------
    ndarray (..., 3) [m]
    """
    s, kx, ky = (np.asarray(v, dtype=float) for v in (s, kx, ky))
    theta = np.hypot(kx, ky)
    skew = np.broadcast_to(np.asarray(skew, dtype=float), theta.shape)
    if not np.any(skew):
        # closed form for CC: I = (1 - cos theta) / theta^2, J = sin(theta) / theta
        I = 0.5 * _sinc(0.5 * theta) ** 2
        J = _sinc(theta)
    else:
        q = _GL_X + skew[..., None] * (_GL_X**2 - _GL_X)  # (..., 8)
        tq = theta[..., None] * q
        I = np.sum(_GL_W * q * _sinc(tq), axis=-1)
        J = np.sum(_GL_W * np.cos(tq), axis=-1)
    return np.stack([s * kx * I, s * ky * I, s * J], axis=-1)


@dataclass(frozen=True)
class Geometry:
    """Per-module arrays of a robot, for vectorised kinematics.

    Attributes
    ----------
    radius, height, length_min, length_max, tof_offset : ndarray (M,) [m]
    counts : tuple of int (M,)
    offsets : tuple of int (M + 1,)
        Module i's actuators are ``lengths[..., offsets[i]:offsets[i + 1]]`` of a flat vector.
    cos_a, sin_a : tuple of ndarray (n_i,)
        cos/sin of the actuator angles of each module.
    imu_world : ndarray (M,) of bool
    tool_offset : float [m]
    """

    radius: np.ndarray
    height: np.ndarray
    length_min: np.ndarray
    length_max: np.ndarray
    tof_offset: np.ndarray
    counts: tuple
    offsets: tuple
    cos_a: tuple
    sin_a: tuple
    imu_world: np.ndarray
    tool_offset: float

    @classmethod
    def of(cls, robot: Robot) -> Geometry:
        """The arrays of a robot description.

        Parameters
        ----------
        robot : Robot
        """
        mods = robot.modules
        counts = tuple(m.actuators for m in mods)
        offsets = tuple(int(x) for x in np.concatenate([[0], np.cumsum(counts)]))
        angles = [2 * np.pi * np.arange(n) / n for n in counts]
        return cls(
            radius=np.array([m.radius for m in mods]),
            height=np.array([m.platform_height for m in mods]),
            length_min=np.array([m.length_min for m in mods]),
            length_max=np.array([m.length_max for m in mods]),
            tof_offset=np.array([m.tof_offset for m in mods]),
            counts=counts,
            offsets=offsets,
            cos_a=tuple(np.cos(a) for a in angles),
            sin_a=tuple(np.sin(a) for a in angles),
            imu_world=np.array([m.imu_frame == "world" for m in mods]),
            tool_offset=robot.tool_offset,
        )

    @property
    def n_modules(self) -> int:
        return len(self.counts)

    @property
    def n_actuators(self) -> int:
        return self.offsets[-1]

    def flat_limits(self) -> tuple[np.ndarray, np.ndarray]:
        """Length limits as flat vectors (N,) [m], in actuator order."""
        lo = np.repeat(self.length_min, self.counts)
        hi = np.repeat(self.length_max, self.counts)
        return lo, hi

    def module_lengths(self, lengths, i):
        """Module i's slice of flat lengths, (..., n_i).

        Parameters
        ----------
        lengths : array_like (..., N)
            All actuators, modules in order.
        i : int
            0-based module.
        """
        return np.asarray(lengths)[..., self.offsets[i] : self.offsets[i + 1]]

    def anchors(self, i) -> np.ndarray:
        """Actuator attachment points p_j of a module, shape (n_i, 3) [m].

        Parameters
        ----------
        i : int
            0-based module.
        """
        r = self.radius[i]
        return np.stack([r * self.cos_a[i], r * self.sin_a[i], np.zeros(self.counts[i])], axis=-1)

    def arc_from_lengths(self, lengths, i):
        """CC/VC arc parameters (s, k_x, k_y) of module i from its lengths (..., n_i).

        Inverts l_j = s - r (k_x cos a_j + k_y sin a_j) exactly (least squares when n > 3):
        s = mean(l), k_x = -2 / (n r) sum l_j cos a_j, k_y = -2 / (n r) sum l_j sin a_j.

        Parameters
        ----------
        lengths : array_like (..., n_i) [m]
            Module i's actuator lengths.
        i : int
            0-based module.
        """
        l = np.asarray(lengths, dtype=float)
        n, r = self.counts[i], self.radius[i]
        s = l.mean(axis=-1)
        kx = -2.0 / (n * r) * (l @ self.cos_a[i])
        ky = -2.0 / (n * r) * (l @ self.sin_a[i])
        return s, kx, ky

    def arcs_from_lengths(self, lengths):
        """(s [m], k_x [rad], k_y [rad]) of every module, each (..., M).

        Parameters
        ----------
        lengths : array_like (..., N) [m]
            All actuators, modules in order.
        """
        if self._uniform:
            n = self.counts[0]
            l = np.asarray(lengths, dtype=float).reshape(np.shape(lengths)[:-1] + (self.n_modules, n))
            s = l.mean(axis=-1)
            kx = -2.0 / (n * self.radius) * (l @ self.cos_a[0])
            ky = -2.0 / (n * self.radius) * (l @ self.sin_a[0])
            return s, kx, ky
        arcs = [self.arc_from_lengths(self.module_lengths(lengths, i), i) for i in range(self.n_modules)]
        return tuple(np.stack(v, axis=-1) for v in zip(*arcs))

    @property
    def _uniform(self) -> bool:
        return len(set(self.counts)) == 1

    def lengths_from_arc(self, s, kx, ky, i):
        """Actuator lengths (..., n_i) [m] of module i: l_j = s - r (k_x cos a_j + k_y sin a_j).

        Parameters
        ----------
        s : array_like (...) [m]
            Arc length.
        kx, ky : array_like (...) [rad]
            Curvature vector.
        i : int
            0-based module.
        """
        s, kx, ky = (np.asarray(v, dtype=float)[..., None] for v in (s, kx, ky))
        return s - self.radius[i] * (kx * self.cos_a[i] + ky * self.sin_a[i])


@dataclass
class Pose:
    """Platform frames of a whole robot, batched.

    Attributes
    ----------
    p_lower, p_upper : ndarray (..., M, 3) [m]
        World positions of the lower (B_i) and upper (U_i) platform centres.
    R_lower, R_upper : ndarray (..., M, 3, 3)
        World orientations of B_i and U_i.
    p_tip : ndarray (..., 3) [m]
    lengths : ndarray (..., N) [m]
        Actuator lengths of the model, all modules in order.
    """

    p_lower: np.ndarray
    R_lower: np.ndarray
    p_upper: np.ndarray
    R_upper: np.ndarray
    p_tip: np.ndarray
    lengths: np.ndarray

    @property
    def normals(self) -> np.ndarray:
        """Upper platform normals (U_i's z axes) in the world, (..., M, 3)."""
        return self.R_upper[..., :, 2]

    def platform(self, k: int) -> np.ndarray:
        """Position (..., 3) [m] of an upper platform, or of the tip.

        Parameters
        ----------
        k : int
            0-based upper platform; M: the tip.
        """
        return self.p_tip if k == self.p_upper.shape[-2] else self.p_upper[..., k, :]


def _chain(geo: Geometry, batch: tuple, local) -> Pose:
    """Chain the modules from the base up.

    ``local(i, R_B)`` returns (R_rel (..., 3, 3), p_rel (..., 3), lengths (..., n_i)) of module i
    given the world orientation R_B of its lower platform: U_i = B_i [R_rel | p_rel]. It may
    instead be a tuple of arrays (R_rel (..., M, 3, 3), p_rel (..., M, 3), lengths (..., N))
    computed for every module at once, when a module does not depend on the ones below it.
    """
    if not callable(local):
        R_all, p_all, l_all = local
        local = lambda i, R_B: (R_all[..., i, :, :], p_all[..., i, :], geo.module_lengths(l_all, i))  # noqa: E731
    M = geo.n_modules
    # module-major storage: each module's results are written contiguously (a strided write per
    # module into a (..., M, 3, 3) array costs more than the kinematics on long logs)
    p_lower = np.empty((M,) + batch + (3,))
    R_lower = np.empty((M,) + batch + (3, 3))
    p_upper = np.empty((M,) + batch + (3,))
    R_upper = np.empty((M,) + batch + (3, 3))
    lengths = []
    R_B = np.broadcast_to(np.eye(3), batch + (3, 3))
    p_B = np.zeros(batch + (3,))
    for i in range(M):
        R_rel, p_rel, l = local(i, R_B)
        R_U = R_B @ R_rel
        p_U = p_B + np.einsum("...ij,...j->...i", R_B, p_rel)
        p_lower[i], R_lower[i], p_upper[i], R_upper[i] = p_B, R_B, p_U, R_U
        lengths.append(l)
        R_B = R_U
        p_B = p_U + geo.height[i] * R_U[..., :, 2]  # x_{i+1}^base = x_i + d n
    p_tip = p_upper[M - 1] + geo.tool_offset * R_upper[M - 1][..., :, 2]
    return Pose(
        np.moveaxis(p_lower, 0, -2),
        np.moveaxis(R_lower, 0, -3),
        np.moveaxis(p_upper, 0, -2),
        np.moveaxis(R_upper, 0, -3),
        p_tip,
        np.concatenate(lengths, axis=-1),
    )


def _sensor_normal_rel(geo: Geometry, i, R_B, roll, pitch):
    """U_i's z axis in B_i from the IMU's roll/pitch of module i (world or parent frame)."""
    n = normal_from_roll_pitch(roll, pitch)
    if geo.imu_world[i]:
        return np.einsum("...ji,...j->...i", R_B, n)  # R_B^T n
    return n


def rigid_from_sensors(geo: Geometry, h, roll, pitch) -> Pose:
    """The paper's observer model, exactly as docs/design.md states it.

    Parameters
    ----------
    geo : Geometry
    h : ndarray (..., M) [m]
        TOF heights (reading - tof_offset).
    roll, pitch : ndarray (..., M) [rad]
        IMU angles; for ``imu_frame = "parent"`` relative to B_i, for "world" in the world frame.

    Notes
    -----
    U_i = B_i [R_i | (0, 0, h_i)] with R_i = Rx(roll) Ry(pitch) relative to B_i (for a world
    IMU, R_i = R_B^T Rx(roll) Ry(pitch)); l_ij = |R_i p_j + h_i e_z - p_j|.
    """
    h, roll, pitch = np.broadcast_arrays(*(np.asarray(v, dtype=float) for v in (h, roll, pitch)))
    batch = h.shape[:-1]

    def local(i, R_B):
        R = rot_x(roll[..., i]) @ rot_y(pitch[..., i])
        if geo.imu_world[i]:
            R = np.swapaxes(R_B, -1, -2) @ R
        p_rel = np.zeros(batch + (3,))
        p_rel[..., 2] = h[..., i]
        p = geo.anchors(i)  # (n, 3)
        top = np.einsum("...ij,nj->...ni", R, p) + p_rel[..., None, :]  # R p_j + h e_z
        l = np.linalg.norm(top - p, axis=-1)  # l_ij = |R p_j + h e_z - p_j|
        return R, p_rel, l

    return _chain(geo, batch, local)


def cc_from_sensors(geo: Geometry, h, roll, pitch) -> Pose:
    """Constant-curvature observer model: TOF ray distance + IMU normal -> module arcs.

    The TOF measures along B_i's z axis to the plane of U_i: with n = U_i's normal in B_i and
    p = s f(k) the arc end, h = (n . p) / n_z = s sin(theta) / (theta cos(theta)), hence
    s = h cos(theta) / sinc(theta); the curvature vector follows from n (no twist).

    Parameters
    ----------
    geo : Geometry
    h : ndarray (..., M) [m]
        TOF heights (reading - tof_offset).
    roll, pitch : ndarray (..., M) [rad]
        IMU angles, in the world or in B_i according to each module's ``imu_frame``.
    """
    h, roll, pitch = np.broadcast_arrays(*(np.asarray(v, dtype=float) for v in (h, roll, pitch)))
    batch = h.shape[:-1]

    def local(i, R_B):
        n_rel = _sensor_normal_rel(geo, i, R_B, roll[..., i], pitch[..., i])
        n_rel = n_rel / np.linalg.norm(n_rel, axis=-1, keepdims=True)
        kx, ky = curvature_from_normal(n_rel)
        theta = np.hypot(kx, ky)
        s = h[..., i] * np.cos(theta) / _sinc(theta)  # s = h cos(theta) theta / sin(theta)
        return bend_rotation(kx, ky), arc_position(s, kx, ky), geo.lengths_from_arc(s, kx, ky, i)

    return _chain(geo, batch, local)


def fk_lengths(geo: Geometry, lengths, skew=0.0) -> Pose:
    """Forward kinematics from actuator lengths (CC, or VC with ``skew`` != 0).

    Parameters
    ----------
    geo : Geometry
    lengths : array_like (..., N) [m]
        All actuators, modules in order.
    skew : float or array_like (M,)
        c of the VC model, for all modules or one per module.
    """
    lengths = np.asarray(lengths, dtype=float)
    batch = lengths.shape[:-1]
    skew = np.broadcast_to(np.asarray(skew, dtype=float), (geo.n_modules,))
    s, kx, ky = geo.arcs_from_lengths(lengths)  # (..., M) each, every module at once
    return _chain(geo, batch, (bend_rotation(kx, ky), arc_position(s, kx, ky, skew), lengths))


def sensor_readings(geo: Geometry, pose: Pose):
    """Ideal sensor readings of a pose: what a noise-free TOF and IMU of each module report.

    Parameters
    ----------
    geo : Geometry
    pose : Pose
        Batched (...).

    Returns
    -------
    tof : ndarray (..., M) [m]
        Distance along B_i's z axis to U_i's plane, plus ``tof_offset``.
    roll, pitch : ndarray (..., M) [rad]
        Of U_i's normal, in the world or in B_i according to each module's ``imu_frame``.
    """
    Rt_B = np.swapaxes(pose.R_lower, -1, -2)
    d = np.einsum("...ij,...j->...i", Rt_B, pose.p_upper - pose.p_lower)  # p_rel in B_i
    n_rel = np.einsum("...ij,...j->...i", Rt_B, pose.normals)
    tof = np.sum(n_rel * d, axis=-1) / n_rel[..., 2] + geo.tof_offset  # (n . p) / n_z
    n_imu = np.where(geo.imu_world[:, None], pose.normals, n_rel)
    roll, pitch = roll_pitch_from_normal(n_imu)
    return tof, roll, pitch


@dataclass(frozen=True)
class IKResult:
    """Result of :func:`inverse_kinematics`.

    Attributes
    ----------
    lengths : ndarray (N,) [m]
        Actuator lengths, always within every module's [length_min, length_max].
    success : bool
        Whether the target is reached within the tolerance.
    residual : float [m]
        Distance from the reached position to the target.
    reason : str
        "reached", or why not (unreachable: the closest reachable lengths are returned).
    iterations : int
    position : ndarray (3,) [m]
        Position of the chosen platform at ``lengths``.
    """

    lengths: np.ndarray
    success: bool
    residual: float
    reason: str
    iterations: int
    position: np.ndarray


def inverse_kinematics(
    geo: Geometry,
    target,
    platform: int | None = None,
    initial=None,
    tolerance: float = 1e-4,
    max_iterations: int = 60,
) -> IKResult:
    """Actuator lengths that bring upper platform ``platform`` (or the tip) to ``target``.

    Projected Levenberg-Marquardt on the CC model in length space, starting from ``initial``
    (the current lengths; default mid-range). Damped steps from the start point make the
    solution the one nearest to it in the redundant directions (least actuator motion). Lengths
    of modules above the chosen platform are kept. Bounds are enforced by projection and by
    freezing lengths at a bound that the step would push outwards.

    Parameters
    ----------
    geo : Geometry
    target : array_like (3,) [m]
    platform : int, optional
        0-based upper platform index; None or M = the tip.
    initial : ndarray (N,) [m], optional
    tolerance : float [m]
        Success when the residual is below it (default 0.1 mm).
    max_iterations : int
        Give up (``success`` False) after this many steps.
    """
    M = geo.n_modules
    k = M if platform is None else int(platform)
    if not 0 <= k <= M:
        raise ValueError(f"platform must be in 0..{M} ({M} = tip), got {platform}")
    target = np.asarray(target, dtype=float).reshape(3)
    if not np.all(np.isfinite(target)):
        raise ValueError(f"target must be finite, got {target.tolist()}")
    lo, hi = geo.flat_limits()
    l = (lo + hi) / 2 if initial is None else np.clip(np.asarray(initial, dtype=float), lo, hi)
    n_free = geo.offsets[min(k + 1, M)]  # actuators of modules 0..k move
    free = np.arange(n_free)
    eps = 1e-7
    basis = np.eye(geo.n_actuators)[:n_free] * eps  # (n_free, N)

    def evaluate(lengths):
        """Residual at ``lengths`` and its Jacobian (3, n_free), in one vectorised FK call."""
        batch = lengths[None, :] + np.vstack([np.zeros(geo.n_actuators), basis])
        pos = fk_lengths(geo, batch).platform(k)  # (1 + n_free, 3)
        return pos[0] - target, ((pos[1:] - pos[0]) / eps).T

    mu = 1e-4
    r, J = evaluate(l)
    cost = r @ r
    it = 0
    while it < max_iterations and np.sqrt(cost) > tolerance * 1e-2:
        it += 1
        g = J.T @ r
        # freeze lengths at a bound that the descent direction would push outwards
        at_lo = (l[free] <= lo[free] + 1e-12) & (g > 0)
        at_hi = (l[free] >= hi[free] - 1e-12) & (g < 0)
        act = ~(at_lo | at_hi)
        if not act.any():
            break
        Ja = J[:, act]
        step = np.zeros(n_free)
        # damped Gauss-Newton step: (J^T J + mu I) dl = -J^T r
        step[act] = -np.linalg.solve(Ja.T @ Ja + mu * np.eye(int(act.sum())), Ja.T @ r)
        l_new = l.copy()
        l_new[:n_free] = np.clip(l[:n_free] + step, lo[:n_free], hi[:n_free])
        r_new, J_new = evaluate(l_new)
        c_new = r_new @ r_new
        if c_new < cost:
            l, r, J, cost = l_new, r_new, J_new, c_new
            mu = max(mu / 3, 1e-9)
        elif mu > 1e3 or np.max(np.abs(l_new - l)) < 1e-9:
            break  # no further progress possible: a bound or a local minimum
        else:
            mu *= 10
    res = float(np.sqrt(cost))
    pos = r + target
    if res <= tolerance:
        return IKResult(l, True, res, "reached", it, pos)
    return IKResult(
        l,
        False,
        res,
        f"unreachable: the closest reachable position is {res * 1e3:.2f} mm from the target",
        it,
        pos,
    )


__all__ = [
    "Chain1",
    "Geometry",
    "IKResult",
    "Pose",
    "arc_position",
    "bend_rotation",
    "cc_from_sensors",
    "cc_from_sensors_1",
    "cc_local_1",
    "curvature_from_normal",
    "fk_lengths",
    "inverse_kinematics",
    "normal_from_roll_pitch",
    "rigid_from_sensors",
    "rigid_from_sensors_1",
    "rigid_local_1",
    "roll_pitch_from_normal",
    "rot_x",
    "rot_y",
    "rot_z",
    "sensor_readings",
]


# --- one sample at a time ----------------------------------------------------------------------
# The server observes one sample per sensor frame; for a single sample, numpy's per-call overhead
# dominates (about 1 ms for 9 modules). These plain-float versions compute the same models
# (tested against the vectorised ones to 1e-12) in a few microseconds per module.


def _mat_mul(A, B):
    return [[A[i][0] * B[0][j] + A[i][1] * B[1][j] + A[i][2] * B[2][j] for j in range(3)] for i in range(3)]


def _mat_vec(A, v):
    return [A[i][0] * v[0] + A[i][1] * v[1] + A[i][2] * v[2] for i in range(3)]


def _mat_t_vec(A, v):
    return [A[0][i] * v[0] + A[1][i] * v[1] + A[2][i] * v[2] for i in range(3)]


def _sinc1(x: float) -> float:
    return 1.0 - x * x / 6.0 if abs(x) < 1e-4 else math.sin(x) / x


def _rxry(roll: float, pitch: float):
    """Rx(roll) Ry(pitch) as nested lists."""
    cr, sr, cp, sp = math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch)
    return [[cp, 0.0, sp], [sr * sp, cr, -sr * cp], [-cr * sp, sr, cr * cp]]


def _pose_from_lists(geo, pl, Rl, pu, Ru, lengths) -> Pose:
    p_upper = np.array(pu)
    R_upper = np.array(Ru)
    tip = p_upper[-1] + geo.tool_offset * R_upper[-1][:, 2]
    return Pose(np.array(pl), np.array(Rl), p_upper, R_upper, tip, np.array(lengths))


class Chain1:
    """The kinematic chain of one sample, base to tip, that remembers its prefix.

    Module i's pose depends on its own inputs and on the modules below it only. The chain keeps,
    for every module, the inputs it was computed with and its result; :meth:`run` recomputes
    from the lowest module whose inputs changed, so a server that calls it as each module's
    reading comes in (IMU 1..M in a telemetry cycle) does one module's work when the cycle's
    last frame arrives instead of the whole chain. The arithmetic is the same either way: the
    result is identical to computing the whole chain from scratch.

    Parameters
    ----------
    geo : Geometry
    local : callable (geo, i, R_B, *inputs_i) -> (R_rel, p_rel, lengths_i)
        Module i's upper platform in its lower platform's frame (nested lists), given the lower
        platform's world orientation ``R_B`` (IMUs measure in the world) and its inputs.
    """

    def __init__(self, geo: Geometry, local) -> None:
        self.geo = geo
        self.local = local
        self.keys: list = [None] * geo.n_modules
        self.rows: list = [None] * geo.n_modules  # (p_B, R_B, p_U, R_U, lengths_i)
        self.height = [float(v) for v in geo.height]

    def run(self, inputs, upto: int | None = None) -> int:
        """Bring modules ``0 .. upto-1`` up to date; returns how many modules were computed.

        Parameters
        ----------
        inputs : sequence of tuple of float (M,)
            One input tuple per module (compared exactly), e.g. :func:`sensor_inputs_1`'s rows.
        upto : int, optional
            Modules to bring up to date (default all M).
        """
        M = self.geo.n_modules
        upto = M if upto is None else min(int(upto), M)
        keys, rows = self.keys, self.rows
        k = 0
        while k < upto and keys[k] == inputs[k]:
            k += 1
        if k == upto:
            return 0
        for j in range(k, M):  # everything above a changed module moves with it
            keys[j] = None
        if k == 0:
            R_B = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
            p_B = [0.0, 0.0, 0.0]
        else:
            _, _, p_U, R_U, _ = rows[k - 1]
            hgt = self.height[k - 1]
            R_B, p_B = R_U, [p_U[c] + hgt * R_U[c][2] for c in range(3)]  # x_{i+1}^base = x_i + d n
        local, geo = self.local, self.geo
        for i in range(k, upto):
            R_rel, p_rel, l = local(geo, i, R_B, *inputs[i])
            R_U = _mat_mul(R_B, R_rel)
            d = _mat_vec(R_B, p_rel)
            p_U = [p_B[0] + d[0], p_B[1] + d[1], p_B[2] + d[2]]
            rows[i] = (p_B, R_B, p_U, R_U, l)
            keys[i] = inputs[i]
            hgt = self.height[i]
            R_B, p_B = R_U, [p_U[c] + hgt * R_U[c][2] for c in range(3)]
        return upto - k

    def pose(self, inputs) -> Pose:
        """The whole chain's :class:`Pose` (recomputing what changed), unbatched.

        Parameters
        ----------
        inputs : sequence of tuple of float (M,)
            One input tuple per module.
        """
        self.run(inputs)
        rows = self.rows
        lengths: list = []
        for r in rows:
            lengths.extend(r[4])
        return _pose_from_lists(
            self.geo, [r[0] for r in rows], [r[1] for r in rows], [r[2] for r in rows], [r[3] for r in rows], lengths
        )


def cc_local_1(geo: Geometry, i: int, R_B, h: float, roll: float, pitch: float):
    """Constant-curvature module i from its TOF height and IMU angles (a :class:`Chain1` link).

    Parameters
    ----------
    geo : Geometry
    i : int
        0-based module.
    R_B : list of list of float (3, 3)
        World orientation of the module's lower platform.
    h : float [m]
        TOF height (reading - tof_offset).
    roll, pitch : float [rad]
        IMU angles.

    Returns
    -------
    R_rel (3, 3), p_rel (3,) [m], lengths (n_i,) [m] : nested lists
        The upper platform in the lower one's frame, and the actuator lengths.
    """
    cp = math.cos(pitch)
    n = [math.sin(pitch), -math.sin(roll) * cp, math.cos(roll) * cp]
    if geo.imu_world[i]:
        n = _mat_t_vec(R_B, n)
    norm = math.sqrt(n[0] * n[0] + n[1] * n[1] + n[2] * n[2])
    n = [n[0] / norm, n[1] / norm, n[2] / norm]
    theta = math.acos(max(-1.0, min(1.0, n[2])))
    sc = _sinc1(theta)
    kx, ky = n[0] / sc, n[1] / sc
    s = h * math.cos(theta) / sc  # s = h cos(theta) theta / sin(theta)
    a, b = sc, 0.5 * _sinc1(0.5 * theta) ** 2
    wx, wy = -ky, kx
    R = [
        [1 - b * wy * wy, b * wx * wy, a * wy],
        [b * wx * wy, 1 - b * wx * wx, -a * wx],
        [-a * wy, a * wx, 1 - b * (wx * wx + wy * wy)],
    ]
    I = b  # (1 - cos theta) / theta^2
    p = [s * kx * I, s * ky * I, s * sc]
    r = float(geo.radius[i])
    l = [s - r * (kx * c + ky * sn) for c, sn in zip(geo.cos_a[i].tolist(), geo.sin_a[i].tolist())]
    return R, p, l


def rigid_local_1(geo: Geometry, i: int, R_B, h: float, roll: float, pitch: float):
    """The paper's rigid module i from its TOF height and IMU angles (a :class:`Chain1` link).

    Parameters
    ----------
    geo : Geometry
    i : int
        0-based module.
    R_B : list of list of float (3, 3)
        World orientation of the module's lower platform.
    h : float [m]
        TOF height (reading - tof_offset).
    roll, pitch : float [rad]
        IMU angles.

    Returns
    -------
    R_rel (3, 3), p_rel (3,) [m], lengths (n_i,) [m] : nested lists
        The upper platform in the lower one's frame, and the actuator lengths.
    """
    R = _rxry(roll, pitch)
    if geo.imu_world[i]:
        R = _mat_mul([[R_B[0][k], R_B[1][k], R_B[2][k]] for k in range(3)], R)  # R_B^T R
    r = float(geo.radius[i])
    l = []
    for c, sn in zip(geo.cos_a[i].tolist(), geo.sin_a[i].tolist()):
        p = [r * c, r * sn, 0.0]
        top = _mat_vec(R, p)
        l.append(math.sqrt((top[0] - p[0]) ** 2 + (top[1] - p[1]) ** 2 + (top[2] + h) ** 2))
    return R, [0.0, 0.0, h], l


def sensor_inputs_1(h, roll, pitch) -> list | None:
    """Per-module input tuples ``(h, roll, pitch)`` for :class:`Chain1`; None if any is not finite.

    Parameters
    ----------
    h : sequence of float (M,) [m]
    roll, pitch : sequence of float (M,) [rad]
    """
    rows = list(zip(map(float, h), map(float, roll), map(float, pitch)))
    for row in rows:
        for v in row:
            if not math.isfinite(v):
                return None
    return rows


def cc_from_sensors_1(geo: Geometry, h, roll, pitch) -> Pose:
    """:func:`cc_from_sensors` for one sample.

    Parameters
    ----------
    geo : Geometry
    h : sequence of float (M,) [m]
    roll, pitch : sequence of float (M,) [rad]
    """
    rows = sensor_inputs_1(h, roll, pitch)
    if rows is None:
        return cc_from_sensors(
            geo, np.asarray(h, float), np.asarray(roll, float), np.asarray(pitch, float)
        )  # NaN rules
    return Chain1(geo, cc_local_1).pose(rows)


def rigid_from_sensors_1(geo: Geometry, h, roll, pitch) -> Pose:
    """:func:`rigid_from_sensors` for one sample.

    Parameters
    ----------
    geo : Geometry
    h : sequence of float (M,) [m]
    roll, pitch : sequence of float (M,) [rad]
    """
    rows = sensor_inputs_1(h, roll, pitch)
    if rows is None:
        return rigid_from_sensors(geo, np.asarray(h, float), np.asarray(roll, float), np.asarray(pitch, float))
    return Chain1(geo, rigid_local_1).pose(rows)
