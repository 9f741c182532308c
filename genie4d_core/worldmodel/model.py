"""The world-model networks: state encoder, latent-action model, space-time dynamics predictor, point decoder.

Shapes: B batch, L window steps, n points per object and step, T = 1 + n_shape_tokens latent tokens per step,
d = token_dim, C = context steps of the predictor (t−1, t), A = action_dim.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn

from genie4d_core.worldmodel.vq import VectorQuantizer, VQOutput


@dataclass(frozen=True)
class ModelConfig:
    """Sizes of the world model (stored in every checkpoint)."""

    token_dim: int = 32
    """d: width of one latent token."""
    n_shape_tokens: int = 1
    """Shape tokens per step (plus one pose token)."""
    point_hidden: int = 64
    """Per-point MLP width of the PointNet encoder."""
    mlp_hidden: int = 128
    """Hidden width of the encoder heads, the latent-action MLP and the decoder."""
    cond_dim: int = 32
    """Width of the action embedding that drives the AdaLN modulations."""
    action_dim: int = 16
    """A: latent-action (codebook vector) dimension."""
    n_codes: int = 8
    """Codebook size (the number of latent actions)."""
    width: int = 64
    """Predictor transformer width."""
    heads: int = 4
    """Attention heads of the predictor."""
    depth: int = 2
    """Space-time blocks of the predictor."""
    context: int = 2
    """C: steps the predictor sees (t−1, t)."""
    decoder_points: int = 64
    """Points the decoder emits per object."""
    pose_scale_m: float = 2.0
    """Centroid offsets are divided by this before the pose MLP [m]."""
    canonical_yaw: bool = False
    """Inputs are rotated about z into the frame of the current step's principal horizontal axis
    (``data.canonical_yaw``), so that motions are seen in an object-aligned frame."""
    minor_axis_classes: tuple[int, ...] = ()
    """Class ids whose canonical axis is the minor horizontal axis (pedestrians: wider than long)."""
    motion_aligned_classes: tuple[int, ...] = ()
    """Class ids (shapes symmetric under a half turn, e.g. pedestrians) whose canonical frame takes its sign from the
    last observed step (``data.motion_aligned_yaw``) instead of the shape's third moment."""
    lam_motion: bool = False
    """The latent-action model also sees the observed motion of the pair (:func:`pair_motion`: centroid
    displacement and the yaw change of the horizontal principal axis, from the two point sets), as Genie's
    latent-action model sees the observations themselves rather than only the encoder's latents."""
    heading_tracking: bool = False
    """With ``canonical_yaw``: the frame's yaw is tracked over the object's observations
    (``data.heading_step``: sign continuity between steps, so a turn does not flip the frame) instead of being
    chosen per step; overrides ``motion_aligned_classes``."""
    front_from_speed_classes: tuple[int, ...] = ()
    """With ``heading_tracking``: classes whose tracked front is set by a fast step: one longer than
    ``front_step_m`` backwards along the axis flips the heading. Needed for shapes symmetric under a half turn
    (pedestrians, whose front cannot be read from one point set) and useful for any class that moves backwards
    slower than forwards (cyclists: the third-moment sign of a sparse point sample can be wrong from the first
    observation on, and continuity would keep it)."""
    front_step_m: float = 0.2
    """[m per model step] (0.2 m per 0.2 s = 1 m/s: faster than a pedestrian walks backwards)."""
    lam_latents: str = "pair"
    """What the latent-action model sees of the latents: ``pair`` (z_t, z_{t+1}, z_{t+1} − z_t), ``current``
    (z_t only: with ``lam_motion`` the code then quantises the observed rigid motion given the state, and the
    articulation, e.g. a walker's limb swing, is left to the predictor) or ``none`` (the motion only)."""
    action_motion_head: bool = False
    """A head that decodes the observed motion (as :func:`motion_features`) from the quantised action (and z_t,
    see ``motion_head_sees_state``), trained with ``TrainConfig.lambda_motion``: each code must then stand for a
    rigid motion of the object; seeing z_t, the motion's size may depend on the object, so one code could mean
    the same action for a cyclist and a walker."""
    motion_head_sees_state: bool = True
    """The action motion head also sees z_t (False: the motion is decoded from the code alone, so a code stands
    for one motion whatever the object)."""
    motion_scale_m: float = 0.25
    """Centroid displacements are divided by this before the latent-action model [m] (yaw changes by the same
    number in rad): a walker's 0.2 s step is ~0.26 m."""
    motion_sqrt: bool = False
    """The translation part of the motion features (latent-action input and motion-head target) is the signed
    square root of the scaled displacement, sign(d)·√|d / motion_scale_m|: fast motions (a cyclist's 0.7 m step)
    are compressed, so that slow ones (a walker's 0.12 m side step against standing still) weigh as much in the
    motion head's squared error. The yaw change stays linear (its small errors, from the principal axis of an
    articulated body, would be amplified)."""
    motion_saturate: bool = False
    """The motion features are saturated instead (excludes ``motion_sqrt``): tanh(dx / s), tanh(dy / s),
    tanh(|dz| / s) with s = ``saturate_step_m`` and tanh(Δyaw / ``saturate_yaw_rad``). A latent action then says
    which way the object moves (forward, back, sideways, turning, up/down, not at all) and hardly how fast: a
    cyclist's 0.7 m forward step and a walker's 0.26 m one give the same feature, each action is one tight cluster
    of the same size, and the object's own pace is left to the predictor (it sees z_t). The vertical part is
    unsigned: a hop is sampled at any phase, rising or falling."""
    saturate_step_m: float = 0.06
    """Displacement at which a saturated feature reaches tanh(1) = 0.76 [m per model step] (0.06 m per 0.2 s =
    0.3 m/s: slower than any of the synthetic worlds' moving actions, faster than a standing body's jitter)."""
    saturate_yaw_rad: float = 0.1
    """Yaw change at which the saturated feature reaches tanh(1) [rad per model step] (0.5 rad/s)."""

    def frame_kwargs(self) -> dict:
        """The object-frame options of :class:`~genie4d_core.worldmodel.data.WindowSampler`."""
        return {"canonical": self.canonical_yaw, "minor_axis_classes": self.minor_axis_classes,
                "motion_aligned_classes": self.motion_aligned_classes, "heading_tracking": self.heading_tracking,
                "front_from_speed_classes": self.front_from_speed_classes, "front_step_m": self.front_step_m}

    @property
    def n_tokens(self) -> int:
        return 1 + self.n_shape_tokens

    @property
    def latent_dim(self) -> int:
        return self.n_tokens * self.token_dim


