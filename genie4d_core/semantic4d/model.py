"""A small St4RTrack-style pairwise 4D model with the Semantic Injection Adapter (seed §3.2-3.3).

Frame i is the reference, frame j the target. Both frames go through one shared (siamese) ViT encoder over
``patch x patch`` patches; optionally the **Semantic Injection Adapter** fuses each frame's geometric tokens with the
frozen semantic features of the same frame, ``F_fused = CrossAttn(Q=F_geo, K=F_sem, V=F_sem) + F_geo`` followed by a
residual MLP (8 heads; the attention-output and MLP-output projections are zero-initialised, so at initialisation the
model is exactly the backbone without the adapter). Two decoders (one per frame) alternate self-attention with
cross-attention to the other frame's tokens. Heads (linear per token, unpatchified):

* tracking head on the frame-i decoder -> ``X_track`` = ^iX^i_j: where frame i's pixels are at time j, [B, 3, H, W]
  in frame i's camera frame, with confidence ``conf_track`` [B, H, W] (> 1);
* reconstruction head on the frame-j decoder -> ``X_recon`` = ^iX^j_j: frame j's geometry in frame i's camera
  frame, [B, 3, H, W], with ``conf_recon`` [B, H, W].

A clip of T frames is processed as T pairs (reference, j): cost O(T), no attention across the whole clip.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn
from torch.nn import functional as nnf

from genie4d_core.errors import ConfigError


@dataclass(frozen=True)
class ModelConfig:
    """Sizes of the pairwise model."""

    patch_size: int = 8
    """Side of a square image patch [px]; H and W must be multiples of it."""
    dim: int = 64
    """Token width of encoder, adapter and decoders (divisible by ``heads`` and ``adapter_heads``)."""
    enc_depth: int = 2
    """Transformer blocks in the shared encoder."""
    dec_depth: int = 2
    """Blocks in each of the two cross-attention decoders."""
    heads: int = 4
    """Attention heads in encoder and decoders."""
    mlp_ratio: float = 2.0
    """MLP hidden width / dim."""
    use_adapter: bool = True
    """Insert the Semantic Injection Adapter after the encoder (False = the St4RTrack-style baseline)."""
    adapter_heads: int = 8
    """Heads of the adapter's cross-attention (the seed uses 8)."""
    sem_channels: int = 40
    """Channels C of the frozen semantic features the adapter attends to (40 for EfficientNet-Lite0 stride 8)."""
    pixel_head_channels: int = 0
    """Width of the image-guided pixel refinement added to each head (0 = off: the linear per-token head alone).
    When > 0, a small full-resolution conv net over the frame's own image and its upsampled decoder tokens adds a
    residual to the head's points and confidence logit; its last layer is zero-initialised, so a model starts (or
    is initialised from a checkpoint without it) exactly as the linear head. Motivation: an 8-px patch is as wide
    as a walker at 160 x 120, and the linear unpatchify cannot draw the object's edge inside its patch."""
    slam_prior: bool = False
    """Condition on the SLAM (:meth:`PairwiseModel.forward`'s ``prior_i``/``prior_j``/``pose_j_i``): each frame's
    depth prior (inverse depth where the SLAM measured it, and its mask) patch-embedded and added to the frame's
    tokens, and the SLAM's relative pose embedded and added to the target frame's tokens before the decoders. Both
    embeddings start at zero, so a model initialised from one without them starts exactly as that model."""
    slam_geometry: bool = False
    """With ``slam_prior``: each head also gets the SLAM's own 3D points (``geo_track``: the reference frame's depth
    prior lifted in its camera; ``geo_recon``: the target frame's, moved into the reference camera with the SLAM's
    pose) and blends them in where it trusts them, X = X_net + g (s X_slam - X_net), with a per-pixel gate g (a
    linear head per token, sigmoid, starting near 0: bias -4) and s matching the SLAM's metric scale to the
    network's (the ratio of their median norms over the measured pixels, not differentiated). Where the SLAM
    measured nothing, g = 0."""


