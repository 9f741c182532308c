"""Pure-torch dense reference renderer: the test oracle of ``rasterizer.render``.

No tiles, no radius culling: every pixel composites every Gaussian in front of the camera, in global depth order,
with the same α rule (clamp 0.99, skip < 1/255, stop below transmittance 1e-4). The projection is written
independently (explicit 3D→2D Jacobian of the perspective map, ``torch.linalg.inv`` for the conic), so that the oracle
checks the fast path's projection too. Cost O(H·W·N): tiny scenes only.
"""
from __future__ import annotations

import torch

from genie4d_core.slam.gaussians.model import GaussianModel, quat_wxyz_to_rotmat
from genie4d_core.slam.gaussians.rasterizer import ALPHA_MAX, ALPHA_MIN, T_MIN, RasterConfig


def render_reference(model: GaussianModel, T_cam_world: torch.Tensor, K: torch.Tensor, width: int, height: int,
                     config: RasterConfig | None = None, background: torch.Tensor | None = None
                     ) -> dict[str, torch.Tensor]:
    """Dense render. Returns ``color`` (H, W, 3), ``depth`` (H, W) alpha-normalised z, ``alpha`` (H, W),
    ``normal`` (H, W, 3), ``depth_median`` (H, W) — the same quantities as :class:`~.rasterizer.RenderOutput`."""
    config = config or RasterConfig()
    dt = model.means.dtype
    T = T_cam_world.to(dt)
    K = K.to(dt)
    R, t = T[:3, :3], T[:3, 3]
    p = model.means @ R.T + t  # (N, 3)
    front = p[:, 2] > config.near_m
    p, idx = p[front], torch.nonzero(front).squeeze(1)
    Rg = quat_wxyz_to_rotmat(model.quats_wxyz[idx])
    S = torch.diag_embed(torch.exp(model.log_scales[idx]))
    Sigma_cam = R @ Rg @ S @ S @ Rg.transpose(1, 2) @ R.T
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    x, y, z = p.unbind(-1)
    lim_x = config.fov_clamp * (0.5 * width / fx)
    lim_y = config.fov_clamp * (0.5 * height / fy)
    xc = (x / z).clamp(-lim_x, lim_x) * z
    yc = (y / z).clamp(-lim_y, lim_y) * z
    J = torch.zeros(p.shape[0], 2, 3, dtype=dt)
    J[:, 0, 0] = fx / z
    J[:, 0, 2] = -fx * xc / z ** 2
    J[:, 1, 1] = fy / z
    J[:, 1, 2] = -fy * yc / z ** 2
    cov2 = J @ Sigma_cam @ J.transpose(1, 2) + config.blur_px2 * torch.eye(2, dtype=dt)
    conic = torch.linalg.inv(cov2)
    mean2 = torch.stack([fx * x / z + cx, fy * y / z + cy], -1)
    order = torch.argsort(z.detach())
    conic, mean2, z_s = conic[order], mean2[order], z[order]
    opac = torch.sigmoid(model.opacity_logits[idx])[order]
    rgb = model.rgb[idx][order]
    k_min = torch.argmin(model.log_scales.detach()[idx], dim=1)
    n_cam = (Rg[torch.arange(Rg.shape[0]), :, k_min]) @ R.T
    n_cam = torch.where(((n_cam * p).sum(-1) > 0)[:, None], -n_cam, n_cam)[order]
    vv, uu = torch.meshgrid(torch.arange(height, dtype=dt), torch.arange(width, dtype=dt), indexing="ij")
    pix = torch.stack([uu.reshape(-1), vv.reshape(-1)], -1)  # (HW, 2)
    d = pix[:, None, :] - mean2[None]  # (HW, N, 2)
    q = torch.einsum("pni,nij,pnj->pn", d, conic, d)
    alpha = (opac[None] * torch.exp(-0.5 * q)).clamp_max(ALPHA_MAX)
    alpha = torch.where(alpha >= ALPHA_MIN, alpha, torch.zeros_like(alpha))
    T_incl = torch.cumprod(1 - alpha, dim=1)
    T_excl = torch.cat([torch.ones_like(T_incl[:, :1]), T_incl[:, :-1]], 1)
    w = alpha * T_excl * (T_incl.detach() >= T_MIN).to(dt)
    acc = w.sum(1)
    bg = torch.zeros(3, dtype=dt) if background is None else background.to(dt)
    color = w @ rgb + (1 - acc)[:, None] * bg
    zsum = w @ z_s
    depth = torch.where(acc > 1e-6, zsum / acc.clamp_min(1e-6), torch.zeros_like(acc))
    normal = w @ n_cam
    # Median depth: z of the first Gaussian after which less than half the light passes (a loop, not an argmax).
    depth_median = torch.zeros(height * width, dtype=dt)
    T_np = T_incl.detach()
    for i in range(T_np.shape[0]):
        crossed = torch.nonzero(T_np[i] < 0.5)
        if crossed.numel():
            depth_median[i] = z_s.detach()[crossed[0, 0]]
    return {"color": color.reshape(height, width, 3), "depth": depth.reshape(height, width),
            "alpha": acc.reshape(height, width), "normal": normal.reshape(height, width, 3),
            "depth_median": depth_median.reshape(height, width)}
