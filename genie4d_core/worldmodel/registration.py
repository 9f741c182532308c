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


def _trimmed_icp(src: np.ndarray, tree, dst: np.ndarray, yaw: float, t: np.ndarray, keep: float,
                 iterations: int) -> YawMotion:
    """Trimmed point-to-point ICP from (yaw, t); rms_m of the final pose's kept pairs."""
    for _ in range(iterations):
        d, j = tree.query(rotate_yaw(src, yaw) + t)
        kept = d <= np.quantile(d, keep)
        a, b = src[kept], dst[j[kept]]
        am, bm = a.mean(axis=0), b.mean(axis=0)
        h = (a[:, :2] - am[:2]).T @ (b[:, :2] - bm[:2])
        yaw_new = float(np.arctan2(h[0, 1] - h[1, 0], h[0, 0] + h[1, 1]))
        t_new = bm - rotate_yaw(am[None], yaw_new)[0]
        converged = abs(yaw_new - yaw) < 1e-5 and np.linalg.norm(t_new - t) < 1e-5
        yaw, t = yaw_new, t_new
        if converged:
            break
    d = np.sort(tree.query(rotate_yaw(src, yaw) + t)[0])
    return YawMotion(yaw, t, float(np.sqrt(np.mean(d[:max(3, int(keep * len(d)))] ** 2))))


def register_yaw(src: np.ndarray, dst: np.ndarray, iterations: int = 20, keep_fraction: float = 0.8,
                 max_yaw_rad: float = np.pi / 2, initial: tuple[YawMotion, ...] = ()) -> YawMotion:
    """Motion taking the point set ``src`` (n, 3) onto ``dst`` (m, 3) [m].

    Trimmed point-to-point ICP (``iterations`` rounds of nearest neighbours, the closest pairs kept, closed-form yaw
    by 2D Procrustes on the horizontal coordinates, and translation) from several starts: no motion, the centroid
    shift, and each motion of ``initial`` (e.g. the object's previous step: constant velocity). The start whose fit
    keeps the closest pairs (lowest trimmed RMS) wins. Two views of an object rarely show the same parts (the view,
    occlusions and the segmentation change), so the centroid shift alone is a poor start. The kept share is
    ``keep_fraction``, lowered to 0.9 x m / n when ``dst`` holds fewer points than ``src`` (at most that share of
    ``src`` can have a partner; never below 0.3). A yaw beyond ``max_yaw_rad`` (a flipped fit of a symmetric
    shape, not a motion within one world-model step) is not a candidate; when no start gives a yaw within it, the
    centroid shift is returned."""
    from scipy.spatial import cKDTree

    src = np.asarray(src, np.float64)
    dst = np.asarray(dst, np.float64)
    if src.ndim != 2 or dst.ndim != 2 or src.shape[1] != 3 or dst.shape[1] != 3 or len(src) < 3 or len(dst) < 3:
        raise ConfigError(f"register_yaw: need two (n >= 3, 3) point sets, got {src.shape} and {dst.shape}")
    if not 0 < keep_fraction <= 1 or iterations < 1:
        raise ConfigError(f"register_yaw: keep_fraction in (0, 1] and iterations >= 1, got {keep_fraction}, "
                          f"{iterations}")
    tree = cKDTree(dst)
    keep = min(keep_fraction, max(0.3, 0.9 * len(dst) / len(src)))
    shift = dst.mean(axis=0) - src.mean(axis=0)
    starts = [(0.0, np.zeros(3)), (0.0, shift)] + [(float(m.yaw_rad), np.asarray(m.t_m, np.float64))
                                                   for m in initial]
    fits = [_trimmed_icp(src, tree, dst, yaw, t, keep, iterations) for yaw, t in starts]
    fits = [f for f in fits if abs(f.yaw_rad) <= max_yaw_rad]
    if not fits:
        return YawMotion(0.0, shift, float("nan"))
    return min(fits, key=lambda f: f.rms_m)