PRIOR_CHANNELS = 2
"""Channels of a SLAM depth prior: inverse depth [1/m] where measured, and its 0/1 mask."""
GATE_BIAS = -4.0
"""Initial logit of the SLAM-geometry gate (``ModelConfig.slam_geometry``): g = 0.018, the network's own points."""
POSE_FEATURES = 13
"""The SLAM's relative pose as features: T_j_i's first three rows (row-major) and 1 (zeros when unknown)."""


def sincos_2d(h: int, w: int, dim: int, device: torch.device | None = None) -> torch.Tensor:
    """[h*w, dim] fixed 2D sine-cosine position embedding (dim divisible by 4)."""
    if dim % 4:
        raise ConfigError(f"position embedding needs dim divisible by 4, got {dim}")
    q = dim // 4
    freq = 1.0 / (10000 ** (torch.arange(q, device=device, dtype=torch.float32) / q))
    yy, xx = torch.meshgrid(torch.arange(h, device=device, dtype=torch.float32),
                            torch.arange(w, device=device, dtype=torch.float32), indexing="ij")
    ay, ax = yy.reshape(-1, 1) * freq, xx.reshape(-1, 1) * freq
    return torch.cat([ay.sin(), ay.cos(), ax.sin(), ax.cos()], dim=1)


class Mlp(nn.Sequential):
    def __init__(self, dim: int, ratio: float) -> None:
        hidden = int(dim * ratio)
        super().__init__(nn.Linear(dim, hidden), nn.GELU(), nn.Linear(hidden, dim))


class SelfBlock(nn.Module):
    """Pre-norm transformer block: x + SA(LN x); x + MLP(LN x). Tokens [B, N, D]."""

    def __init__(self, dim: int, heads: int, mlp_ratio: float) -> None:
        super().__init__()
        self.n1, self.n2 = nn.LayerNorm(dim), nn.LayerNorm(dim)
        self.attn = nn.MultiheadAttention(dim, heads, batch_first=True)
        self.mlp = Mlp(dim, mlp_ratio)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.n1(x)
        x = x + self.attn(h, h, h, need_weights=False)[0]
        return x + self.mlp(self.n2(x))


class DecoderBlock(nn.Module):
    """x + SA(LN x); x + CA(LN x, LN other); x + MLP(LN x). x [B, N, D], other [B, M, D]."""

    def __init__(self, dim: int, heads: int, mlp_ratio: float) -> None:
        super().__init__()
        self.n1, self.n2, self.n_other, self.n3 = (nn.LayerNorm(dim) for _ in range(4))
        self.self_attn = nn.MultiheadAttention(dim, heads, batch_first=True)
        self.cross_attn = nn.MultiheadAttention(dim, heads, batch_first=True)
        self.mlp = Mlp(dim, mlp_ratio)

    def forward(self, x: torch.Tensor, other: torch.Tensor) -> torch.Tensor:
        h = self.n1(x)
        x = x + self.self_attn(h, h, h, need_weights=False)[0]
        o = self.n_other(other)
        x = x + self.cross_attn(self.n2(x), o, o, need_weights=False)[0]
        return x + self.mlp(self.n3(x))


