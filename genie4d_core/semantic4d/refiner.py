"""Diffusion refiner (seed §3.4): conditional residual denoising of the backbone's pointmaps in K steps.

The frozen pairwise backbone (``model.PairwiseModel``) gives coarse pointmaps ``X_coarse`` of both heads; a small
conditional diffusion model predicts the residual ``ΔX = X_gt − X_coarse`` and the output is
``X_refined = X_coarse + ΔX̂``.

**What is denoised.** ONE joint 6-channel residual over the pixel grid: channels 0-2 the tracking head (^iX^i_j,
frame i's pixels), channels 3-5 the reconstruction head (^iX^j_j, frame j's pixels). Both maps have the same
H x W grid, so one network serves both heads and sees both.

**Normalisation.** The backbone's pointmaps are up to scale and the scene scale varies, so the residual is made
unit-free: ``s_c`` = the per-sample mean point norm of X_coarse over ALL pixels of both heads (no validity mask: the
same quantity is available at inference), and the diffusion variable is
``x0 = ΔX / (s_c · residual_std)`` where ``residual_std`` is the global standard deviation of ``ΔX / s_c`` over the
valid training pixels (stored in the checkpoint). The ground truth in the residual is brought to the prediction's
scale first (both maps divided by their valid mean norm, exactly as ``losses.pair_loss`` does), so
``X_refined`` stays in the backbone's (arbitrary) scale; metric scale is fixed downstream as before.

**Model.** ``Denoiser`` = ε_θ(z_t, t, c), c = {X_coarse (normalised by s_c), F_fused_i, F_fused_j}, in
x0-parameterisation (the network predicts x̂0, ε̂ = (z_t − sqrt(ᾱ_t)·x̂0)/sqrt(1 − ᾱ_t)): a two-level GroupNorm conv
U-Net over the pixel grid seen through u x u patches (level 0: H/4 x W/4, level 1: H/8 x W/8 = the backbone's token
grid). The diffusion state lives in that patch space ([B, 6·16, H/4, W/4], a permutation of the pixels, so i.i.d.
noise stays i.i.d.). With ``residual_pool = p`` > 1 the diffused variable is the residual's validity-weighted mean
over p x p pixel blocks ([B, 6·(4/p)², H/4, W/4]; for p = 4 the 1/4-resolution map itself), added back
block-constant: the correction is coarser, every step far cheaper (the shipped default, p = 4, see the checkpoint
README for the measured trade-off). A conditioning encoder runs ONCE per pair (X_coarse -> level-0 features; fused
tokens -> level-1 features) and yields additive features and spatial FiLM maps; each of the K steps runs only a
light trunk (one FiLM residual block at level 1, a FiLM'd output norm at level 0) modulated by
``GN(h)·(1 + γ_t + γ_c) + β_t + β_c`` (γ_t, β_t per channel from a sinusoidal timestep embedding; γ_c, β_c spatial
from the conditioning). The output convolution is zero-initialised (an untrained refiner changes nothing).

**Diffusion.** DDPM, linear β from ``beta_start`` to ``beta_end`` over ``T = 1000`` steps; training loss = masked
MSE on x̂0 (valid pixels weight 1, invalid pixels weight ``invalid_weight`` with target residual 0, so the refiner
leaves sky/out-of-range pixels alone), t uniform. Inference: K uniformly spaced timesteps
``t_k = round((k + 1)·T/K) − 1`` from noise z_T ~ N(0, τ²I) (τ = ``init_noise_scale``), DDIM updates
(``eta = 0``: deterministic, the default; ``eta = 1``: DDPM-equivalent stochastic steps), predicted x0 clipped
to ±``clip_x0``. The noise is drawn from a generator seeded with ``seed`` for every call (reproducible output).
"""
from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import torch
from torch import nn
from torch.nn import functional as nnf

from genie4d_core.errors import ConfigError
from genie4d_core.semantic4d.model import PairOutput

CHECKPOINT_DIR = Path(__file__).resolve().parent / "checkpoints"
DEFAULT_CHECKPOINT = CHECKPOINT_DIR / "refiner.pt"


