"""Pinhole + radial-tangential camera maths for synthesis: projection, undistortion and per-pixel ray tables.

Frames: points ``p_cam_m`` are in the OpenCV optical frame (x right, y down, z forward). Pixel (col, row) has its
centre at integer coordinates (u = col, v = row). Radtan (OpenCV / ROS plumb_bob) coefficients are k1 k2 p1 p2 [k3]
and act on normalised coordinates (x, y) = (X/Z, Y/Z).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from genie4d_core.types import CameraModel


def _coeffs(camera: CameraModel) -> tuple[float, float, float, float, float]:
    if camera.distortion_model in ("none", "") or not camera.distortion:
        return 0.0, 0.0, 0.0, 0.0, 0.0
    if camera.distortion_model not in ("radtan", "plumb_bob"):
        raise ValueError(f"unsupported distortion model {camera.distortion_model!r} (expected 'none' or 'radtan')")
    d = [float(c) for c in camera.distortion] + [0.0] * 5
    return d[0], d[1], d[2], d[3], d[4]


def distort_normalized(x: np.ndarray, y: np.ndarray, coeffs: tuple[float, ...]) -> tuple[np.ndarray, np.ndarray]:
    """Undistorted normalised (x, y) -> distorted normalised coordinates (radtan)."""
    k1, k2, p1, p2, k3 = (list(coeffs) + [0.0] * 5)[:5]
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    return xd, yd


def undistort_normalized(xd: np.ndarray, yd: np.ndarray, coeffs: tuple[float, ...], iterations: int = 12
                         ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Distorted -> undistorted normalised coordinates (Newton on the 2×2 radtan Jacobian).
    Returns (x, y, residual) with residual the distorted-space error of the solution."""
    k1, k2, p1, p2, k3 = (list(coeffs) + [0.0] * 5)[:5]
    xd = np.asarray(xd, dtype=float)
    yd = np.asarray(yd, dtype=float)
    x, y = xd.copy(), yd.copy()
    for _ in range(iterations):
        r2 = x * x + y * y
        radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        dradial = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2)  # d radial / d r2
        fx = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x) - xd
        fy = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y - yd
        j11 = radial + 2.0 * x * x * dradial + 2.0 * p1 * y + 6.0 * p2 * x
        j12 = 2.0 * x * y * dradial + 2.0 * p1 * x + 2.0 * p2 * y
        j21 = 2.0 * x * y * dradial + 2.0 * p1 * x + 2.0 * p2 * y
        j22 = radial + 2.0 * y * y * dradial + 6.0 * p1 * y + 2.0 * p2 * x
        det = j11 * j22 - j12 * j21
        det = np.where(np.abs(det) < 1e-12, 1e-12, det)
        x = x - (j22 * fx - j12 * fy) / det
        y = y - (-j21 * fx + j11 * fy) / det
    ex, ey = distort_normalized(x, y, coeffs)
    return x, y, np.hypot(ex - xd, ey - yd)


def project_points(camera: CameraModel, p_cam_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) points in the optical frame -> ((N, 2) pixel coordinates (u, v) with distortion, (N,) depth z [m]).
    Points with z <= 0 get NaN pixels."""
    p = np.asarray(p_cam_m, dtype=float)
    z = p[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        x = np.where(z > 0, p[:, 0] / z, np.nan)
        y = np.where(z > 0, p[:, 1] / z, np.nan)
    xd, yd = distort_normalized(x, y, _coeffs(camera))
    return np.stack([camera.fx * xd + camera.cx, camera.fy * yd + camera.cy], axis=-1), z


@dataclass(frozen=True, eq=False)
class RayTable:
    """One camera ray per pixel: ray(row, col) = (x[row, col], y[row, col], 1) in the optical frame (z = 1, so a hit
    at ray parameter t has depth z = t). Column/row bounds let a caster restrict a primitive to a pixel window."""

    width: int
    """Image width [px]."""
    height: int
    """Image height [px]."""
    x: np.ndarray
    """(H, W) float32 normalised x of each pixel's ray (NaN where the lens model has no ray)."""
    y: np.ndarray
    """(H, W) float32 normalised y."""
    separable: bool
    """True for a pinhole table: x depends on the column only, y on the row only (x_cols, y_rows)."""
    x_cols: np.ndarray
    """(W,) float32 x per column (pinhole only; else the column's mean)."""
    y_rows: np.ndarray
    """(H,) float32 y per row (pinhole only; else the row's mean)."""
    col_x_lo: np.ndarray
    """(W,) non-decreasing lower bound of x over the column's pixels."""
    col_x_hi: np.ndarray
    """(W,) non-decreasing upper bound of x over the column's pixels."""
    row_y_lo: np.ndarray
    """(H,) non-decreasing lower bound of y over the row's pixels."""
    row_y_hi: np.ndarray
    """(H,) non-decreasing upper bound of y over the row's pixels."""

    def window(self, xmin: float, xmax: float, ymin: float, ymax: float) -> tuple[int, int, int, int]:
        """Pixel window (r0, r1, c0, c1), end exclusive, holding every pixel whose ray lies in the given bounds."""
        c0 = int(np.searchsorted(self.col_x_hi, xmin, side="left"))
        c1 = int(np.searchsorted(self.col_x_lo, xmax, side="right"))
        r0 = int(np.searchsorted(self.row_y_hi, ymin, side="left"))
        r1 = int(np.searchsorted(self.row_y_lo, ymax, side="right"))
        return r0, r1, c0, c1


def _monotone_bounds(lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Conservative non-decreasing bounds: lo shrinks from the right, hi grows from the left."""
    lo = np.minimum.accumulate(lo[::-1])[::-1]
    hi = np.maximum.accumulate(hi)
    return lo.astype(np.float64), hi.astype(np.float64)


def pinhole_rays(width: int, height: int, fx: float, fy: float, cx: float, cy: float) -> RayTable:
    """Ray table of an ideal pinhole camera."""
    xc = ((np.arange(width) - cx) / fx).astype(np.float32)
    yr = ((np.arange(height) - cy) / fy).astype(np.float32)
    X = np.ascontiguousarray(np.broadcast_to(xc[None, :], (height, width)))
    Y = np.ascontiguousarray(np.broadcast_to(yr[:, None], (height, width)))
    return RayTable(width, height, X, Y, True, xc, yr, xc.astype(np.float64), xc.astype(np.float64),
                    yr.astype(np.float64), yr.astype(np.float64))


def camera_rays(camera: CameraModel) -> RayTable:
    """Ray table of ``camera`` (exact per-pixel undistortion when it has radtan distortion)."""
    coeffs = _coeffs(camera)
    if not any(coeffs):
        return pinhole_rays(camera.width, camera.height, camera.fx, camera.fy, camera.cx, camera.cy)
    v, u = np.mgrid[0:camera.height, 0:camera.width].astype(float)
    x, y, res = undistort_normalized((u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy, coeffs)
    bad = ~(res < 1e-9)
    x[bad], y[bad] = np.nan, np.nan
    X, Y = x.astype(np.float32), y.astype(np.float32)
    clo, chi = _monotone_bounds(np.nanmin(x, axis=0), np.nanmax(x, axis=0))
    rlo, rhi = _monotone_bounds(np.nanmin(y, axis=1), np.nanmax(y, axis=1))
    return RayTable(camera.width, camera.height, X, Y, False, np.nanmean(X, axis=0), np.nanmean(Y, axis=1),
                    clo, chi, rlo, rhi)
