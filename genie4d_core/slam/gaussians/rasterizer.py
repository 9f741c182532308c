"""Differentiable tile-based Gaussian rasterizer on the CPU, in PyTorch (backward through autograd).

Pipeline (as 3DGS, Kerbl et al. 2023): EWA projection of each 3D covariance to a 2D image-plane covariance
(``Σ' = J W Σ Wᵀ Jᵀ + blur·I``), a per-Gaussian screen radius, binning into square tiles, a front-to-back depth sort
within each tile, and alpha compositing ``C = Σ_i c_i α_i Π_{j<i} (1 − α_j)`` with ``α = min(0.99, o·exp(−½ dᵀΣ'⁻¹d))``,
``α < 1/255`` skipped and compositing stopped once the transmittance would fall below ``1e-4``. The radius is the one at
which ``α`` falls below 1/255, so the tiled result equals the dense reference (``reference.py``) up to rounding.

The tile loop is vectorised: tiles are grouped by their number of Gaussians and composited in padded
(tiles, pixels, gaussians) batches whose size is bounded by ``RasterConfig.max_batch_elems``.

Pixel centres are at integer coordinates (OpenCV convention). Camera frame: optical (x right, y down, z forward).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from genie4d_core.slam.gaussians.model import GaussianModel, covariances, quat_wxyz_to_rotmat

ALPHA_MIN = 1.0 / 255.0
ALPHA_MAX = 0.99
T_MIN = 1e-4


@dataclass(frozen=True)
class RasterConfig:
    """Rasterizer settings."""

    tile_px: int = 4
    """Side of a square tile [px]. With ``max_batch_elems`` below, a render + backward of the synthetic EuRoC map
    on one thread: 17 ms at 94x60 (2.6k Gaussians) and 78 ms at 188x120 (11k), against 43 and 162 ms with 8 px
    tiles in 2M-element batches (tiles are padded to the largest Gaussian count of their batch: smaller tiles and
    batches pad less)."""
    near_m: float = 0.05
    """Gaussians with camera z below this are culled [m]."""
    blur_px2: float = 0.3
    """Isotropic 2D covariance added after projection (anti-aliasing low-pass, as 3DGS) [px²]."""
    max_batch_elems: int = 150_000
    """Upper bound on tiles × pixels × Gaussians composited in one batch (bounds memory; tiles are batched in order
    of their Gaussian count, so smaller batches hold tiles of more even counts)."""
    fov_clamp: float = 1.3
    """Jacobian evaluated at x/z, y/z clamped to this multiple of the half field of view (3DGS stability guard)."""


@dataclass
class RenderOutput:
    """One render. H, W: image size; C: colour channels (3)."""

    color: torch.Tensor
    """(H, W, 3) composited colour over the background."""
    depth: torch.Tensor
    """(H, W) alpha-normalised expected camera z [m] (0 where nothing was hit)."""
    alpha: torch.Tensor
    """(H, W) accumulated opacity 1 − T_final."""
    normal: torch.Tensor
    """(H, W, 3) composited unit-ish normal in the camera frame (not normalised; length ≈ alpha)."""
    means2d: torch.Tensor
    """(N, 2) projected centres [px] (grad retained: used for densification statistics)."""
    radii: torch.Tensor
    """(N,) screen radius [px]; 0 = culled / not visible."""
    depth_median: torch.Tensor | None = None
    """(H, W) median depth [m]: camera z of the Gaussian at which the transmittance first falls below 0.5 (0 where
    the accumulated opacity stays below 0.5); only with ``render(..., median_depth=True)``, not differentiable.
    Unlike the expected depth it does not blend a silhouette's front and back surfaces into a depth neither has."""


@dataclass
class Projection:
    """Per-Gaussian screen-space quantities (N Gaussians)."""

    means2d: torch.Tensor  # (N, 2) [px]
    conics: torch.Tensor  # (N, 3) inverse 2D covariance (a, b, c): [[a, b], [b, c]]
    depths: torch.Tensor  # (N,) camera z [m]
    radii: torch.Tensor  # (N,) [px], 0 when culled
    normals_cam: torch.Tensor  # (N, 3) shortest-axis direction facing the camera