class SemanticInjectionAdapter(nn.Module):
    """F_fused = CrossAttn(Q=F_geo, K=F_sem, V=F_sem) + F_geo; then + MLP. Output projections zero-initialised.

    geo: [B, N, D] geometric tokens; sem: [B, C, h, w] frozen semantic features (any grid; a sine-cosine position
    embedding of their own grid is added after projecting C -> D). Returns [B, N, D].
    """

    def __init__(self, dim: int, sem_channels: int, heads: int = 8, mlp_ratio: float = 2.0) -> None:
        super().__init__()
        if dim % heads:
            raise ConfigError(f"adapter: dim {dim} is not divisible by adapter_heads {heads}")
        self.sem_proj = nn.Linear(sem_channels, dim)
        self.n_q, self.n_kv, self.n_mlp = nn.LayerNorm(dim), nn.LayerNorm(dim), nn.LayerNorm(dim)
        self.attn = nn.MultiheadAttention(dim, heads, batch_first=True)
        self.mlp = Mlp(dim, mlp_ratio)
        nn.init.zeros_(self.attn.out_proj.weight)
        nn.init.zeros_(self.attn.out_proj.bias)
        nn.init.zeros_(self.mlp[2].weight)
        nn.init.zeros_(self.mlp[2].bias)

    def forward(self, geo: torch.Tensor, sem: torch.Tensor) -> torch.Tensor:
        h, w = sem.shape[-2:]
        kv = self.sem_proj(sem.flatten(2).transpose(1, 2)) + sincos_2d(h, w, geo.shape[-1], sem.device)
        kv = self.n_kv(kv)
        x = geo + self.attn(self.n_q(geo), kv, kv, need_weights=False)[0]
        return x + self.mlp(self.n_mlp(x))


class PixelRefine(nn.Module):
    """Image-guided residual of a head's raw output: image [B,3,H,W] (0..1) and decoder tokens [B, h*w, D] ->
    [B, 4, H, W] (3 point channels + 1 confidence logit). Two 3x3 convs over the image, the tokens projected to
    ``ch`` and upsampled bilinearly, then 3x3 conv + GELU and a zero-initialised 1x1 conv."""

    def __init__(self, dim: int, ch: int) -> None:
        super().__init__()
        self.img = nn.Sequential(nn.Conv2d(3, ch, 3, padding=1), nn.GELU(), nn.Conv2d(ch, ch, 3, padding=1), nn.GELU())
        self.tok = nn.Linear(dim, ch)
        self.fuse = nn.Sequential(nn.Conv2d(2 * ch, ch, 3, padding=1), nn.GELU())
        self.out = nn.Conv2d(ch, 4, 1)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def forward(self, image: torch.Tensor, x: torch.Tensor, h: int, w: int) -> torch.Tensor:
        B, _, H, W = image.shape
        t = self.tok(x).transpose(1, 2).reshape(B, -1, h, w)
        t = nnf.interpolate(t, size=(H, W), mode="bilinear", align_corners=False)
        return self.out(self.fuse(torch.cat([self.img(image * 2.0 - 1.0), t], dim=1)))


class PointHead(nn.Module):
    """Linear per token -> patch x patch x (3 + 1), unpatchified to points [B,3,H,W] and confidence [B,H,W] = 1+exp;
    with ``pixel_channels`` > 0 plus the image-guided residual of :class:`PixelRefine` (needs the frame's image)."""

    def __init__(self, dim: int, patch: int, pixel_channels: int = 0) -> None:
        super().__init__()
        self.patch = patch
        self.proj = nn.Linear(dim, 4 * patch * patch)
        self.pixel = PixelRefine(dim, pixel_channels) if pixel_channels > 0 else None

    def forward(self, x: torch.Tensor, h: int, w: int, image: torch.Tensor | None = None
                ) -> tuple[torch.Tensor, torch.Tensor]:
        B, p = x.shape[0], self.patch
        y = self.proj(x).view(B, h, w, 4, p, p).permute(0, 3, 1, 4, 2, 5).reshape(B, 4, h * p, w * p)
        if self.pixel is not None:
            if image is None:
                raise ConfigError("model: the pixel head needs the frame's image")
            y = y + self.pixel(image, x, h, w)
        return y[:, :3], 1.0 + torch.exp(y[:, 3].clamp(max=20.0))