def _mlp(i: int, h: int, o: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(i, h), nn.GELU(), nn.Linear(h, h), nn.GELU(), nn.Linear(h, o))


class StateEncoder(nn.Module):
    """Point set of one object (relative to the window anchor) -> latent tokens: a pose token from the set's
    centroid and shape tokens from a PointNet (per-point MLP, max + mean pooling) over the centred points, then a
    non-affine BatchNorm over the flattened latent (training: batch statistics; eval: running statistics)."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        h = cfg.point_hidden
        self.point = nn.Sequential(nn.Linear(3, h), nn.GELU(), nn.Linear(h, h), nn.GELU(), nn.Linear(h, 2 * h))
        self.shape = _mlp(4 * h, cfg.mlp_hidden, cfg.n_shape_tokens * cfg.token_dim)
        self.pose = _mlp(3 + 4 * h, cfg.mlp_hidden, cfg.token_dim)
        # LeWM-style projector end: a non-affine BatchNorm over the batch keeps every latent dimension at unit
        # variance while training (SIGReg then shapes the joint distribution); running statistics at inference.
        self.norm = nn.BatchNorm1d(cfg.n_tokens * cfg.token_dim, affine=False, momentum=0.01)

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        """points (..., n, 3) [m, relative to the anchor] -> z (..., T, d)."""
        lead = points.shape[:-2]
        p = points.reshape(-1, *points.shape[-2:])
        c = p.mean(dim=1)  # (B', 3)
        f = self.point(p - c[:, None])  # (B', n, 2h)
        g = torch.cat([f.max(dim=1).values, f.mean(dim=1)], dim=1)  # (B', 4h)
        shape = self.shape(g).reshape(-1, self.cfg.n_shape_tokens, self.cfg.token_dim)
        pose = self.pose(torch.cat([c / self.cfg.pose_scale_m, g], dim=1))[:, None]
        x = torch.cat([pose, shape], dim=1).flatten(1)
        if self.norm.training:
            z = self.norm(x)
        else:  # the running statistics, written out: what BatchNorm1d does in eval mode, and exportable to ONNX
            z = (x - self.norm.running_mean) * torch.rsqrt(self.norm.running_var + self.norm.eps)
        return z.reshape(*lead, self.cfg.n_tokens, self.cfg.token_dim)


def pair_motion(p_t: torch.Tensor, p_next: torch.Tensor) -> torch.Tensor:
    """Observed motion between two point sets of one object in one frame: p_t (B, n, 3), p_next (B, m, 3) [m] ->
    (B, 4) = centroid displacement (3) [m] and the yaw change of the horizontal principal axis [rad], wrapped to
    (−π/2, π/2] (an axis has no sign, so this needs no point correspondences and no front/back)."""
    def axis_angle(p: torch.Tensor) -> torch.Tensor:
        xy = p[..., :2] - p[..., :2].mean(dim=-2, keepdim=True)
        sxx, syy = xy[..., 0].pow(2).mean(-1), xy[..., 1].pow(2).mean(-1)
        sxy = (xy[..., 0] * xy[..., 1]).mean(-1)
        return 0.5 * torch.atan2(2 * sxy, sxx - syy)  # major-axis angle, defined modulo π

    d = p_next.mean(dim=-2) - p_t.mean(dim=-2)
    dyaw = axis_angle(p_next) - axis_angle(p_t)
    dyaw = torch.remainder(dyaw + math.pi / 2, math.pi) - math.pi / 2
    return torch.cat([d, dyaw[..., None]], dim=-1)


def motion_features(motion: torch.Tensor, cfg: ModelConfig) -> torch.Tensor:
    """(B, 4) :func:`pair_motion` -> (B, 4) what the latent-action model sees and its motion head decodes:
    motion / motion_scale_m, with the displacement (first 3) as its signed square root under ``motion_sqrt``, or
    the saturated features of ``motion_saturate`` (each in (−1, 1); the vertical one in [0, 1))."""
    if cfg.motion_saturate:
        d = motion[..., :3] / cfg.saturate_step_m
        d = torch.cat([d[..., :2], d[..., 2:3].abs()], dim=-1)
        return torch.tanh(torch.cat([d, motion[..., 3:] / cfg.saturate_yaw_rad], dim=-1))
    m = motion / cfg.motion_scale_m
    if not cfg.motion_sqrt:
        return m
    d = m[..., :3]
    return torch.cat([torch.sign(d) * d.abs().sqrt(), m[..., 3:]], dim=-1)


class LatentActionModel(nn.Module):
    """(z_t, z_{t+1} as ``lam_latents`` says[, observed motion]) -> continuous latent action -> 8-entry codebook
    (straight-through); optional motion head (``action_motion_head``)."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        D = cfg.latent_dim
        self.cfg = cfg
        n_lat = {"pair": 3, "current": 1, "none": 0}.get(cfg.lam_latents)
        if n_lat is None:
            raise ValueError(f"lam_latents={cfg.lam_latents!r}: expected pair, current or none")
        if n_lat == 0 and not cfg.lam_motion:
            raise ValueError("lam_latents='none' needs lam_motion=True (the latent-action model would see nothing)")
        self.net = _mlp(n_lat * D + (4 if cfg.lam_motion else 0), cfg.mlp_hidden, cfg.action_dim)
        self.vq = VectorQuantizer(cfg.n_codes, cfg.action_dim)
        self.motion_head = _mlp(cfg.action_dim + (D if cfg.motion_head_sees_state else 0), cfg.mlp_hidden, 4) \
            if cfg.action_motion_head else None

    def decode_motion(self, action: torch.Tensor, z_t: torch.Tensor) -> torch.Tensor:
        """action (B, A) quantised latent actions, z_t (B, T, d) -> (B, 4) the pair's motion as
        :func:`motion_features` (needs ``action_motion_head``)."""
        if self.motion_head is None:
            raise ValueError("this model has no action motion head (action_motion_head=False)")
        x = torch.cat([action, z_t.flatten(1)], dim=1) if self.cfg.motion_head_sees_state else action
        return self.motion_head(x)

    def encode(self, z_t: torch.Tensor, z_next: torch.Tensor, motion: torch.Tensor | None = None) -> torch.Tensor:
        """z_t, z_next (B, T, d), motion (B, 4) from :func:`pair_motion` (required when ``lam_motion``) -> (B, A)
        continuous latent actions."""
        a = z_t.flatten(1)
        if self.cfg.lam_latents == "pair":
            b = z_next.flatten(1)
            x = [a, b, b - a]
        else:
            x = [a] if self.cfg.lam_latents == "current" else []
        if self.cfg.lam_motion:
            if motion is None:
                raise ValueError("this latent-action model needs the pair's observed motion (lam_motion=True)")
            x.append(motion_features(motion, self.cfg))
        return self.net(torch.cat(x, dim=1))

    def forward(self, z_t: torch.Tensor, z_next: torch.Tensor, motion: torch.Tensor | None = None) -> VQOutput:
        return self.vq(self.encode(z_t, z_next, motion))