@dataclass(frozen=True)
class RefinerConfig:
    """Sizes of the denoiser and the diffusion schedule."""

    token_dim: int = 64
    """Width D of the backbone's fused tokens (``ModelConfig.dim``)."""
    unshuffle: int = 4
    """Pixel-unshuffle factor of level 0 (H and W must be multiples of 2·unshuffle)."""
    residual_pool: int = 1
    """Resolution of the diffused residual: 1 = every pixel; p > 1 (a divisor of ``unshuffle``) = the residual's
    (validity-weighted) mean over p x p pixel blocks, output block-constant (nearest upsampling). Fewer state
    elements make every sampling step cheaper; the refiner then corrects only at 1/p resolution."""
    ch0: int = 32
    """Channels at level 0 (H/unshuffle x W/unshuffle)."""
    ch1: int = 48
    """Channels at level 1 (half the level-0 resolution = the backbone's token grid for patch 8)."""
    blocks1: int = 1
    """FiLM residual blocks at level 1 in the per-step trunk."""
    groups: int = 8
    """GroupNorm groups (divides ch0 and ch1)."""
    time_dim: int = 64
    """Sinusoidal timestep embedding width."""
    train_steps: int = 1000
    """Diffusion steps T of the DDPM training schedule."""
    beta_start: float = 1e-4
    """β_1 of the linear schedule."""
    beta_end: float = 0.02
    """β_T of the linear schedule."""
    sample_steps: int = 5
    """Default K of the reverse schedule."""
    eta: float = 0.0
    """0 = deterministic DDIM; 1 = DDPM-equivalent stochastic steps."""
    init_noise_scale: float = 1.0
    """Temperature τ of the initial noise z_T ~ N(0, τ²I): 1 = the standard reverse process from pure noise;
    τ < 1 trades sample diversity for a result closer to the conditional mean (τ = 0: deterministic start)."""
    clip_x0: float = 8.0
    """Predicted x0 is clipped to ±clip_x0 (units of residual_std) during sampling."""
    residual_std: float = 1.0
    """Std of ΔX / s_c over valid training pixels (set from the training data)."""
    invalid_weight: float = 0.1
    """Loss weight of invalid pixels (target residual 0 there)."""
    seed: int = 0
    """Seed of the initial sampling noise (drawn afresh with this seed for every call)."""
    heads: str = "both"
    """Heads whose refined output is used (inference only; the denoiser always predicts both residuals):
    ``both`` (tracking ^iX^i_j and reconstruction ^iX^j_j) or ``recon`` (reconstruction only; the tracking head
    passes through unchanged)."""


REFINE_HEADS = ("both", "recon")


# --- schedule and sampler (pure functions of the schedule; the tests' oracle checks) ---------------------------------
@dataclass(frozen=True)
class Schedule:
    """Linear-β DDPM schedule; all tensors [T] float64."""

    betas: torch.Tensor
    alphas_bar: torch.Tensor

    @property
    def T(self) -> int:
        return int(self.betas.numel())


def linear_schedule(T: int = 1000, beta_start: float = 1e-4, beta_end: float = 0.02) -> Schedule:
    """β_t linearly spaced over t = 0..T-1 (index t is the (t+1)-th DDPM step); ᾱ_t = Π_{s<=t} (1 − β_s)."""
    if T < 1:
        raise ConfigError(f"refiner: diffusion needs at least 1 training step, got T={T}")
    if not 0.0 < beta_start <= beta_end < 1.0:
        raise ConfigError(f"refiner: need 0 < beta_start <= beta_end < 1, got {beta_start}, {beta_end}")
    betas = torch.linspace(beta_start, beta_end, T, dtype=torch.float64)
    return Schedule(betas, torch.cumprod(1.0 - betas, dim=0))