def project(model: GaussianModel, T_cam_world: torch.Tensor, K: torch.Tensor, width: int, height: int,
            config: RasterConfig) -> Projection:
    """EWA projection of every Gaussian. T_cam_world: (4, 4) world-to-camera; K: (3, 3) pinhole intrinsics."""
    dt = model.means.dtype
    T = T_cam_world.to(dt)
    K = K.to(dt)
    R, t = T[:3, :3], T[:3, 3]
    p = model.means @ R.T + t
    x, y, z = p.unbind(-1)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    valid = z > config.near_m
    zs = torch.where(valid, z, torch.ones_like(z))
    lim_x = config.fov_clamp * (0.5 * width / fx)
    lim_y = config.fov_clamp * (0.5 * height / fy)
    tx = (x / zs).clamp(-lim_x, lim_x) * zs
    ty = (y / zs).clamp(-lim_y, lim_y) * zs
    zero = torch.zeros_like(zs)
    J = torch.stack([fx / zs, zero, -fx * tx / zs ** 2, zero, fy / zs, -fy * ty / zs ** 2], -1).reshape(-1, 2, 3)
    Sigma = covariances(model.quats_wxyz, model.log_scales)
    M = J @ R
    cov2 = M @ Sigma @ M.transpose(1, 2)
    a = cov2[:, 0, 0] + config.blur_px2
    b = cov2[:, 0, 1]
    c = cov2[:, 1, 1] + config.blur_px2
    det = a * c - b * b
    valid = valid & (det > 0)
    det_s = torch.where(valid, det, torch.ones_like(det))
    conics = torch.stack([c / det_s, -b / det_s, a / det_s], -1)
    means2d = torch.stack([fx * x / zs + cx, fy * y / zs + cy], -1)
    opac = model.opacities
    with torch.no_grad():
        mid = 0.5 * (a + c)
        lam = mid + torch.sqrt((mid * mid - det).clamp_min(0.1))
        reach = torch.log((255.0 * opac).clamp_min(1.0))
        radii = torch.sqrt(2.0 * reach * lam.clamp_min(0.0))
        valid = valid & (opac > ALPHA_MIN) & torch.isfinite(radii)
        m = means2d.detach()
        on_screen = (m[:, 0] + radii > -0.5) & (m[:, 0] - radii < width - 0.5) & \
                    (m[:, 1] + radii > -0.5) & (m[:, 1] - radii < height - 0.5)
        radii = torch.where(valid & on_screen, radii, torch.zeros_like(radii))
    Rg = quat_wxyz_to_rotmat(model.quats_wxyz)
    idx = torch.argmin(model.log_scales.detach(), dim=1)
    n_world = torch.gather(Rg, 2, idx[:, None, None].expand(-1, 3, 1))[..., 0]
    n_cam = n_world @ R.T
    sign = torch.where((n_cam * p).sum(-1) > 0, -1.0, 1.0).to(dt)
    return Projection(means2d, conics, zs, radii, n_cam * sign[:, None])