class AdaLN(nn.Module):
    """LayerNorm without affine whose shift / scale / gate come from the action vector (zero-initialised, so every
    block starts as the identity)."""

    def __init__(self, width: int, cond_dim: int) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(width, elementwise_affine=False)
        self.mod = nn.Linear(cond_dim, 3 * width)
        nn.init.zeros_(self.mod.weight)
        nn.init.zeros_(self.mod.bias)

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """x (B, ..., w), cond (B, c) -> (modulated normalised x, gate (B, 1.., w))."""
        shift, scale, gate = self.mod(cond).chunk(3, dim=-1)
        view = (x.shape[0],) + (1,) * (x.ndim - 2) + (x.shape[-1],)
        return self.norm(x) * (1 + scale.view(view)) + shift.view(view), gate.view(view)


class SpaceTimeBlock(nn.Module):
    """Spatial attention (tokens of one step), causal temporal attention (one token over the context steps) and an
    MLP, each AdaLN-conditioned on the action and gated."""

    def __init__(self, width: int, heads: int, cond_dim: int) -> None:
        super().__init__()
        self.n1, self.n2, self.n3 = AdaLN(width, cond_dim), AdaLN(width, cond_dim), AdaLN(width, cond_dim)
        self.space = nn.MultiheadAttention(width, heads, batch_first=True)
        self.time = nn.MultiheadAttention(width, heads, batch_first=True)
        self.mlp = nn.Sequential(nn.Linear(width, 2 * width), nn.GELU(), nn.Linear(2 * width, width))

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        """x (B, C, T, w), cond (B, c) -> (B, C, T, w)."""
        B, C, T, w = x.shape
        h, g = self.n1(x, cond)
        hs = h.reshape(B * C, T, w)
        x = x + g * self.space(hs, hs, hs, need_weights=False)[0].reshape(B, C, T, w)
        h, g = self.n2(x, cond)
        ht = h.transpose(1, 2).reshape(B * T, C, w)
        mask = torch.triu(torch.ones(C, C, dtype=torch.bool, device=x.device), diagonal=1)
        at = self.time(ht, ht, ht, attn_mask=mask, need_weights=False)[0]
        x = x + g * at.reshape(B, T, C, w).transpose(1, 2)
        h, g = self.n3(x, cond)
        return x + g * self.mlp(h)


