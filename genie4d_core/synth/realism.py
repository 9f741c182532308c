"""Camera realism applied to a rendered float image: motion blur, auto-exposure gain changes, Gaussian sensor noise,
then quantisation to uint8. Deterministic under the seed (noise is drawn from ``default_rng([seed, 0x401, frame])``).
Lens distortion is not here: the renderer produces the distorted image directly (see ``render``).
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class RealismOptions:
    """Which effects to apply and how strongly."""

    seed: int
    """Sequence seed (noise and exposure phases derive from it)."""
    exposure_variation: float = 0.0
    """Relative amplitude of the slow exposure gain oscillation (0 = off)."""
    motion_blur: bool = False
    """Blur along the image motion during the exposure."""
    exposure_time_s: float = 0.005
    """Exposure time [s] (length of the blur)."""
    noise_sigma_dn: float = 0.0
    """Std. dev. of additive Gaussian noise [DN] (0 = off)."""


def exposure_gain(t_s: float, seed: int, amplitude: float) -> float:
    """Smooth auto-exposure gain at t_s: 1 + amplitude · (0.6 sin(2πt/6.3 + φ1) + 0.4 sin(2πt/2.3 + φ2))."""
    if amplitude <= 0.0:
        return 1.0
    phi = np.random.default_rng([int(seed), 0xE59]).uniform(0.0, 2.0 * np.pi, size=2)
    return float(1.0 + amplitude * (0.6 * np.sin(2 * np.pi * t_s / 6.3 + phi[0])
                                    + 0.4 * np.sin(2 * np.pi * t_s / 2.3 + phi[1])))


def image_motion_px(fx: float, fy: float, omega_cam_radps: np.ndarray, v_cam_mps: np.ndarray, depth_m: float,
                    exposure_time_s: float) -> np.ndarray:
    """(2,) image motion [px] of the image centre during the exposure, for a static point at ``depth_m``
    (camera angular velocity and velocity in the optical frame)."""
    wx, wy, _ = (float(v) for v in omega_cam_radps)
    vx, vy, _ = (float(v) for v in v_cam_mps)
    inv_z = 1.0 / max(depth_m, 0.1)
    return np.array([fx * (-wy - vx * inv_z), fy * (wx - vy * inv_z)]) * exposure_time_s


def blur_kernel(motion_px: np.ndarray) -> np.ndarray | None:
    """Normalised line kernel along ``motion_px`` (None when the motion is under half a pixel)."""
    length = float(np.hypot(*motion_px))
    if length < 0.5:
        return None
    half = int(np.ceil(length / 2.0))
    k = np.zeros((2 * half + 1, 2 * half + 1), np.float32)
    steps = max(int(np.ceil(length * 4)), 2)
    for s in np.linspace(-0.5, 0.5, steps):  # sub-pixel sampled segment, bilinear splat
        x, y = half + s * motion_px[0], half + s * motion_px[1]
        x0, y0 = int(np.floor(x)), int(np.floor(y))
        fx, fy = x - x0, y - y0
        for dx, dy, w in ((0, 0, (1 - fx) * (1 - fy)), (1, 0, fx * (1 - fy)), (0, 1, (1 - fx) * fy), (1, 1, fx * fy)):
            if 0 <= x0 + dx < k.shape[1] and 0 <= y0 + dy < k.shape[0]:
                k[y0 + dy, x0 + dx] += w
    return k / k.sum()


def apply_realism(image: np.ndarray, *, frame_index: int, t_s: float, motion_px: np.ndarray,
                  options: RealismOptions) -> np.ndarray:
    """float32 DN image (H, W) or (H, W, 3) -> uint8 with blur, gain and noise as the options say."""
    img = image
    if options.motion_blur:
        k = blur_kernel(motion_px)
        if k is not None:
            img = cv2.filter2D(img, -1, k, borderType=cv2.BORDER_REPLICATE)
    gain = exposure_gain(t_s, options.seed, options.exposure_variation)
    if gain != 1.0:
        img = img * np.float32(gain)
    if options.noise_sigma_dn > 0.0:
        rng = np.random.default_rng([int(options.seed), 0x401, int(frame_index)])
        noise = rng.standard_normal(img.shape, dtype=np.float32)
        noise *= np.float32(options.noise_sigma_dn)
        img = img + noise
    out = np.clip(img + np.float32(0.5), 0.0, 255.0)
    return out.astype(np.uint8)