@dataclass
class PairOutput:
    """Outputs of one (reference i, target j) pair."""

    X_track: torch.Tensor
    """[B, 3, H, W] ^iX^i_j: frame i's pixels at time j, frame i's camera frame [m, up to scale]."""
    conf_track: torch.Tensor
    """[B, H, W] confidence (> 1) of X_track."""
    X_recon: torch.Tensor
    """[B, 3, H, W] ^iX^j_j: frame j's geometry in frame i's camera frame."""
    conf_recon: torch.Tensor
    """[B, H, W] confidence (> 1) of X_recon."""
    F_fused_i: torch.Tensor | None = None
    """[B, h*w, D] frame i's tokens after the adapter (= encoder tokens without one), h = H / patch_size; set by
    ``PairwiseModel.forward`` for the diffusion refiner's conditioning (None when built elsewhere)."""
    F_fused_j: torch.Tensor | None = None
    """[B, h*w, D] frame j's fused tokens (same layout as ``F_fused_i``)."""


class PairwiseModel(nn.Module):
    """St4RTrack-style pairwise model (+ optional Semantic Injection Adapter). See the module docstring."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        if cfg.dim % cfg.heads:
            raise ConfigError(f"model: dim {cfg.dim} is not divisible by heads {cfg.heads}")
        self.cfg = cfg
        p, d = cfg.patch_size, cfg.dim
        self.patch_embed = nn.Conv2d(3, d, p, stride=p)
        self.frame_embed = nn.Parameter(torch.zeros(2, d))  # which branch: reference / target
        self.encoder = nn.ModuleList(SelfBlock(d, cfg.heads, cfg.mlp_ratio) for _ in range(cfg.enc_depth))
        self.enc_norm = nn.LayerNorm(d)
        self.adapter = (SemanticInjectionAdapter(d, cfg.sem_channels, cfg.adapter_heads, cfg.mlp_ratio)
                        if cfg.use_adapter else None)
        self.dec_i = nn.ModuleList(DecoderBlock(d, cfg.heads, cfg.mlp_ratio) for _ in range(cfg.dec_depth))
        self.dec_j = nn.ModuleList(DecoderBlock(d, cfg.heads, cfg.mlp_ratio) for _ in range(cfg.dec_depth))
        self.norm_i, self.norm_j = nn.LayerNorm(d), nn.LayerNorm(d)
        if cfg.pixel_head_channels < 0:
            raise ConfigError(f"model: pixel_head_channels must be >= 0, got {cfg.pixel_head_channels}")
        self.head_track = PointHead(d, p, cfg.pixel_head_channels)
        self.head_recon = PointHead(d, p, cfg.pixel_head_channels)
        nn.init.normal_(self.frame_embed, std=0.02)
        self.prior_embed = self.pose_embed = self.gate_track = self.gate_recon = None
        if cfg.slam_geometry and not cfg.slam_prior:
            raise ConfigError("model: slam_geometry needs slam_prior")
        if cfg.slam_geometry:
            self.gate_track, self.gate_recon = nn.Linear(d, p * p), nn.Linear(d, p * p)
            for layer in (self.gate_track, self.gate_recon):
                nn.init.zeros_(layer.weight)
                nn.init.constant_(layer.bias, GATE_BIAS)
        if cfg.slam_prior:
            self.prior_embed = nn.Conv2d(PRIOR_CHANNELS, d, p, stride=p)
            self.pose_embed = nn.Sequential(nn.Linear(POSE_FEATURES, d), nn.GELU(), nn.Linear(d, d))
            for layer in (self.prior_embed, self.pose_embed[2]):
                nn.init.zeros_(layer.weight)
                nn.init.zeros_(layer.bias)

    def encode_frame(self, image: torch.Tensor, prior: torch.Tensor | None = None) -> tuple[torch.Tensor, int, int]:
        """image [B, 3, H, W] in 0..1 -> tokens [B, h*w, D], h, w (shared encoder, no frame embedding); ``prior``
        [B, 2, H, W] the frame's SLAM depth prior (a model with ``slam_prior`` only)."""
        _, C, H, W = image.shape
        p = self.cfg.patch_size
        if C != 3 or H % p or W % p:
            raise ConfigError(f"model: images must be [B, 3, H, W] with H, W multiples of {p}, "
                              f"got {tuple(image.shape)}")
        x = self.patch_embed(image * 2.0 - 1.0)
        if self.prior_embed is not None:
            if prior is None or tuple(prior.shape[1:]) != (PRIOR_CHANNELS, H, W):
                raise ConfigError(f"model: this model is conditioned on the SLAM; pass each frame's depth prior "
                                  f"[B, {PRIOR_CHANNELS}, {H}, {W}]")
            x = x + self.prior_embed(prior)
        h, w = x.shape[-2:]
        x = x.flatten(2).transpose(1, 2) + sincos_2d(h, w, self.cfg.dim, image.device)
        for blk in self.encoder:
            x = blk(x)
        return self.enc_norm(x), h, w

    def inject(self, tokens: torch.Tensor, sem: torch.Tensor | None) -> torch.Tensor:
        """Apply the adapter (identity when the model has none)."""
        if self.adapter is None:
            return tokens
        if sem is None:
            raise ConfigError("model: this model has a Semantic Injection Adapter; pass sem_i and sem_j features")
        if sem.shape[1] != self.cfg.sem_channels:
            raise ConfigError(f"model: semantic features have {sem.shape[1]} channels, the adapter expects "
                              f"{self.cfg.sem_channels} (ModelConfig.sem_channels)")
        return self.adapter(tokens, sem)

    def decode(self, ti: torch.Tensor, tj: torch.Tensor, h: int, w: int, img_i: torch.Tensor | None = None,
               img_j: torch.Tensor | None = None, geo_track: torch.Tensor | None = None,
               geo_recon: torch.Tensor | None = None) -> PairOutput:
        """Decoders and heads; img_i / img_j [B,3,H,W] are needed only by a model with a pixel head, geo_track /
        geo_recon [B,4,H,W] only by one with ``slam_geometry``."""
        xi, xj = ti + self.frame_embed[0], tj + self.frame_embed[1]
        for bi, bj in zip(self.dec_i, self.dec_j, strict=True):
            xi, xj = bi(xi, xj), bj(xj, xi)
        xi, xj = self.norm_i(xi), self.norm_j(xj)
        X_t, c_t = self.head_track(xi, h, w, img_i)
        X_r, c_r = self.head_recon(xj, h, w, img_j)
        if self.gate_track is not None:
            if geo_track is None or geo_recon is None or geo_track.shape[1] != 4 or geo_recon.shape[1] != 4:
                raise ConfigError("model: this model blends in the SLAM's points; pass geo_track and geo_recon "
                                  "[B, 4, H, W]")
            X_t = self._blend(X_t, geo_track, self.gate_track(xi), h, w)
            X_r = self._blend(X_r, geo_recon, self.gate_recon(xj), h, w)
        return PairOutput(X_t, c_t, X_r, c_r)

    def _blend(self, X: torch.Tensor, geo: torch.Tensor, gate_tokens: torch.Tensor, h: int, w: int) -> torch.Tensor:
        """X + g (s X_slam - X) (``ModelConfig.slam_geometry``)."""
        B, p = X.shape[0], self.cfg.patch_size
        g = torch.sigmoid(gate_tokens.view(B, h, w, p, p).permute(0, 1, 3, 2, 4).reshape(B, 1, h * p, w * p))
        known = geo[:, 3:4] > 0.5
        g = g * known
        with torch.no_grad():
            s = torch.ones(B, 1, 1, 1, device=X.device, dtype=X.dtype)
            for b in range(B):
                k = known[b, 0]
                if k.any():
                    s[b] = X[b].norm(dim=0)[k].median() / geo[b, :3].norm(dim=0)[k].median().clamp_min(1e-6)
        return X + g * (s * geo[:, :3] - X)

    def forward(self, img_i: torch.Tensor, img_j: torch.Tensor, sem_i: torch.Tensor | None = None,
                sem_j: torch.Tensor | None = None, prior_i: torch.Tensor | None = None,
                prior_j: torch.Tensor | None = None, pose_j_i: torch.Tensor | None = None,
                geo_track: torch.Tensor | None = None, geo_recon: torch.Tensor | None = None) -> PairOutput:
        """img_i, img_j: [B, 3, H, W] in 0..1; sem_i, sem_j: [B, C, h', w'] frozen features (adapter only);
        prior_i, prior_j: [B, 2, H, W] SLAM depth priors and pose_j_i [B, 13] the SLAM's relative pose; geo_track,
        geo_recon [B, 4, H, W] the SLAM's points (x y z [m], measured 0/1) for each head
        (:meth:`~genie4d_core.semantic4d.data.SequenceFrames.slam_inputs`; SLAM-conditioned models only)."""
        ti, h, w = self.encode_frame(img_i, prior_i)
        tj, _, _ = self.encode_frame(img_j, prior_j)
        fi, fj = self.inject(ti, sem_i), self.inject(tj, sem_j)
        dec_j = fj
        if self.pose_embed is not None:
            if pose_j_i is None or tuple(pose_j_i.shape[1:]) != (POSE_FEATURES,):
                raise ConfigError(f"model: this model is conditioned on the SLAM; pass pose_j_i [B, {POSE_FEATURES}]")
            dec_j = fj + self.pose_embed(pose_j_i)[:, None, :]
        out = self.decode(fi, dec_j, h, w, img_i, img_j, geo_track, geo_recon)
        out.F_fused_i, out.F_fused_j = fi, fj
        return out

    def parameter_counts(self) -> dict[str, int]:
        """Trainable parameters per module: encoder (patch embed + blocks), adapter, decoders, heads, total."""
        def n(*mods: nn.Module | nn.Parameter | None) -> int:
            total = 0
            for m in mods:
                if m is None:
                    continue
                total += m.numel() if isinstance(m, nn.Parameter) else sum(p.numel() for p in m.parameters())
            return total

        counts = {"encoder": n(self.patch_embed, self.encoder, self.enc_norm, self.prior_embed, self.pose_embed),
                  "adapter": n(self.adapter),
                  "decoders": n(self.frame_embed, self.dec_i, self.dec_j, self.norm_i, self.norm_j),
                  "heads": n(self.head_track, self.head_recon, self.gate_track, self.gate_recon)}
        counts["total"] = sum(counts.values())
        return counts