class DynamicsPredictor(nn.Module):
    """g_ψ(z_{t−C+1..t}, a_t) -> ẑ_{t+1} = z_t + Δ (small space-time transformer, AdaLN action conditioning)."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        w = cfg.width
        self.inp = nn.Linear(cfg.token_dim, w)
        self.pos_token = nn.Parameter(torch.randn(cfg.n_tokens, w) * 0.02)
        self.pos_time = nn.Parameter(torch.randn(cfg.context, w) * 0.02)
        self.cond = nn.Sequential(nn.Linear(cfg.action_dim, cfg.cond_dim), nn.GELU(),
                                  nn.Linear(cfg.cond_dim, cfg.cond_dim))
        self.blocks = nn.ModuleList(SpaceTimeBlock(w, cfg.heads, cfg.cond_dim) for _ in range(cfg.depth))
        self.out_norm = nn.LayerNorm(w)
        self.out = nn.Linear(w, cfg.token_dim)

    def forward(self, context: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """context (B, C, T, d) latents of steps t−C+1..t, action (B, A) codebook vectors -> ẑ_{t+1} (B, T, d)."""
        x = self.inp(context) + self.pos_token[None, None] + self.pos_time[None, :, None]
        cond = self.cond(action)
        for blk in self.blocks:
            x = blk(x, cond)
        return context[:, -1] + self.out(self.out_norm(x[:, -1]))


class PointDecoder(nn.Module):
    """Latent (B, T, d) -> (B, decoder_points, 3) point set relative to the anchor: a centroid plus local offsets."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.net = _mlp(cfg.latent_dim, cfg.mlp_hidden, 3 + 3 * cfg.decoder_points)

    def forward(self, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """-> (points (B, P, 3), centroid (B, 3)) [m, relative to the anchor]."""
        o = self.net(z.flatten(1))
        c = o[:, :3] * self.cfg.pose_scale_m
        local = o[:, 3:].reshape(-1, self.cfg.decoder_points, 3)
        local = local - local.mean(dim=1, keepdim=True)
        return c[:, None] + local, c


class WorldModel(nn.Module):
    """Encoder + latent-action model + predictor + decoder."""

    def __init__(self, cfg: ModelConfig | None = None) -> None:
        super().__init__()
        self.cfg = cfg or ModelConfig()
        c = self.cfg
        if not (c.front_step_m > 0 and c.motion_scale_m > 0 and c.saturate_step_m > 0 and c.saturate_yaw_rad > 0):
            raise ValueError(f"front_step_m={c.front_step_m}, motion_scale_m={c.motion_scale_m}, saturate_step_m="
                             f"{c.saturate_step_m} and saturate_yaw_rad={c.saturate_yaw_rad} must be > 0")
        if c.motion_saturate and c.motion_sqrt:
            raise ValueError("motion_saturate and motion_sqrt are two codings of the same features: choose one")
        self.encoder = StateEncoder(self.cfg)
        self.lam = LatentActionModel(self.cfg)
        self.predictor = DynamicsPredictor(self.cfg)
        self.decoder = PointDecoder(self.cfg)

    def parameter_counts(self) -> dict[str, int]:
        return {k: sum(p.numel() for p in m.parameters())
                for k, m in (("encoder", self.encoder), ("latent_action", self.lam), ("predictor", self.predictor),
                             ("decoder", self.decoder), ("total", self))}

    def rollout(self, context: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """context (B, C, T, d), actions (B, K) int code indices -> (B, K, T, d) predicted latents of the next K
        steps (each prediction is fed back as context)."""
        ctx = list(context.unbind(1))
        out = []
        for k in range(actions.shape[1]):
            a = self.lam.vq.lookup(actions[:, k])
            z = self.predictor(torch.stack(ctx[-self.cfg.context:], dim=1), a)
            out.append(z)
            ctx.append(z)
        return torch.stack(out, dim=1)


def chamfer_m(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """a (B, P, 3), b (B, Q, 3) -> (B,) symmetric mean nearest-neighbour distance ½(a→b + b→a) [m]."""
    d = torch.cdist(a, b)
    return 0.5 * (d.min(dim=2).values.mean(dim=1) + d.min(dim=1).values.mean(dim=1))
