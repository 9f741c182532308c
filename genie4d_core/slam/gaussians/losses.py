"""Mapping losses: photometric (L1 + D-SSIM), depth (L1 against a target depth, e.g. dense-BA depth) and normal
(1 − cos against normals derived from the target depth), weighted by :class:`LossConfig`."""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F  # noqa: N812


@dataclass(frozen=True)
class LossConfig:
    """Loss weights (the total is ``w_photo·photo + w_depth·depth + w_normal·normal``)."""

    w_photo: float = 1.0
    """Weight of the photometric term."""
    ssim_lambda: float = 0.2
    """Share of D-SSIM in the photometric term: (1 − λ)·L1 + λ·(1 − SSIM)/2 (3DGS uses 0.2)."""
    w_depth: float = 0.3
    """Weight of the depth L1 term [per metre of error, relative: |d − d*| / d*]."""
    w_normal: float = 0.05
    """Weight of the normal term (1 − cos between rendered and depth-derived normals)."""
    w_alpha: float = 0.05
    """Weight of the coverage term: (1 − alpha) where the target depth is valid (fills holes)."""


def _gauss_1d(size: int, sigma: float, dtype: torch.dtype) -> torch.Tensor:
    x = torch.arange(size, dtype=dtype) - (size - 1) / 2
    g = torch.exp(-x ** 2 / (2 * sigma ** 2))
    return g / g.sum()


def ssim(a: torch.Tensor, b: torch.Tensor, window: int = 11, sigma: float = 1.5) -> torch.Tensor:
    """Mean SSIM of two (H, W, C) images in [0, 1] (Gaussian window, as 3DGS). Returns a scalar."""
    C = a.shape[-1]
    x = a.permute(2, 0, 1)[None]
    y = b.permute(2, 0, 1)[None]
    g = _gauss_1d(window, sigma, a.dtype)
    wx, wy = g.view(1, 1, 1, -1).expand(C, 1, 1, window), g.view(1, 1, -1, 1).expand(C, 1, window, 1)
    pad = window // 2
    # Separable Gaussian window (two 1-D passes): the same result as the 2-D window at a fraction of the cost.
    conv = lambda t: F.conv2d(F.conv2d(t, wx, padding=(0, pad), groups=C), wy, padding=(pad, 0), groups=C)  # noqa: E731
    mx, my = conv(x), conv(y)
    sxx = conv(x * x) - mx * mx
    syy = conv(y * y) - my * my
    sxy = conv(x * y) - mx * my
    c1, c2 = 0.01 ** 2, 0.03 ** 2
    s = ((2 * mx * my + c1) * (2 * sxy + c2)) / ((mx * mx + my * my + c1) * (sxx + syy + c2))
    return s.mean()


def psnr(a: torch.Tensor | object, b: torch.Tensor | object, mask: torch.Tensor | None = None) -> float:
    """PSNR [dB] of two images in [0, 1] (any shape; optional boolean mask over the leading (H, W))."""
    a_t, b_t = torch.as_tensor(a, dtype=torch.float64), torch.as_tensor(b, dtype=torch.float64)
    err = (a_t - b_t) ** 2
    if mask is not None:
        err = err[torch.as_tensor(mask, dtype=torch.bool)]
    mse = float(err.mean()) if err.numel() else float("nan")
    return float("inf") if mse == 0 else -10.0 * math.log10(mse)


