"""Rotations: rotation matrices <-> unit quaternions, the one implementation of softtwin.

Quaternions are ``(x, y, z, w)`` (vector part first, as ``geometry_msgs/Quaternion``, Foxglove,
Motive and :class:`scipy.spatial.transform.Rotation` write them), unit length, with the sign
convention ``w >= 0`` (q and -q are the same rotation; the one with the non-negative scalar part
is returned). A rotation matrix R maps a frame's coordinates to its parent's (``v_parent = R
v_frame``), and the quaternion q is the same rotation: ``R = matrix_from_quaternion(q)``.

Both functions are vectorised over leading axes and take any array_like.
"""

from __future__ import annotations

import numpy as np

__all__ = ["quaternion_from_matrix", "matrix_from_quaternion"]


def quaternion_from_matrix(R) -> np.ndarray:
    """Unit quaternions (x, y, z, w), w >= 0, of rotation matrices (Shepperd's method).

    The outer product ``K = 4 q q^T`` can be read off R::

        K = [[1 + R00 - R11 - R22, R01 + R10,           R02 + R20,           R21 - R12],
             [R01 + R10,           1 - R00 + R11 - R22, R12 + R21,           R02 - R20],
             [R02 + R20,           R12 + R21,           1 - R00 - R11 + R22, R10 - R01],
             [R21 - R12,           R02 - R20,           R10 - R01,           1 + R00 + R11 + R22]]

    so any row k is q times 4 q_k: normalised, it is q (up to the sign). Shepperd (1978) takes
    the row with the largest diagonal entry (4 q_k^2 >= 1 for the largest |q_k|, since
    sum q_k^2 = 1): never a row of small numbers, for any rotation, unlike the trace formula
    alone (which divides by w and fails near half turns). Normalising also makes a slightly
    non-orthogonal R give a unit quaternion; the sign is chosen so that w >= 0.

    Parameters
    ----------
    R : array_like (..., 3, 3)
        Rotation matrices.

    Returns
    -------
    q : ndarray (..., 4)
        (x, y, z, w). NaN where R has a NaN.
    """
    R = np.asarray(R, dtype=float)
    if R.shape[-2:] != (3, 3):
        raise ValueError(f"quaternion_from_matrix: expected (..., 3, 3) matrices, got shape {R.shape}")
    batch = R.shape[:-2]
    K = _K0 + R.reshape(-1, 9) @ _KR  # (n, 16): 4 q q^T, row-major
    k = np.argmax(K[:, ::5], axis=-1)  # the pivot, the largest of the diagonal (a NaN counts as largest)
    row = K.reshape(-1, 4, 4)[np.arange(K.shape[0]), k]  # (n, 4) = 4 q_k q
    # |row| = 4 |q_k| >= 2 (the diagonal sums to 4 for any R, so 4 q_k^2 >= 1): no division by 0.
    # row / |row| = sign(q_k) q; the sign of the w entry then makes w >= 0
    scale = np.copysign(1.0 / np.sqrt(np.einsum("ij,ij->i", row, row)), row[:, 3])
    return (row * scale[:, None]).reshape(batch + (4,))


#: The matrix K = 4 q q^T of :func:`quaternion_from_matrix`'s docstring, entry by entry: the upper
#: triangle (u, v) of K -> {(i, j) of R: coefficient}; K = I + that linear function of R.
_K_TERMS = {
    (0, 0): {(0, 0): 1, (1, 1): -1, (2, 2): -1},  # 4 x^2
    (1, 1): {(0, 0): -1, (1, 1): 1, (2, 2): -1},  # 4 y^2
    (2, 2): {(0, 0): -1, (1, 1): -1, (2, 2): 1},  # 4 z^2
    (3, 3): {(0, 0): 1, (1, 1): 1, (2, 2): 1},  # 4 w^2
    (0, 1): {(0, 1): 1, (1, 0): 1},  # 4 x y
    (0, 2): {(0, 2): 1, (2, 0): 1},  # 4 x z
    (1, 2): {(1, 2): 1, (2, 1): 1},  # 4 y z
    (0, 3): {(2, 1): 1, (1, 2): -1},  # 4 x w
    (1, 3): {(0, 2): 1, (2, 0): -1},  # 4 y w
    (2, 3): {(1, 0): 1, (0, 1): -1},  # 4 z w
}


def _k_matrices() -> tuple[np.ndarray, np.ndarray]:
    """K as an affine function of R, for one matrix product: K.flat = K0 + R.flat @ KR.

    Returns K0 (16,) and KR (9, 16) (row-major flattenings of K (4, 4) and R (3, 3)).
    """
    KR = np.zeros((3, 3, 4, 4))
    for (u, v), terms in _K_TERMS.items():
        for (i, j), c in terms.items():
            KR[i, j, u, v] = KR[i, j, v, u] = c
    return np.eye(4).reshape(16), KR.reshape(9, 16)


_K0, _KR = _k_matrices()


def matrix_from_quaternion(q) -> np.ndarray:
    """Rotation matrices of quaternions (x, y, z, w), normalised first.

    ``R = I + 2 w [v]x + 2 [v]x^2`` with v = (x, y, z), written out element by element.

    Parameters
    ----------
    q : array_like (..., 4)
        (x, y, z, w), any non-zero length (q and -q give the same R).

    Returns
    -------
    R : ndarray (..., 3, 3)
        NaN where q is zero or has a NaN.
    """
    q = np.asarray(q, dtype=float)
    if q.shape[-1:] != (4,):
        raise ValueError(f"matrix_from_quaternion: expected (..., 4) quaternions, got shape {q.shape}")
    with np.errstate(invalid="ignore", divide="ignore"):
        q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    R = np.empty(q.shape[:-1] + (3, 3))
    R[..., 0, 0] = 1 - 2 * (y * y + z * z)
    R[..., 0, 1] = 2 * (x * y - z * w)
    R[..., 0, 2] = 2 * (x * z + y * w)
    R[..., 1, 0] = 2 * (x * y + z * w)
    R[..., 1, 1] = 1 - 2 * (x * x + z * z)
    R[..., 1, 2] = 2 * (y * z - x * w)
    R[..., 2, 0] = 2 * (x * z - y * w)
    R[..., 2, 1] = 2 * (y * z + x * w)
    R[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return R