def _tile_pairs(proj: Projection, n_tx: int, n_ty: int, tile: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(tile id, gaussian id) pairs, sorted by tile then depth (front to back)."""
    vis = torch.nonzero(proj.radii > 0).squeeze(1)
    if vis.numel() == 0:
        e = torch.zeros(0, dtype=torch.long)
        return e, e
    m = proj.means2d.detach()[vis]
    r = proj.radii[vis]
    # Pixel centre u covers [u - 0.5, u + 0.5); tile k covers pixel columns [k*tile, (k+1)*tile).
    x0 = ((m[:, 0] - r + 0.5) / tile).floor().clamp(0, n_tx - 1).long()
    x1 = ((m[:, 0] + r + 0.5) / tile).floor().clamp(0, n_tx - 1).long()
    y0 = ((m[:, 1] - r + 0.5) / tile).floor().clamp(0, n_ty - 1).long()
    y1 = ((m[:, 1] + r + 0.5) / tile).floor().clamp(0, n_ty - 1).long()
    nx, ny = x1 - x0 + 1, y1 - y0 + 1
    counts = nx * ny
    gid = torch.repeat_interleave(vis, counts)
    start = torch.cumsum(counts, 0) - counts
    k = torch.arange(int(counts.sum())) - torch.repeat_interleave(start, counts)
    nxr = torch.repeat_interleave(nx, counts)
    tx = torch.repeat_interleave(x0, counts) + k % nxr
    ty = torch.repeat_interleave(y0, counts) + torch.div(k, nxr, rounding_mode="floor")
    tid = ty * n_tx + tx
    depth_rank = torch.empty(proj.depths.shape[0], dtype=torch.long)
    order = torch.argsort(proj.depths.detach())
    depth_rank[order] = torch.arange(order.numel())
    key = tid * proj.depths.shape[0] + depth_rank[gid]
    srt = torch.argsort(key)
    return tid[srt], gid[srt]


def _take(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """``x[idx]`` for an integer index with repeats (a Gaussian in many tiles), by ``index_select``: its backward
    sums the repeats with ``index_add_``, in a fixed order, where ``x[idx]``'s (``index_put_(accumulate=True)``) adds
    them from several threads in any order on the CPU — two runs of the same map then differ in the last bits, and
    the optimisation carries that into visibly different maps."""
    return x.index_select(0, idx.reshape(-1)).reshape(*idx.shape, *x.shape[1:])


class _TileComposite(torch.autograd.Function):
    """Alpha compositing of a padded batch of tiles with a hand-written backward (the 3DGS gradient, vectorised).

    Inputs: pix (Tc, P, 2) pixel centres; mean (Tc, K, 2); conic (Tc, K, 3); opac (Tc, K) (0 on padding);
    feats (Tc, K, C); median_col: index of the feature (camera z) whose median is wanted, or -1. Outputs
    (Tc, P, C + 1): composited features and the accumulated alpha; (Tc, P) that feature of the Gaussian at which the
    transmittance first falls below 0.5 (0 where it never does; an empty tensor for median_col -1; no gradient).
    Autograd through the (Tc, P, K) intermediates costs ~5x more time and memory on the CPU, hence the explicit
    backward (checked against autograd on the reference renderer and by finite differences in the tests). The
    exponent of every (pixel, Gaussian) pair is one batched matmul of a per-pixel quadratic basis with per-Gaussian
    coefficients, and its gradients are moments of the same basis (another matmul); the forward keeps alpha,
    transmittance and weights for the backward when a gradient is needed (2x faster than recomputing them with
    element-wise offsets, and less peak memory than the element-wise version's temporaries)."""

    @staticmethod
    def _basis(pix, mean, conic):
        """The exponent as a quadratic form in the pixel coordinates, so one batched matmul evaluates it for every
        (pixel, Gaussian) pair: power = B @ coef with B = [1, u, v, u², uv, v²] (Tc, P, 6) and coef (Tc, 6, K).
        Coordinates are relative to each tile's first pixel (small numbers: no float32 cancellation)."""
        ref = pix[:, :1, :]
        u, v = (pix - ref).unbind(-1)  # (Tc, P)
        mx, my = (mean - ref).unbind(-1)  # (Tc, K)
        a, b, c = conic.unbind(-1)
        B = torch.stack([torch.ones_like(u), u, v, u * u, u * v, v * v], -1)
        coef = torch.stack([-0.5 * a * mx * mx - 0.5 * c * my * my - b * mx * my, a * mx + b * my, c * my + b * mx,
                            -0.5 * a, -b, -0.5 * c], 1)
        return B, coef, mx, my

    @staticmethod
    def _alpha(B, coef, opac):
        g = torch.exp(torch.bmm(B, coef).clamp_max_(0.0))  # (Tc, P, K)
        raw = opac[:, None, :] * g
        alpha = raw.clamp_max(ALPHA_MAX)
        live = alpha >= ALPHA_MIN
        alpha = alpha * live
        return alpha, live & (raw < ALPHA_MAX), g

    @staticmethod
    def forward(ctx, pix, mean, conic, opac, feats, median_col):
        B, coef, mx, my = _TileComposite._basis(pix, mean, conic)
        alpha, free, g = _TileComposite._alpha(B, coef, opac)
        T_incl = torch.cumprod(1.0 - alpha, dim=-1)
        median = feats.new_zeros(0)
        if median_col >= 0:
            below = T_incl < 0.5
            first = torch.argmax(below.to(torch.uint8), dim=-1)  # first index at which it holds (0 if never)
            median = torch.gather(feats[..., median_col], 1, first) * below.any(-1)
        ctx.mark_non_differentiable(median)
        T_excl = torch.cat([torch.ones_like(T_incl[..., :1]), T_incl[..., :-1]], dim=-1)
        keep = T_incl >= T_MIN  # 3DGS early termination
        w = alpha * T_excl * keep
        if any(ctx.needs_input_grad):  # keep the (Tc, P, K) intermediates: cheaper than computing them again
            ctx.save_for_backward(conic, opac, feats, B, mx, my, alpha, free, g, T_excl, keep, w)
        return torch.cat([torch.bmm(w, feats), w.sum(-1, keepdim=True)], -1), median

    @staticmethod
    def backward(ctx, grad_out, _grad_median):
        conic, opac, feats, B, mx, my, alpha, free, g, T_excl, keep, w = ctx.saved_tensors
        one_minus = 1.0 - alpha
        C = feats.shape[-1]
        g_feat, g_acc = grad_out[..., :C], grad_out[..., C:]
        grad_feats = torch.bmm(w.transpose(1, 2), g_feat)
        cg = torch.bmm(g_feat, feats.transpose(1, 2)) + g_acc  # (Tc, P, K): (c_k · g) incl. the alpha channel
        wc = w * cg
        csum = wc.cumsum(-1)
        suffix = csum[..., -1:] - csum  # Σ_{j>k} w_j (c_j · g)
        d_alpha = keep * T_excl * cg - suffix / one_minus
        d_raw = d_alpha * free  # d alpha / d (o·g) = 1 where neither clamped nor skipped
        d_raw_g = d_raw * g
        grad_opac = d_raw_g.sum(1)
        d_power = d_raw_g * opac[:, None, :]
        # Σ_p d_power · {1, u, v, u², uv, v²} by one batched matmul, then the moments about each Gaussian's mean:
        # S_x = Σ d dx, S_xx = Σ d dx², ... with dx = u − mx (tile-relative), as the exponent's derivatives need.
        M1, Mu, Mv, Muu, Muv, Mvv = torch.bmm(B.transpose(1, 2), d_power).unbind(1)  # (Tc, K) each
        S_x, S_y = Mu - mx * M1, Mv - my * M1
        S_xx = Muu - 2 * mx * Mu + mx * mx * M1
        S_xy = Muv - mx * Mv - my * Mu + mx * my * M1
        S_yy = Mvv - 2 * my * Mv + my * my * M1
        a, b, c = conic.unbind(-1)
        grad_conic = torch.stack([-0.5 * S_xx, -S_xy, -0.5 * S_yy], -1)
        grad_mean = torch.stack([a * S_x + b * S_y, b * S_x + c * S_y], -1)
        return None, grad_mean, grad_conic, grad_opac, grad_feats, None


def render(model: GaussianModel, T_cam_world: torch.Tensor, K: torch.Tensor, width: int, height: int,
           config: RasterConfig | None = None, background: torch.Tensor | None = None,
           opacity_scale: torch.Tensor | None = None, median_depth: bool = False) -> RenderOutput:
    """Render colour, depth, alpha and normals of ``model`` seen from ``T_cam_world`` (4, 4) with intrinsics K (3, 3)
    at width × height. background: (3,) colour behind the Gaussians (default black); opacity_scale: (N,) factor in
    [0, 1] on each Gaussian's opacity (e.g. a time-dependent visibility; default 1); median_depth: also render
    ``RenderOutput.depth_median``. Differentiable w.r.t. every model parameter (and T_cam_world if it requires
    grad), except the median depth."""
    config = config or RasterConfig()
    dt = model.means.dtype
    proj = project(model, T_cam_world, K, width, height, config)
    proj.means2d.retain_grad() if proj.means2d.requires_grad else None
    tile = config.tile_px
    n_tx, n_ty = math.ceil(width / tile), math.ceil(height / tile)
    tid, gid = _tile_pairs(proj, n_tx, n_ty, tile)
    # Features composited together: rgb (3), z (1), normal (3).
    feats = torch.cat([model.rgb, proj.depths[:, None], proj.normals_cam], dim=1)
    C = feats.shape[1]
    P = tile * tile
    out = torch.zeros(n_ty * n_tx, P, C + 1, dtype=dt)
    med = torch.zeros(n_ty * n_tx, P, dtype=dt) if median_depth else None  # only on request: off the training path
    median_col = 3 if median_depth else -1  # feats column 3: camera z
    if tid.numel() > 0:
        tiles, counts = torch.unique_consecutive(tid, return_counts=True)
        starts = torch.cumsum(counts, 0) - counts
        order = torch.argsort(counts)
        py, px = torch.meshgrid(torch.arange(tile, dtype=dt), torch.arange(tile, dtype=dt), indexing="ij")
        local = torch.stack([px.reshape(-1), py.reshape(-1)], -1)  # (P, 2)
        opac_all = model.opacities if opacity_scale is None else model.opacities * opacity_scale.to(dt)
        results, medians, tile_ids = [], [], []
        i = 0
        n_t = int(order.numel())
        cnt_sorted = counts[order]
        while i < n_t:
            kmax_first = int(cnt_sorted[i])
            per = max(1, config.max_batch_elems // (P * max(kmax_first, 1)))
            j = min(n_t, i + per)
            # Shrink the batch so that its largest tile (the last, counts sorted) still fits the budget.
            while j - i > 1 and (j - i) * P * int(cnt_sorted[j - 1]) > config.max_batch_elems:
                j = i + max(1, (j - i) // 2)
            sel = order[i:j]
            kmax = int(cnt_sorted[j - 1])
            ar = torch.arange(kmax)
            pos = starts[sel][:, None] + ar[None, :]
            pad = ar[None, :] >= counts[sel][:, None]
            g = gid[pos.clamp_max(gid.numel() - 1)]
            g = torch.where(pad, torch.zeros_like(g), g)
            t_sel = tiles[sel]
            origin = torch.stack([(t_sel % n_tx) * tile, torch.div(t_sel, n_tx, rounding_mode="floor") * tile], -1)
            pix = origin[:, None, :].to(dt) + local[None]  # (Tc, P, 2)
            op = torch.where(pad, torch.zeros_like(g, dtype=dt), _take(opac_all, g))
            res, res_med = _TileComposite.apply(pix, _take(proj.means2d, g), _take(proj.conics, g), op,
                                                _take(feats, g), median_col)
            results.append(res)
            medians.append(res_med)
            tile_ids.append(t_sel)
            i = j
        out = out.index_copy(0, torch.cat(tile_ids), torch.cat(results))
        if med is not None:
            med = med.index_copy(0, torch.cat(tile_ids), torch.cat(medians))
    img = out.reshape(n_ty, n_tx, tile, tile, C + 1).permute(0, 2, 1, 3, 4).reshape(n_ty * tile, n_tx * tile, C + 1)
    img = img[:height, :width]
    alpha_img = img[..., C]
    bg = torch.zeros(3, dtype=dt) if background is None else background.to(dt)
    color = img[..., :3] + (1.0 - alpha_img)[..., None] * bg
    depth = img[..., 3] / alpha_img.clamp_min(1e-6) * (alpha_img > 1e-6).to(dt)
    depth_median = None
    if med is not None:
        depth_median = med.reshape(n_ty, n_tx, tile, tile).permute(0, 2, 1, 3).reshape(n_ty * tile, n_tx * tile)
        depth_median = depth_median[:height, :width]
    return RenderOutput(color, depth, alpha_img, img[..., 4:7], proj.means2d, proj.radii, depth_median)