def depth_to_normals(depth: torch.Tensor, K: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Camera-frame normals of a depth map by central differences of the back-projected points.

    depth: (H, W) z [m], 0 = invalid; K: (3, 3). Returns normals (H, W, 3) (unit, facing the camera) and a validity
    mask (H, W) bool (all four neighbours valid)."""
    H, W = depth.shape
    dt = depth.dtype
    K = K.to(dt)
    v, u = torch.meshgrid(torch.arange(H, dtype=dt), torch.arange(W, dtype=dt), indexing="ij")
    P = torch.stack([(u - K[0, 2]) / K[0, 0] * depth, (v - K[1, 2]) / K[1, 1] * depth, depth], -1)
    n = torch.zeros(H, W, 3, dtype=dt)
    dx = P[1:-1, 2:] - P[1:-1, :-2]
    dy = P[2:, 1:-1] - P[:-2, 1:-1]
    c = torch.cross(dx, dy, dim=-1)
    c = c / c.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    c = torch.where(((c * P[1:-1, 1:-1]).sum(-1) > 0)[..., None], -c, c)
    n[1:-1, 1:-1] = c
    ok = depth > 0
    valid = torch.zeros(H, W, dtype=torch.bool)
    valid[1:-1, 1:-1] = ok[1:-1, 2:] & ok[1:-1, :-2] & ok[2:, 1:-1] & ok[:-2, 1:-1] & ok[1:-1, 1:-1]
    # Depth discontinuities give meaningless normals.
    rel = (depth[1:-1, 2:] - depth[1:-1, :-2]).abs() + (depth[2:, 1:-1] - depth[:-2, 1:-1]).abs()
    valid[1:-1, 1:-1] &= rel < 0.1 * depth[1:-1, 1:-1].clamp_min(1e-6)
    return n, valid


def mapping_loss(color: torch.Tensor, depth: torch.Tensor, alpha: torch.Tensor, normal: torch.Tensor,
                 target_rgb: torch.Tensor, target_depth: torch.Tensor | None, K: torch.Tensor,
                 config: LossConfig, depth_weight: torch.Tensor | None = None,
                 target_normals: tuple[torch.Tensor, torch.Tensor] | None = None) -> tuple[torch.Tensor, dict]:
    """Weighted mapping loss of one view.

    color (H, W, 3), depth (H, W) [m], alpha (H, W), normal (H, W, 3): the render; target_rgb (H, W, 3) in [0, 1];
    target_depth (H, W) [m], 0 = unknown (or None: photometric only); depth_weight (H, W) optional per-pixel
    confidence in [0, 1]; target_normals: precomputed ``depth_to_normals(target_depth, K)``.
    Returns the scalar loss and a dict of the terms (floats)."""
    l1 = (color - target_rgb).abs().mean()
    photo = (1 - config.ssim_lambda) * l1
    if config.ssim_lambda > 0:
        photo = photo + config.ssim_lambda * (1 - ssim(color, target_rgb)) / 2
    total = config.w_photo * photo
    terms = {"photo": float(photo.detach())}
    if target_depth is not None and (config.w_depth > 0 or config.w_normal > 0 or config.w_alpha > 0):
        valid = target_depth > 0
        wgt = valid.to(color.dtype) if depth_weight is None else depth_weight * valid
        denom = wgt.sum().clamp_min(1.0)
        if config.w_depth > 0:
            rel = (depth - target_depth).abs() / target_depth.clamp_min(1e-3)
            d_term = (rel * wgt * (alpha.detach() > 0.5)).sum() / denom
            total = total + config.w_depth * d_term
            terms["depth"] = float(d_term.detach())
        if config.w_alpha > 0:
            a_term = ((1 - alpha) * wgt).sum() / denom
            total = total + config.w_alpha * a_term
            terms["alpha"] = float(a_term.detach())
        if config.w_normal > 0:
            n_t, n_ok = target_normals if target_normals is not None else depth_to_normals(target_depth, K)
            m = (n_ok & (alpha.detach() > 0.5)).to(color.dtype)
            n_r = normal / normal.norm(dim=-1, keepdim=True).clamp_min(1e-6)
            n_term = ((1 - (n_r * n_t).sum(-1)) * m).sum() / m.sum().clamp_min(1.0)
            total = total + config.w_normal * n_term
            terms["normal"] = float(n_term.detach())
    terms["total"] = float(total.detach())
    return total, terms
