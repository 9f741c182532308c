"""SO(3) / SE(3) helpers on numpy arrays (Hamilton quaternions)."""
from __future__ import annotations

import numpy as np

from genie4d_core.geometry import so3_batch


def quat_xyzw_to_wxyz(q_xyzw: np.ndarray) -> np.ndarray:
    q = np.asarray(q_xyzw, dtype=float)
    return np.concatenate([q[..., 3:4], q[..., :3]], axis=-1)


def quat_wxyz_to_xyzw(q_wxyz: np.ndarray) -> np.ndarray:
    q = np.asarray(q_wxyz, dtype=float)
    return np.concatenate([q[..., 1:4], q[..., 0:1]], axis=-1)


def quat_xyzw_to_matrix(q_xyzw: np.ndarray) -> np.ndarray:
    """(..., 4) unit quaternion x y z w -> (..., 3, 3) rotation matrix (normalises first)."""
    q = np.asarray(q_xyzw, dtype=float)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    R = np.empty((*q.shape[:-1], 3, 3))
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


def matrix_to_quat_xyzw(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation -> (..., 4) quaternion x y z w with w >= 0."""
    return so3_batch.matrix_to_quat_xyzw(np.asarray(R, dtype=float))


def so3_exp(omega_rad: np.ndarray) -> np.ndarray:
    """(3,) rotation vector -> (3, 3) rotation (Rodrigues)."""
    return so3_batch.exp(np.asarray(omega_rad, dtype=float))


def so3_log(R: np.ndarray) -> np.ndarray:
    """(3, 3) rotation -> (3,) rotation vector (angle in [0, π])."""
    return so3_batch.log(np.asarray(R, dtype=float))


def make_T(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(3, 3) rotation and (3,) translation -> (4, 4) homogeneous transform."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def T_inverse(T: np.ndarray) -> np.ndarray:
    R, t = T[:3, :3], T[:3, 3]
    return make_T(R.T, -R.T @ t)


def interpolate_T(T_a: np.ndarray, T_b: np.ndarray, alpha: float) -> np.ndarray:
    """The rigid transform ``alpha`` of the way from ``T_a`` (0) to ``T_b`` (1): rotation along the geodesic,
    translation linearly (each (4, 4))."""
    R = T_a[:3, :3] @ so3_exp(alpha * so3_log(T_a[:3, :3].T @ T_b[:3, :3]))
    return make_T(R, (1.0 - alpha) * T_a[:3, 3] + alpha * T_b[:3, 3])