def q_sample(sched: Schedule, x0: torch.Tensor, t: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
    """Forward noising z_t = sqrt(ᾱ_t)·x0 + sqrt(1 − ᾱ_t)·ε. x0, noise [B, ...]; t [B] int64 in 0..T-1."""
    ab = sched.alphas_bar.to(x0.device, x0.dtype)[t].view(-1, *[1] * (x0.ndim - 1))
    return ab.sqrt() * x0 + (1.0 - ab).sqrt() * noise


def sample_timesteps(T: int, K: int) -> list[int]:
    """K uniformly spaced timesteps, descending: t_k = round((k + 1)·T/K) − 1 (the first one is T − 1)."""
    check_steps(K)
    if K > T:
        raise ConfigError(f"refiner: K = {K} sampling steps exceed the {T} diffusion training steps")
    return sorted({round((k + 1) * T / K) - 1 for k in range(K)}, reverse=True)


def check_steps(K: object) -> int:
    """K must be a positive integer; ConfigError otherwise."""
    if isinstance(K, bool) or not isinstance(K, int) or K <= 0:
        raise ConfigError(f"refiner: the number of sampling steps K must be a positive integer (1, 2, 5, 10, ...), "
                          f"got {K!r}")
    return K


def ddim_step(sched: Schedule, z_t: torch.Tensor, eps: torch.Tensor, t: int, t_prev: int, eta: float = 0.0,
              noise: torch.Tensor | None = None, clip_x0: float | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """One reverse step t -> t_prev (t_prev = -1 means the clean sample, ᾱ = 1). Returns (z_prev, x0_hat).

    x̂0 = (z_t − sqrt(1 − ᾱ_t)·ε̂)/sqrt(ᾱ_t); σ = eta·sqrt((1 − ᾱ_prev)/(1 − ᾱ_t))·sqrt(1 − ᾱ_t/ᾱ_prev);
    z_prev = sqrt(ᾱ_prev)·x̂0 + sqrt(1 − ᾱ_prev − σ²)·ε̂ + σ·n. With eta = 1 and t_prev = t − 1 this is exactly the
    DDPM posterior q(z_{t-1} | z_t, x̂0) (mean and variance β̃_t)."""
    ab_t = float(sched.alphas_bar[t])
    x0 = (z_t - math.sqrt(1.0 - ab_t) * eps) / math.sqrt(ab_t)
    if clip_x0 is None:
        return _ddim_update(sched, z_t, x0, eps, t, t_prev, eta, noise)
    return ddim_step_x0(sched, z_t, x0, t, t_prev, eta, noise, clip_x0)


def ddim_step_x0(sched: Schedule, z_t: torch.Tensor, x0: torch.Tensor, t: int, t_prev: int, eta: float = 0.0,
                 noise: torch.Tensor | None = None, clip_x0: float | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """``ddim_step`` for a network that predicts x̂0 directly: x̂0 clipped, ε̂ = (z_t − sqrt(ᾱ_t)·x̂0)/sqrt(1 − ᾱ_t),
    then the same update (no x0 -> ε -> x0 round trip)."""
    ab_t = float(sched.alphas_bar[t])
    if clip_x0 is not None:
        x0 = x0.clamp(-clip_x0, clip_x0)
    eps = (z_t - math.sqrt(ab_t) * x0) / math.sqrt(1.0 - ab_t)
    return _ddim_update(sched, z_t, x0, eps, t, t_prev, eta, noise)


def _ddim_update(sched: Schedule, z_t: torch.Tensor, x0: torch.Tensor, eps: torch.Tensor, t: int, t_prev: int,
                 eta: float, noise: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
    ab_t = float(sched.alphas_bar[t])
    ab_p = float(sched.alphas_bar[t_prev]) if t_prev >= 0 else 1.0
    sigma = eta * math.sqrt(max((1.0 - ab_p) / (1.0 - ab_t) * (1.0 - ab_t / ab_p), 0.0))
    z = math.sqrt(ab_p) * x0 + math.sqrt(max(1.0 - ab_p - sigma * sigma, 0.0)) * eps
    if sigma > 0.0:
        if noise is None:
            raise ConfigError("refiner: a stochastic step (eta > 0) needs a noise tensor")
        z = z + sigma * noise
    return z, x0


def sample(eps_fn: Callable[[torch.Tensor, int], torch.Tensor], sched: Schedule, shape: tuple[int, ...], K: int,
           eta: float = 0.0, generator: torch.Generator | None = None, clip_x0: float | None = None,
           z_T: torch.Tensor | None = None, noise_scale: float = 1.0, predicts_x0: bool = False,
           device: torch.device | None = None) -> torch.Tensor:
    """K-step reverse process from pure noise z_T ~ N(0, noise_scale²·I) (or the given z_T); eps_fn(z_t, t) -> ε̂
    (same shape), or x̂0 with ``predicts_x0`` (same updates, see ``ddim_step_x0``). Returns x̂0 [shape]. The noise
    is drawn from ``generator`` on the CPU (the same draws on every device) and moved to ``device``."""
    step = ddim_step_x0 if predicts_x0 else ddim_step
    ts = sample_timesteps(sched.T, check_steps(K))
    if not (noise_scale >= 0.0 and eta >= 0.0):
        raise ConfigError(f"refiner: noise_scale and eta must be >= 0, got {noise_scale} and {eta}")
    z = (noise_scale * torch.randn(shape, generator=generator)).to(device) if z_T is None else z_T
    x0 = z
    for k, t in enumerate(ts):
        t_prev = ts[k + 1] if k + 1 < len(ts) else -1
        n = torch.randn(shape, generator=generator).to(device) if eta > 0 and t_prev >= 0 else None
        z, x0 = step(sched, z, eps_fn(z, t), t, t_prev, eta=eta if t_prev >= 0 else 0.0, noise=n, clip_x0=clip_x0)
    return x0


# --- network ---------------------------------------------------------------------------------------------------------
def timestep_embedding(t: torch.Tensor, dim: int) -> torch.Tensor:
    """t [B] (any numeric) -> [B, dim] sinusoidal embedding (sin | cos, geometric frequencies 1 .. 1/10000)."""
    half = dim // 2
    freq = torch.exp(-math.log(10000.0) * torch.arange(half, dtype=torch.float32, device=t.device) / max(half - 1, 1))
    a = t.float().view(-1, 1) * freq.view(1, -1)
    return torch.cat([a.sin(), a.cos()], dim=1)


class FiLMBlock(nn.Module):
    """h + conv(SiLU(FiLM(GN(conv(SiLU(FiLM(GN h))))))); FiLM(x) = x·s + β with the scale s = 1 + γ and β given as
    tensors broadcastable to h."""

    def __init__(self, ch: int, groups: int) -> None:
        super().__init__()
        self.n1, self.n2 = nn.GroupNorm(groups, ch), nn.GroupNorm(groups, ch)
        self.c1 = nn.Conv2d(ch, ch, 3, padding=1)
        self.c2 = nn.Conv2d(ch, ch, 3, padding=1)

    def forward(self, x: torch.Tensor, s1: torch.Tensor, b1: torch.Tensor, s2: torch.Tensor,
                b2: torch.Tensor) -> torch.Tensor:
        h = self.c1(nnf.silu(torch.addcmul(b1, self.n1(x), s1)))
        h = self.c2(nnf.silu(torch.addcmul(b2, self.n2(h), s2)))
        return x + h


@dataclass
class Conditioning:
    """Per-pair conditioning, computed once by ``Denoiser.condition`` and reused by every sampling step."""

    c0: torch.Tensor
    """[B, ch0, H/u, W/u] additive level-0 feature (from X_coarse)."""
    c1: torch.Tensor
    """[B, ch1, H/2u, W/2u] additive level-1 feature (from F_fused and X_coarse)."""
    film1: torch.Tensor
    """[B, 4·blocks1, ch1, H/2u, W/2u] spatial (1 + γ, β, 1 + γ, β per block) of the level-1 blocks' norms."""
    film0: torch.Tensor
    """[B, 2, ch0, H/u, W/u] spatial (1 + γ, β) of the output norm."""


def check_config(cfg: RefinerConfig) -> RefinerConfig:
    """ConfigError unless the denoiser's sizes fit together (widths, blocks, residual_pool); returns cfg."""
    if cfg.groups < 1 or cfg.ch0 < cfg.groups or cfg.ch1 < cfg.groups or cfg.ch0 % cfg.groups \
            or cfg.ch1 % cfg.groups:
        raise ConfigError(f"refiner: ch0 {cfg.ch0} and ch1 {cfg.ch1} must be positive multiples of groups "
                          f"{cfg.groups}")
    if cfg.blocks1 < 1:
        raise ConfigError(f"refiner: blocks1 must be >= 1, got {cfg.blocks1}")
    p = cfg.residual_pool
    if isinstance(p, bool) or not isinstance(p, int) or p < 1 or cfg.unshuffle % p:
        raise ConfigError(f"refiner: residual_pool must be a positive divisor of unshuffle {cfg.unshuffle}, "
                          f"got {p!r}")
    return cfg


class Denoiser(nn.Module):
    """ε_θ(z_t, t, c) in x0-parameterisation: the network f_θ predicts x̂0 and ε̂ = (z_t − sqrt(ᾱ_t)·x̂0)/sqrt(1 − ᾱ_t)
    (``ddim_step_x0``). z_t [B, 6, H, W] -> x̂0 [B, 6, H, W].

    Heavy part, once per pair (``condition``): X_coarse -> level-0 features (u x u patches, two 3x3 convs); fused
    tokens of both frames + pooled level-0 features -> level-1 features (two 3x3 convs) -> additive features and
    spatial FiLM maps. Light part, every step (``forward``): z_t patchified to level 0 (u x u) and level 1 (2u x 2u),
    ``blocks1`` FiLM residual blocks at level 1, back to level 0, FiLM'd output norm, a 1x1 conv + pixel-shuffle to
    pixels (zero-initialised: x̂0 = 0, i.e. no correction, before training)."""

    def __init__(self, cfg: RefinerConfig) -> None:
        super().__init__()
        check_config(cfg)
        p = cfg.residual_pool
        self.cfg = cfg
        self._t_memo: dict = {}
        """Inference memo of ``time_film``: timestep tuple -> FiLM, plus "version" (of the t-MLP weights)."""
        u, c0, c1, nb = cfg.unshuffle, cfg.ch0, cfg.ch1, cfg.blocks1
        self.s = u // p
        """Unshuffle factor of the state: the diffused [B, 6, H/p, W/p] residual is seen as [B, 6·s², H/u, W/u]."""
        cs = 6 * self.s * self.s
        # conditioning encoder (once per pair); a u x u stride-u convolution = pixel-unshuffle + 1x1 conv
        self.cond_x = nn.Sequential(nn.Conv2d(6, c0, u, stride=u), nn.SiLU(), nn.Conv2d(c0, c0, 3, padding=1),
                                    nn.SiLU(), nn.Conv2d(c0, c0, 3, padding=1))
        self.cond_f = nn.Sequential(nn.Conv2d(2 * cfg.token_dim + c0, c1, 1), nn.SiLU(),
                                    nn.Conv2d(c1, c1, 3, padding=1), nn.SiLU(), nn.Conv2d(c1, c1, 3, padding=1),
                                    nn.SiLU())
        self.c1_proj = nn.Conv2d(c1, c1, 1)
        self.film1_c = nn.Conv2d(c1, 4 * nb * c1, 1)
        self.film0_c = nn.Conv2d(c1 + c0, 2 * c0, 1)
        # timestep -> per-channel FiLM of every norm
        self.t_mlp = nn.Sequential(nn.Linear(cfg.time_dim, 2 * cfg.time_dim), nn.SiLU(),
                                   nn.Linear(2 * cfg.time_dim, 4 * nb * c1 + 2 * c0))
        # per-step trunk, on the patch-space state [B, 6·s², H/u, W/u] (no per-step (un)shuffle of full-res maps)
        self.inp0 = nn.Conv2d(cs, c0, 1)
        self.inp1 = nn.Conv2d(cs, c1, 2, stride=2)
        self.blocks = nn.ModuleList(FiLMBlock(c1, cfg.groups) for _ in range(nb))
        self.up = nn.Conv2d(c1, c0, 1)
        self.out_norm = nn.GroupNorm(cfg.groups, c0)
        self.out = nn.Conv2d(c0, cs, 1)
        for m in (self.out, self.film0_c, self.film1_c, self.t_mlp[2]):
            nn.init.zeros_(m.weight)
            nn.init.zeros_(m.bias)
        # the "1 +" of every FiLM scale, added once per pair to the conditioning maps (not stored in checkpoints)
        self.register_buffer("_one1", (torch.arange(4 * nb) % 2 == 0).float().view(1, 4 * nb, 1, 1, 1),
                             persistent=False)
        self.register_buffer("_one0", torch.tensor([1.0, 0.0]).view(1, 2, 1, 1, 1), persistent=False)

    def time_film(self, t: torch.Tensor) -> torch.Tensor:
        """t [B] -> [B, 4·blocks1·ch1 + 2·ch0] per-channel FiLM of the timestep. At inference (eval mode, no grad)
        memoised per timestep vector and weight version (a weight update or ``load_state_dict`` invalidates it):
        the same K timesteps recur for every pair."""
        if self.training or torch.is_grad_enabled():
            self._t_memo = {}
            return self.t_mlp(timestep_embedding(t, self.cfg.time_dim))
        version = tuple(q._version for q in self.t_mlp.parameters())
        if self._t_memo.get("version") != version:  # weights changed: forget every entry
            self._t_memo = {"version": version}
        key = tuple(t.tolist())
        hit = self._t_memo.get(key)
        if hit is None:
            hit = self._t_memo[key] = self.t_mlp(timestep_embedding(t, self.cfg.time_dim))
        return hit

    def check_grid(self, H: int, W: int) -> None:
        m = 2 * self.cfg.unshuffle
        if H % m or W % m:
            raise ConfigError(f"refiner: pointmaps must be H x W multiples of {m}, got {H} x {W}")

    def condition(self, xc_n: torch.Tensor, F_i: torch.Tensor, F_j: torch.Tensor) -> Conditioning:
        """xc_n [B, 6, H, W] normalised coarse pointmaps (track | recon); F_i, F_j [B, D, h, w] fused token grids."""
        B, _, H, W = xc_n.shape
        self.check_grid(H, W)
        u = self.cfg.unshuffle
        c0 = self.cond_x(xc_n)
        h1, w1 = H // (2 * u), W // (2 * u)
        F = torch.cat([F_i, F_j], dim=1)
        if F.shape[-2:] != (h1, w1):
            F = nnf.interpolate(F, size=(h1, w1), mode="bilinear", align_corners=False)
        f = self.cond_f(torch.cat([F, nnf.avg_pool2d(c0, 2)], dim=1))
        film1 = self.film1_c(f).view(B, 4 * self.cfg.blocks1, self.cfg.ch1, h1, w1) + self._one1
        f_up = nnf.interpolate(f, scale_factor=2.0, mode="nearest")
        film0 = self.film0_c(torch.cat([f_up, c0], dim=1)).view(B, 2, self.cfg.ch0, H // u, W // u) + self._one0
        return Conditioning(c0, self.c1_proj(f), film1, film0)

    def forward(self, z: torch.Tensor, t: torch.Tensor, cond: Conditioning) -> torch.Tensor:
        """z [B, 6·s², H/u, W/u] patch-space state (``to_patches``), t [B] timesteps, cond from ``condition``
        -> x̂0 [B, 6·s², H/u, W/u]."""
        B = z.shape[0]
        c0, c1, nb = self.cfg.ch0, self.cfg.ch1, self.cfg.blocks1
        ft = self.time_film(t)
        f1 = ft[:, : 4 * nb * c1].view(B, 4 * nb, c1, 1, 1) + cond.film1
        f0 = ft[:, 4 * nb * c1:].view(B, 2, c0, 1, 1) + cond.film0
        h1 = self.inp1(z) + cond.c1
        for k, blk in enumerate(self.blocks):
            h1 = blk(h1, f1[:, 4 * k], f1[:, 4 * k + 1], f1[:, 4 * k + 2], f1[:, 4 * k + 3])
        h0 = add_blocks(self.inp0(z) + cond.c0, self.up(h1), 2)  # + level 1, nearest-upsampled
        h0 = nnf.silu(torch.addcmul(f0[:, 1], self.out_norm(h0), f0[:, 0]))
        return self.out(h0)

    def state_shape(self, B: int, H: int, W: int) -> tuple[int, int, int, int]:
        """Shape of the diffusion state of B pairs of H x W pointmaps: [B, 6·s², H/u, W/u]."""
        u = self.cfg.unshuffle
        return B, 6 * self.s * self.s, H // u, W // u

    def to_patches(self, x: torch.Tensor) -> torch.Tensor:
        """[B, 6, H/p, W/p] maps at the state's resolution (p = residual_pool; for p = 1 the pixel maps) ->
        [B, 6·s², H/u, W/u] patch-space state (a permutation: i.i.d. noise stays i.i.d.)."""
        return nnf.pixel_unshuffle(x, self.s)

    def state_maps(self, x: torch.Tensor) -> torch.Tensor:
        """Patch-space state -> [B, 6, H/p, W/p] maps at the state's resolution (inverse of ``to_patches``)."""
        return x if self.s == 1 else nnf.pixel_shuffle(x, self.s)

    def from_patches(self, x: torch.Tensor) -> torch.Tensor:
        """Patch-space state -> [B, 6, H, W] pixel maps (block-constant for residual_pool > 1)."""
        y = self.state_maps(x)
        p = self.cfg.residual_pool
        return y if p == 1 else nnf.interpolate(y, scale_factor=float(p), mode="nearest")

    def state_target(self, r: torch.Tensor, w: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Diffusion target and loss weights of a pixel residual r [B, 6, H, W] with pixel weights w [B, 6, H, W]
        (> 0): for residual_pool p > 1 each p x p block's w-weighted mean of r (the best block-constant fit
        under the w-weighted pixel MSE) and the block's mean weight; (x0, w_state), both [B, 6·s², H/u, W/u]."""
        p = self.cfg.residual_pool
        if p > 1:
            wp = nnf.avg_pool2d(w, p)
            r = nnf.avg_pool2d(r * w, p) / wp.clamp(min=1e-12)
            w = wp
        return self.to_patches(r), self.to_patches(w)


# --- normalisation of the residual -----------------------------------------------------------------------------------
def coarse_scale(X_track: torch.Tensor, X_recon: torch.Tensor) -> torch.Tensor:
    """s_c [B, 1, 1, 1]: mean point norm of both coarse maps [B, 3, H, W] over all pixels (no mask)."""
    return pointmap_scale(torch.cat([X_track, X_recon], dim=1))


def pointmap_scale(xc: torch.Tensor) -> torch.Tensor:
    """``coarse_scale`` of both maps stacked as xc [B, 6, H, W] (track | recon), without a copy."""
    B, _, H, W = xc.shape
    X = xc.reshape(B, 2, 3, H, W)
    n = (X * X).sum(dim=2).sqrt()  # (linalg norm over dim 1 takes a slow path on CPU)
    return n.mean(dim=(1, 2, 3)).clamp(min=1e-6).view(-1, 1, 1, 1)


def add_blocks(X: torch.Tensor, d: torch.Tensor, p: int) -> torch.Tensor:
    """X [B, C, H, W] + d [B, C, H/p, W/p] upsampled to p x p constant blocks, in one broadcast add (no upsampled
    copy of d)."""
    B, C, H, W = X.shape
    return (X.reshape(B, C, H // p, p, W // p, p) + d[:, :, :, None, :, None]).view(B, C, H, W)


def tokens_to_grid(F: torch.Tensor, H: int, W: int) -> torch.Tensor:
    """Fused tokens [B, h*w, D] of an H x W image -> [B, D, h, w] (h/w = H/W, square patches)."""
    if F.ndim != 3:
        raise ConfigError(f"refiner: fused tokens must be [B, N, D], got {tuple(F.shape)}")
    B, N, D = F.shape
    p = math.sqrt(H * W / max(N, 1))
    h, w = round(H / p), round(W / p)
    if h * w != N:
        raise ConfigError(f"refiner: {N} fused tokens do not tile a {H} x {W} image with square patches")
    return F.transpose(1, 2).reshape(B, D, h, w)


def residual_target(out: PairOutput, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
    """(ΔX / s_c [B, 6, H, W], valid [B, 6, H, W] bool) of a backbone output and a data batch (keys X_track,
    X_recon, valid_i, valid_j). The ground truth is first put into the prediction's scale with the valid-mean-norm
    ratio of ``losses.pair_loss``; invalid pixels get residual 0."""
    from genie4d_core.semantic4d.losses import _mean_norm

    vi, vj = batch["valid_i"], batch["valid_j"]
    Xt, Xr = out.X_track.float(), out.X_recon.float()
    both_v = torch.cat([vi, vj], dim=2)
    s_pred = _mean_norm(torch.cat([Xt, Xr], dim=3), both_v)
    s_gt = _mean_norm(torch.cat([batch["X_track"], batch["X_recon"]], dim=3), both_v)
    G = torch.cat([batch["X_track"], batch["X_recon"]], dim=1) * (s_pred / s_gt)
    valid = torch.cat([vi[:, None].expand(-1, 3, -1, -1), vj[:, None].expand(-1, 3, -1, -1)], dim=1)
    r = (G - torch.cat([Xt, Xr], dim=1)) / coarse_scale(Xt, Xr)
    return torch.where(valid, r, torch.zeros_like(r)), valid


# --- wrapper ---------------------------------------------------------------------------------------------------------
class Refiner:
    """A trained denoiser + schedule: ``refine_outputs`` turns a coarse ``PairOutput`` into a refined one."""

    def __init__(self, cfg: RefinerConfig, denoiser: Denoiser | None = None) -> None:
        if cfg.heads not in REFINE_HEADS:
            raise ConfigError(f"refiner: heads must be one of {', '.join(REFINE_HEADS)}, got {cfg.heads!r}")
        self.cfg = cfg
        self.net = (denoiser or Denoiser(cfg)).eval()
        self.schedule = linear_schedule(cfg.train_steps, cfg.beta_start, cfg.beta_end)
        self.backbone_fingerprint: str | None = None
        """``backbone_fingerprint`` of the backbone it was trained on (from the checkpoint; None if unknown)."""
        self.path: Path | None = None
        """The checkpoint it was loaded from."""

    @torch.no_grad()
    def refine_residual(self, xc: torch.Tensor, F_i: torch.Tensor, F_j: torch.Tensor, steps: int | None = None,
                        eta: float | None = None, noise_scale: float | None = None) -> torch.Tensor:
        """xc [B, 6, H, W] coarse maps (track | recon) in the backbone's scale; F_i, F_j [B, D, h, w] token grids.
        Returns ΔX̂ [B, 6, H, W] in the same scale."""
        return self.net.from_patches(self.refine_state(xc, F_i, F_j, steps, eta, noise_scale))

    @torch.no_grad()
    def refine_state(self, xc: torch.Tensor, F_i: torch.Tensor, F_j: torch.Tensor, steps: int | None = None,
                     eta: float | None = None, noise_scale: float | None = None) -> torch.Tensor:
        """``refine_residual`` before the final (un)patching: ΔX̂ in the backbone's scale as the patch-space state
        [B, 6·s², H/u, W/u] (``Denoiser.from_patches`` gives the pixel map)."""
        K = check_steps(self.cfg.sample_steps if steps is None else steps)
        s_c = pointmap_scale(xc)
        cond = self.net.condition(xc / s_c, F_i, F_j)
        gen = torch.Generator().manual_seed(self.cfg.seed)

        B, _, H, W = xc.shape

        def x0_fn(z: torch.Tensor, t: int) -> torch.Tensor:
            return self.net(z, torch.full((B,), t, dtype=torch.long, device=xc.device), cond)

        x0 = sample(x0_fn, self.schedule, self.net.state_shape(B, H, W), K,
                    eta=self.cfg.eta if eta is None else eta, generator=gen, clip_x0=self.cfg.clip_x0,
                    noise_scale=self.cfg.init_noise_scale if noise_scale is None else noise_scale, predicts_x0=True,
                    device=xc.device)
        return x0 * (self.cfg.residual_std * s_c)

    def refine_outputs(self, out: PairOutput, fused_i: torch.Tensor | None = None,
                       fused_j: torch.Tensor | None = None, steps: int | None = None,
                       eta: float | None = None, noise_scale: float | None = None) -> PairOutput:
        """Refined copy of a backbone output: X_track / X_recon + ΔX̂ (X_track unchanged when ``cfg.heads`` is
        ``recon``), confidences (and fused tokens) unchanged.

        out: the ``PairwiseModel`` output (X_track, X_recon [B, 3, H, W]). fused_i, fused_j: the frames' fused tokens
        [B, h*w, D]; None takes ``out.F_fused_i`` / ``out.F_fused_j`` (set by ``PairwiseModel.forward``).
        steps: K (default ``cfg.sample_steps``); ConfigError for K <= 0. eta, noise_scale: override the config's
        eta / init_noise_scale for this call. H, W must be multiples of 2·unshuffle (8); the refiner is only
        meaningful on the backbone it was trained on (``check_backbone``) at its training resolution."""
        K = check_steps(self.cfg.sample_steps if steps is None else steps)
        fi = out.F_fused_i if fused_i is None else fused_i
        fj = out.F_fused_j if fused_j is None else fused_j
        if fi is None or fj is None:
            raise ConfigError("refiner: the fused tokens of frames i and j are needed (pass fused_i/fused_j or a "
                              "PairOutput from PairwiseModel.forward, which sets F_fused_i/F_fused_j)")
        Xt, Xr = out.X_track, out.X_recon
        if Xt.ndim != 4 or Xt.shape[1] != 3 or Xt.shape != Xr.shape:
            raise ConfigError(f"refiner: X_track and X_recon must both be [B, 3, H, W], got {tuple(Xt.shape)} "
                              f"and {tuple(Xr.shape)}")
        H, W = Xt.shape[-2:]
        Fi, Fj = tokens_to_grid(fi.float(), H, W), tokens_to_grid(fj.float(), H, W)
        if Fi.shape[1] != self.cfg.token_dim:
            raise ConfigError(f"refiner: fused tokens have width {Fi.shape[1]}, the refiner was trained on "
                              f"{self.cfg.token_dim} (RefinerConfig.token_dim)")
        xc = torch.cat([Xt, Xr], dim=1).float()
        d = self.net.state_maps(self.refine_state(xc, Fi, Fj, K, eta, noise_scale).to(Xt.dtype))  # [B, 6, H/p, W/p]
        p = self.cfg.residual_pool
        X_track = Xt if self.cfg.heads == "recon" else add_blocks(Xt, d[:, :3], p)
        return replace(out, X_track=X_track, X_recon=add_blocks(Xr, d[:, 3:], p))

    def parameter_count(self) -> int:
        return sum(p.numel() for p in self.net.parameters())

    def check_backbone(self, model: nn.Module) -> None:
        """ConfigError unless ``model`` (a ``PairwiseModel``) is the backbone this refiner was trained on: same
        token width and, when the checkpoint records it, the same weights (``backbone_fingerprint``)."""
        dim = model.cfg.dim
        if self.cfg.token_dim != dim:
            raise ConfigError(f"refiner {self.path}: trained on {self.cfg.token_dim}-wide tokens, this backbone has "
                              f"{dim}")
        if self.backbone_fingerprint is not None and self.backbone_fingerprint != backbone_fingerprint(model):
            raise ConfigError(f"refiner {self.path}: it was trained on the outputs of a different backbone "
                              "checkpoint (train one for this backbone: genie4d train refiner --backbone CKPT)")


def backbone_fingerprint(model: nn.Module) -> str:
    """SHA-1 of a backbone's weights rounded to float16 (identical for a float32 training checkpoint and its
    float16 export): the refiner is only meaningful on the backbone whose outputs it was trained on."""
    import hashlib

    h = hashlib.sha1()
    for k, v in sorted(model.state_dict().items()):
        h.update(k.encode())
        h.update(v.detach().to(torch.float16).contiguous().numpy().tobytes() if v.is_floating_point()
                 else v.detach().contiguous().numpy().tobytes())
    return h.hexdigest()


def refiner_config_from_dict(d: dict) -> RefinerConfig:
    known = RefinerConfig.__dataclass_fields__
    return RefinerConfig(**{k: v for k, v in d.items() if k in known})


def load_refiner(path: str | Path | None = None) -> Refiner | None:
    """The refiner of a checkpoint. path None = the shipped ``checkpoints/refiner.pt`` (None if absent); an explicit
    path that is missing or not a refiner checkpoint raises ConfigError. Weights stored as float16 are cast back."""
    if path is None:
        if not DEFAULT_CHECKPOINT.is_file():
            return None
        path = DEFAULT_CHECKPOINT
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"refiner checkpoint {p} does not exist")
    try:
        blob = torch.load(p, map_location="cpu", weights_only=False)
    except Exception as exc:  # any unreadable file is the user's bad path
        raise ConfigError(f"refiner checkpoint {p} could not be read: {exc}") from exc
    if not isinstance(blob, dict) or blob.get("kind") != "refiner" or "model" not in blob:
        raise ConfigError(f"{p} is not a genie4d refiner checkpoint (expected kind 'refiner' with model weights)")
    cfg = refiner_config_from_dict(blob["config"])
    net = Denoiser(cfg)
    try:
        net.load_state_dict({k: v.float() if v.is_floating_point() else v for k, v in blob["model"].items()})
    except RuntimeError as exc:
        raise ConfigError(f"refiner checkpoint {p}: weights do not fit its config: {exc}") from exc
    ref = Refiner(cfg, net)
    ref.backbone_fingerprint = blob.get("backbone_fingerprint")
    ref.path = p
    return ref


def refiner_checkpoint_blob(net: Denoiser, cfg: RefinerConfig, **extra: object) -> dict:
    """The dict saved by training (``kind`` marks it as a refiner checkpoint)."""
    return {"kind": "refiner", "model": net.state_dict(), "config": asdict(cfg), **extra}
