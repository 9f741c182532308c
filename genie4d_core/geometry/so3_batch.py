"""Batched SO(3): every function takes ``(..., 3)`` vectors / ``(..., 3, 3)`` matrices (exp / log / hat, the right
Jacobian and its inverse, quaternions x y z w), with series expansions near zero angle. The single-pose helpers of
:mod:`genie4d_core.geometry.so3` are these on one element.
"""
from __future__ import annotations

import numpy as np

_SMALL = 1e-6


def hat(v: np.ndarray) -> np.ndarray:
    """(..., 3) -> (..., 3, 3) skew-symmetric matrix with ``hat(a) @ b == cross(a, b)``."""
    v = np.asarray(v, dtype=float)
    W = np.zeros((*v.shape[:-1], 3, 3))
    W[..., 0, 1], W[..., 0, 2] = -v[..., 2], v[..., 1]
    W[..., 1, 0], W[..., 1, 2] = v[..., 2], -v[..., 0]
    W[..., 2, 0], W[..., 2, 1] = -v[..., 1], v[..., 0]
    return W


def _theta_coeffs(phi: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    theta2 = np.sum(phi * phi, axis=-1)
    theta = np.sqrt(theta2)
    small = theta < _SMALL
    safe = np.where(small, 1.0, theta)
    return theta, small, safe


def exp(phi: np.ndarray) -> np.ndarray:
    """(..., 3) rotation vector [rad] -> (..., 3, 3) rotation matrix (Rodrigues)."""
    phi = np.asarray(phi, dtype=float)
    theta, small, safe = _theta_coeffs(phi)
    a = np.where(small, 1.0 - theta**2 / 6.0, np.sin(safe) / safe)
    b = np.where(small, 0.5 - theta**2 / 24.0, (1.0 - np.cos(safe)) / safe**2)
    W = hat(phi)
    return np.eye(3) + a[..., None, None] * W + b[..., None, None] * (W @ W)


def log(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation -> (..., 3) rotation vector with angle in [0, π] (via the quaternion, stable at π)."""
    q = matrix_to_quat_xyzw(R)
    v, w = q[..., :3], q[..., 3]
    s = np.linalg.norm(v, axis=-1)
    angle = 2.0 * np.arctan2(s, w)  # w >= 0 -> angle in [0, π]
    scale = np.where(s < 1e-12, 2.0 / np.maximum(w, 1e-300), angle / np.where(s < 1e-12, 1.0, s))
    return v * scale[..., None]


def right_jacobian(phi: np.ndarray) -> np.ndarray:
    """(..., 3) -> (..., 3, 3) right Jacobian J_r(φ): Exp(φ + δ) ≈ Exp(φ) Exp(J_r(φ) δ)."""
    phi = np.asarray(phi, dtype=float)
    theta, small, safe = _theta_coeffs(phi)
    a = np.where(small, 0.5 - theta**2 / 24.0, (1.0 - np.cos(safe)) / safe**2)
    b = np.where(small, 1.0 / 6.0 - theta**2 / 120.0, (safe - np.sin(safe)) / safe**3)
    W = hat(phi)
    return np.eye(3) - a[..., None, None] * W + b[..., None, None] * (W @ W)


def right_jacobian_inv(phi: np.ndarray) -> np.ndarray:
    """(..., 3) -> (..., 3, 3) inverse of the right Jacobian (angles below π)."""
    phi = np.asarray(phi, dtype=float)
    theta, small, safe = _theta_coeffs(phi)
    c = np.where(small, 1.0 / 12.0 + theta**2 / 720.0,
                 1.0 / safe**2 - (1.0 + np.cos(safe)) / (2.0 * safe * np.sin(np.where(small, 1.0, safe))))
    W = hat(phi)
    return np.eye(3) + 0.5 * W + c[..., None, None] * (W @ W)


def matrix_to_quat_xyzw(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) -> (..., 4) unit quaternion x y z w with w >= 0 (vectorised Shepperd)."""
    R = np.asarray(R, dtype=float)
    m = R.reshape(-1, 3, 3)
    tr = m[:, 0, 0] + m[:, 1, 1] + m[:, 2, 2]
    diag = np.stack([m[:, 0, 0], m[:, 1, 1], m[:, 2, 2]], axis=-1)
    case = np.where(tr > 0, 3, np.argmax(diag, axis=-1))
    q = np.empty((m.shape[0], 4))
    for k in range(4):
        sel = case == k
        if not np.any(sel):
            continue
        r = m[sel]
        if k == 3:
            s = 2.0 * np.sqrt(1.0 + tr[sel])
            q[sel] = np.stack([(r[:, 2, 1] - r[:, 1, 2]) / s, (r[:, 0, 2] - r[:, 2, 0]) / s,
                               (r[:, 1, 0] - r[:, 0, 1]) / s, 0.25 * s], axis=-1)
        elif k == 0:
            s = 2.0 * np.sqrt(np.maximum(1.0 + r[:, 0, 0] - r[:, 1, 1] - r[:, 2, 2], 1e-300))
            q[sel] = np.stack([0.25 * s, (r[:, 0, 1] + r[:, 1, 0]) / s, (r[:, 0, 2] + r[:, 2, 0]) / s,
                               (r[:, 2, 1] - r[:, 1, 2]) / s], axis=-1)
        elif k == 1:
            s = 2.0 * np.sqrt(np.maximum(1.0 + r[:, 1, 1] - r[:, 0, 0] - r[:, 2, 2], 1e-300))
            q[sel] = np.stack([(r[:, 0, 1] + r[:, 1, 0]) / s, 0.25 * s, (r[:, 1, 2] + r[:, 2, 1]) / s,
                               (r[:, 0, 2] - r[:, 2, 0]) / s], axis=-1)
        else:
            s = 2.0 * np.sqrt(np.maximum(1.0 + r[:, 2, 2] - r[:, 0, 0] - r[:, 1, 1], 1e-300))
            q[sel] = np.stack([(r[:, 0, 2] + r[:, 2, 0]) / s, (r[:, 1, 2] + r[:, 2, 1]) / s, 0.25 * s,
                               (r[:, 1, 0] - r[:, 0, 1]) / s], axis=-1)
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    q = np.where(q[:, 3:4] < 0, -q, q)
    return q.reshape((*R.shape[:-2], 4))


def rot_x(a: np.ndarray) -> np.ndarray:
    """(...,) angle [rad] -> (..., 3, 3) rotation about x."""
    a = np.asarray(a, dtype=float)
    c, s = np.cos(a), np.sin(a)
    R = np.zeros((*a.shape, 3, 3))
    R[..., 0, 0] = 1.0
    R[..., 1, 1], R[..., 1, 2], R[..., 2, 1], R[..., 2, 2] = c, -s, s, c
    return R


def rot_y(a: np.ndarray) -> np.ndarray:
    """(...,) angle [rad] -> (..., 3, 3) rotation about y."""
    a = np.asarray(a, dtype=float)
    c, s = np.cos(a), np.sin(a)
    R = np.zeros((*a.shape, 3, 3))
    R[..., 1, 1] = 1.0
    R[..., 0, 0], R[..., 0, 2], R[..., 2, 0], R[..., 2, 2] = c, s, -s, c
    return R


def rot_z(a: np.ndarray) -> np.ndarray:
    """(...,) angle [rad] -> (..., 3, 3) rotation about z."""
    a = np.asarray(a, dtype=float)
    c, s = np.cos(a), np.sin(a)
    R = np.zeros((*a.shape, 3, 3))
    R[..., 2, 2] = 1.0
    R[..., 0, 0], R[..., 0, 1], R[..., 1, 0], R[..., 1, 1] = c, -s, s, c
    return R
