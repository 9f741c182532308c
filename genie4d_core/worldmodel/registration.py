"""Rigid motion of one object between two observations of its points, without point correspondences.

A perception stage sees each object as the pixels of its visible side: two observations hold different points (the
view, occlusions and the image border change), so their centroids and principal axes move even when the object
stands still. :func:`register_yaw` estimates the motion the object made (a yaw about the world's vertical axis and a
3D translation, the motions of walkers and cyclists on the ground) by trimmed point-to-point ICP, so the world model
can see the newest points moved back to the previous step: the same points at both steps, as in training.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from genie4d_core.errors import ConfigError
from genie4d_core.worldmodel.data import rotate_yaw


@dataclass(frozen=True)
class YawMotion:
    """``dst ≈ R_z(yaw_rad) · src + t_m`` (world axes, z up)."""

    yaw_rad: float
    t_m: np.ndarray
    """(3,) translation [m]."""
    rms_m: float
    """RMS distance of the last iteration's kept (trimmed) nearest-neighbour pairs [m]."""

    def apply(self, points: np.ndarray) -> np.ndarray:
        """(n, 3) -> (n, 3) points moved by this motion."""
        return rotate_yaw(points, self.yaw_rad) + self.t_m

    def inverse_apply(self, points: np.ndarray) -> np.ndarray:
        """(n, 3) -> (n, 3) points moved by the inverse motion."""
        return rotate_yaw(points - self.t_m, -self.yaw_rad)


def register_yaw(src: np.ndarray, dst: np.ndarray, iterations: int = 20, keep_fraction: float = 0.8,
                 max_yaw_rad: float = np.pi / 2) -> YawMotion:
    """Motion taking the point set ``src`` (n, 3) onto ``dst`` (m, 3) [m]: starts from the centroid shift (no
    rotation), then ``iterations`` rounds of nearest neighbours, the ``keep_fraction`` closest pairs kept (parts seen
    in one set only are not forced to match), closed-form yaw (2D Procrustes on the horizontal coordinates) and
    translation. A yaw beyond ``max_yaw_rad`` (a flipped fit of a symmetric shape, not a motion within one world-model
    step) falls back to the centroid shift."""
    from scipy.spatial import cKDTree

    src = np.asarray(src, np.float64)
    dst = np.asarray(dst, np.float64)
    if src.ndim != 2 or dst.ndim != 2 or src.shape[1] != 3 or dst.shape[1] != 3 or len(src) < 3 or len(dst) < 3:
        raise ConfigError(f"register_yaw: need two (n >= 3, 3) point sets, got {src.shape} and {dst.shape}")
    if not 0 < keep_fraction <= 1 or iterations < 1:
        raise ConfigError(f"register_yaw: keep_fraction in (0, 1] and iterations >= 1, got {keep_fraction}, "
                          f"{iterations}")
    tree = cKDTree(dst)
    shift = dst.mean(axis=0) - src.mean(axis=0)
    yaw, t = 0.0, shift
    rms = float("nan")
    for _ in range(iterations):
        d, j = tree.query(rotate_yaw(src, yaw) + t)
        keep = d <= np.quantile(d, keep_fraction)
        a, b = src[keep], dst[j[keep]]
        am, bm = a.mean(axis=0), b.mean(axis=0)
        h = (a[:, :2] - am[:2]).T @ (b[:, :2] - bm[:2])
        yaw_new = float(np.arctan2(h[0, 1] - h[1, 0], h[0, 0] + h[1, 1]))
        t_new = bm - rotate_yaw(am[None], yaw_new)[0]
        rms = float(np.sqrt(np.mean(d[keep] ** 2)))
        converged = abs(yaw_new - yaw) < 1e-5 and np.linalg.norm(t_new - t) < 1e-5
        yaw, t = yaw_new, t_new
        if converged:
            break
    if abs(yaw) > max_yaw_rad:
        return YawMotion(0.0, shift, rms)
    return YawMotion(yaw, t, rms)
