"""Losses: confidence-weighted 3D regression of both heads and the semantic-consistency loss (seed §3.3).

* ``conf_regression``: DUSt3R/St4RTrack-style ``mean_p c_p ||X_p - X_gt_p|| - alpha log c_p`` over valid pixels.
  With ``normalize`` both maps of a pair are divided by the mean norm of their valid points (prediction and ground
  truth separately, shared between the two heads), making the loss invariant to global scale as in DUSt3R.
* ``reprojection_loss``: pose-only self-supervision for real video (VIO poses): the reconstruction of frame j must
  reproject onto its own pixels of frame j (off by default; not used for the shipped checkpoints).
* ``semantic_consistency``: ``L_sem = mean_p (1 - cos(F_i(p), F_j(Pi(^iX^i_j(p)))))`` over the cells p of frame i's
  feature grid whose tracked point projects inside frame j; Pi projects with K after moving the point into frame
  j's camera (``T_j_i``, from VIO or ground-truth poses); F_j is sampled bilinearly. (The seed writes a sum over p;
  the mean keeps the λ weight independent of the resolution.)
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch.nn import functional as nnf

from genie4d_core.semantic4d.model import PairOutput


@dataclass(frozen=True)
class LossConfig:
    """Weights of the loss terms."""

    lambda_track: float = 1.0
    """Weight of the tracking-head regression (^iX^i_j)."""
    lambda_recon: float = 1.0
    """Weight of the reconstruction-head regression (^iX^j_j)."""
    lambda_sem: float = 0.0
    """Weight of the semantic-consistency loss L_sem (0 = off; the ablation's '+ semantic loss' row sets it > 0)."""
    alpha: float = 0.2
    """Confidence regulariser alpha in c·||X - X_gt|| - alpha·log c."""
    normalize: bool = True
    """Divide prediction and ground truth by their mean valid-point norm (scale-invariant regression)."""
    lambda_reproj: float = 0.0
    """Weight of the pose-only reprojection loss (self-supervised adaptation with VIO poses; 0 = off)."""
    reproj_huber_px: float = 2.0
    """Huber threshold of the reprojection loss [px]."""
    lambda_track_plain: float = 0.0
    """Weight of a plain (confidence-free) regression of the tracking head, ``mean_p ||X_p - X_gt_p||`` over the
    same pixels and with the same normalisation and ``dynamic_weight`` as the main term (0 = off). In the
    confidence-weighted term the optimal confidence of a pixel is alpha / error, so its gradient shrinks as its error
    grows: pixels the model gets badly wrong (moving objects) are given low confidence and stop being learned. The
    plain term keeps a gradient of constant size on every pixel."""
    dynamic_weight: float = 1.0
    """Weight of the tracking-head regression on pixels of moving objects (``dynamic_i``) relative to static ones
    (1 = all pixels alike; movers are a few percent of the pixels, so the mean regression barely sees them)."""


def _mean_norm(X: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """X [B,3,H,W], valid [B,H,W] -> [B,1,1,1] mean ||X|| over valid pixels."""
    n = X.norm(dim=1) * valid
    return (n.sum(dim=(1, 2)) / valid.sum(dim=(1, 2)).clamp(min=1)).clamp(min=1e-6).view(-1, 1, 1, 1)


def plain_regression(X: torch.Tensor, X_gt: torch.Tensor, valid: torch.Tensor,
                     weight: torch.Tensor | None = None) -> torch.Tensor:
    """X, X_gt: [B,3,H,W]; valid: [B,H,W] bool; weight: optional [B,H,W] -> scalar weighted mean ||X - X_gt||."""
    v = valid.float() if weight is None else valid.float() * weight
    return ((X - X_gt).norm(dim=1) * v).sum() / v.sum().clamp(min=1)


def conf_regression(X: torch.Tensor, conf: torch.Tensor, X_gt: torch.Tensor, valid: torch.Tensor,
                    alpha: float, weight: torch.Tensor | None = None) -> torch.Tensor:
    """X, X_gt: [B,3,H,W]; conf: [B,H,W] (> 1); valid: [B,H,W] bool; weight: optional [B,H,W] per-pixel weight
    -> scalar weighted mean over valid pixels."""
    v = valid.float() if weight is None else valid.float() * weight
    err = (X - X_gt).norm(dim=1)
    term = conf * err - alpha * torch.log(conf)
    return (term * v).sum() / v.sum().clamp(min=1)


def pixel_grid_points(X: torch.Tensor, h: int, w: int) -> torch.Tensor:
    """Sample a pointmap [B,3,H,W] at the centres of an h x w grid -> [B,3,h,w] (bilinear)."""
    return nnf.interpolate(X, size=(h, w), mode="bilinear", align_corners=False) if X.shape[-2:] != (h, w) else X


def project(X_cam: torch.Tensor, K: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """X_cam [B,3,...] camera-frame points, K [B,3,3] -> (uv [B,2,...] pixels, z [B,...])."""
    z = X_cam[:, 2]
    zc = z.clamp(min=1e-6)
    u = K[:, 0, 0].view(-1, *[1] * (z.ndim - 1)) * X_cam[:, 0] / zc + K[:, 0, 2].view(-1, *[1] * (z.ndim - 1))
    v = K[:, 1, 1].view(-1, *[1] * (z.ndim - 1)) * X_cam[:, 1] / zc + K[:, 1, 2].view(-1, *[1] * (z.ndim - 1))
    return torch.stack([u, v], dim=1), z


def transform(T: torch.Tensor, X: torch.Tensor) -> torch.Tensor:
    """T [B,4,4], X [B,3,...] -> T·X [B,3,...]."""
    flat = X.flatten(2)
    out = T[:, :3, :3] @ flat + T[:, :3, 3:4]
    return out.view_as(X)


def semantic_consistency(F_i: torch.Tensor, F_j: torch.Tensor, X_track: torch.Tensor, T_j_i: torch.Tensor,
                         K: torch.Tensor, image_hw: tuple[int, int], valid: torch.Tensor | None = None
                         ) -> torch.Tensor:
    """L_sem (mean over valid cells).

    F_i, F_j: [B,C,h,w] frozen features of frames i and j; X_track: [B,3,H,W] ^iX^i_j in frame i's camera frame
    (metric, i.e. in the same units as T_j_i); T_j_i: [B,4,4] frame i camera -> frame j camera; K: [B,3,3] of the
    H x W images (image_hw); valid: [B,H,W] bool of frame i (optional). Pixel centres are at integer coordinates.
    """
    h, w = F_i.shape[-2:]
    H, W = image_hw
    Xg = pixel_grid_points(X_track, h, w)
    uv, z = project(transform(T_j_i, Xg), K)  # [B,2,h,w], [B,h,w]
    gx = (2.0 * uv[:, 0] + 1.0) / W - 1.0
    gy = (2.0 * uv[:, 1] + 1.0) / H - 1.0
    grid = torch.stack([gx, gy], dim=-1)  # [B,h,w,2]
    sampled = nnf.grid_sample(F_j, grid, mode="bilinear", padding_mode="border", align_corners=False)
    cos = nnf.cosine_similarity(F_i, sampled, dim=1, eps=1e-6)
    m = (z > 1e-3) & (gx.abs() <= 1.0) & (gy.abs() <= 1.0)
    if valid is not None:
        m = m & (nnf.interpolate(valid[:, None].float(), size=(h, w), mode="nearest")[:, 0] > 0.5)
    mf = m.float()
    return ((1.0 - cos) * mf).sum() / mf.sum().clamp(min=1)


def reprojection_loss(X_recon: torch.Tensor, T_j_i: torch.Tensor, K: torch.Tensor, valid: torch.Tensor | None = None,
                      huber_px: float = 2.0) -> torch.Tensor:
    """Pose-only self-supervision (no ground-truth geometry; for real video with VIO poses): frame j's
    reconstruction ^iX^j_j [B,3,H,W] (metric, frame i's camera frame), moved into camera j with T_j_i [B,4,4],
    must project back onto its own pixels: mean_p huber(||Pi(T_j_i X(p)) - p||) [px] over valid [B,H,W] pixels
    in front of camera j. K: [B,3,3]."""
    H, W = X_recon.shape[-2:]
    uv, z = project(transform(T_j_i, X_recon), K)
    v, u = torch.meshgrid(torch.arange(H, dtype=X_recon.dtype, device=X_recon.device),
                          torch.arange(W, dtype=X_recon.dtype, device=X_recon.device), indexing="ij")
    r = (uv - torch.stack([u, v])[None]).norm(dim=1)
    hub = torch.where(r <= huber_px, 0.5 * r * r, huber_px * (r - 0.5 * huber_px))
    m = z > 1e-3
    if valid is not None:
        m = m & valid
    mf = m.float()
    return (hub * mf).sum() / mf.sum().clamp(min=1)


@dataclass
class LossTerms:
    """The scalar terms of one step (``total`` has the graph)."""

    total: torch.Tensor
    track: float
    recon: float
    sem: float
    reproj: float = 0.0
    track_plain: float = 0.0

    def as_dict(self) -> dict[str, float]:
        return {"loss": float(self.total.detach()), "track": self.track, "recon": self.recon, "sem": self.sem,
                "reproj": self.reproj, "track_plain": self.track_plain}


def pair_loss(out: PairOutput, batch: dict[str, torch.Tensor], cfg: LossConfig,
              F_i: torch.Tensor | None = None, F_j: torch.Tensor | None = None) -> LossTerms:
    """All terms for a batch from :mod:`genie4d_core.semantic4d.data` (keys X_track, X_recon, valid_i, valid_j,
    K, T_j_i). L_sem uses the predicted track rescaled to metric with the ground-truth/prediction norm ratio when
    ``normalize`` (the prediction is only defined up to scale)."""
    vi, vj = batch["valid_i"], batch["valid_j"]
    Xt, Xr = out.X_track, out.X_recon
    Gt, Gr = batch["X_track"], batch["X_recon"]
    if cfg.normalize:
        both_v = torch.cat([vi, vj], dim=2)
        s_pred = _mean_norm(torch.cat([Xt, Xr], dim=3), both_v)
        s_gt = _mean_norm(torch.cat([Gt, Gr], dim=3), both_v)
        Xt_n, Xr_n, Gt_n, Gr_n = Xt / s_pred, Xr / s_pred, Gt / s_gt, Gr / s_gt
    else:
        s_pred = s_gt = torch.ones(Xt.shape[0], 1, 1, 1, device=Xt.device)
        Xt_n, Xr_n, Gt_n, Gr_n = Xt, Xr, Gt, Gr
    w_dyn = None
    if cfg.dynamic_weight != 1.0:
        if not cfg.dynamic_weight > 0:  # also NaN
            raise ValueError(f"pair_loss: dynamic_weight must be > 0, got {cfg.dynamic_weight}")
        if "dynamic_i" not in batch:
            raise ValueError("pair_loss: dynamic_weight != 1 needs the batch's dynamic_i mask")
        w_dyn = 1.0 + (cfg.dynamic_weight - 1.0) * batch["dynamic_i"].float()
    lt = conf_regression(Xt_n, out.conf_track, Gt_n, vi, cfg.alpha, w_dyn)
    lr = conf_regression(Xr_n, out.conf_recon, Gr_n, vj, cfg.alpha)
    total = cfg.lambda_track * lt + cfg.lambda_recon * lr
    lplain = torch.zeros(())
    if cfg.lambda_track_plain > 0:
        lplain = plain_regression(Xt_n, Gt_n, vi, w_dyn)
        total = total + cfg.lambda_track_plain * lplain
    ls = torch.zeros(())
    if cfg.lambda_sem > 0:
        if F_i is None or F_j is None:
            raise ValueError("pair_loss: lambda_sem > 0 needs the semantic features F_i and F_j")
        X_metric = Xt_n * s_gt.detach()
        ls = semantic_consistency(F_i, F_j, X_metric, batch["T_j_i"], batch["K"], tuple(Xt.shape[-2:]), vi)
        total = total + cfg.lambda_sem * ls
    lp = torch.zeros(())
    if cfg.lambda_reproj > 0:
        lp = reprojection_loss(Xr_n * s_gt.detach(), batch["T_j_i"], batch["K"], vj, cfg.reproj_huber_px)
        total = total + cfg.lambda_reproj * lp
    return LossTerms(total, float(lt.detach()), float(lr.detach()), float(ls.detach()), float(lp.detach()),
                     float(lplain.detach()))