ZERO_INIT_MODULES = ("adapter.", "head_track.pixel.", "head_recon.pixel.", "prior_embed.", "pose_embed.",
                     "gate_track.", "gate_recon.")
"""State-dict prefixes of the modules that start as identities (zero-initialised outputs; the SLAM-geometry gates
nearly so, at :data:`GATE_BIAS`): a source state without them loads into a model that has them, and the model then
starts as the source (exactly, except for the gates' 1.8 % blend)."""


def load_state_with_new_modules(model: PairwiseModel, state: dict, what: str = "source state") -> None:
    """Load ``state`` into ``model``, leaving only ``ZERO_INIT_MODULES`` at their initial weights; ConfigError
    (naming ``what``) for any other missing or unexpected key."""
    missing, unexpected = model.load_state_dict(state, strict=False)
    if unexpected or any(not k.startswith(ZERO_INIT_MODULES) for k in missing):
        raise ConfigError(f"{what}: weights do not fit this model (missing {missing[:4]}, unexpected {unexpected[:4]})")


def load_baseline_into_adapter(adapter_model: PairwiseModel, baseline_state: dict) -> None:
    """Copy a baseline (no-adapter) state dict into an adapter model; the adapter keeps its (zero-init) weights."""
    load_state_with_new_modules(adapter_model, baseline_state, "baseline state")


def count_to_text(n: int) -> str:
    return f"{n / 1e6:.2f} M" if n >= 1e5 else f"{n / 1e3:.1f} k"
