"""Training loop of the world model (``genie4d train world-model``).

One step: a batch of B object windows (L steps, see ``data``) is encoded to z (B, L, T, d); for every consecutive
pair inside the window (j = 1..L−2) the latent-action model quantises (z_j, z_{j+1}) and the predictor maps
(z_{j−1}, z_j, a_j) to ẑ_{j+1}. Loss

    L = ‖ẑ_{j+1} − sg[z_{j+1}]‖² + β·SIGReg(z) + λ_vq·L_vq + λ_dec·L_dec

(MSE per latent dimension; SIGReg over every window step's flattened latent; no EMA target network). With
probability ``context_dropout`` a pair's context z_{j−1} is replaced by z_j, so the code must carry the motion.
The decoder is trained on sg[z] (Chamfer of the local shape + centroid error), so it never shapes the
representation. Dead codes are restarted every ``restart_every`` steps. AdamW, cosine learning-rate decay,
gradient clipping, one thread.
Perception is frozen by construction: the inputs are the objects' 4D points (here ground-truth points of the
synthetic worlds, see ``data``), nothing upstream is trained.
"""
from __future__ import annotations

import csv
import json
import math
import subprocess
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from genie4d_core.errors import ConfigError
from genie4d_core.synth.scene import CLASS_IDS
from genie4d_core.worldmodel.data import AugmentConfig, DataConfig, WindowSampler, build_dataset
from genie4d_core.worldmodel.model import ModelConfig, WorldModel, chamfer_m, motion_features, pair_motion
from genie4d_core.worldmodel.sigreg import sigreg


@dataclass(frozen=True)
class TrainConfig:
    """Everything one training run depends on (stored in the checkpoint)."""

    model: ModelConfig = field(default_factory=ModelConfig)
    data: DataConfig = field(default_factory=DataConfig)
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    steps: int = 2400
    """Optimiser steps."""
    batch: int = 48
    """Windows per batch."""
    window: int = 6
    """L: steps per window (context + current + 4 future; short windows keep the 1-step motion a large part of
    the latent's variance)."""
    lr: float = 1e-3
    """AdamW peak learning rate (cosine decay to 5 %)."""
    weight_decay: float = 1e-4
    warmup: int = 100
    """Linear warm-up steps."""
    beta_sigreg: float = 10.0
    """β of SIGReg (on the un-scaled statistic of ``sigreg``)."""
    sigreg_projections: int = 512
    context_dropout: float = 0.5
    """Probability that a training pair's context step t−1 is replaced by z_t ("no motion seen yet", as on an
    object's first observation): the predictor cannot just extrapolate the velocity, so the latent action has to
    carry the motion."""
    lambda_vq: float = 1.0
    lambda_dec: float = 1.0
    motion_from_full: bool = False
    """The pair motion is measured on the windows' un-augmented point sets: the principal axis of a partial or
    subsampled set is too noisy for the yaw change (its spread under augmentation is as large as a turn's), and
    evaluation and the runner measure it on the observed sets as they come."""
    motion_noise_m: float = 0.0
    """σ of Gaussian noise added to the training pairs' measured step [m] (and, scaled by ``motion_noise_yaw_per_m``,
    to their yaw change) before the latent-action model sees it; the motion head's target stays the clean motion. A
    perception stage measures an object's step with a few cm of error (registration of changing partial views);
    without this the codebook only ever sees exact steps and takes that error for motion."""
    motion_noise_yaw_per_m: float = 1.0
    """Yaw noise σ [rad] per metre of ``motion_noise_m``."""
    lambda_motion: float = 1.0
    """Weight of the action motion head's loss (models with ``action_motion_head``): squared error of the decoded
    pair motion (``model.motion_features``); z_t enters the head detached."""
    grad_clip: float = 1.0
    restart_every: int = 50
    """Steps between dead-code restarts (0 = never)."""
    restart_until: float = 0.8
    """Fraction of the run after which codes are no longer restarted."""
    seed: int = 0
    threads: int = 1
    log_every: int = 25
    max_wall_s: float | None = None
    """Stop early (and save) once the run has taken this long [s]."""


def preset_config(name: str = "default", **overrides: object) -> TrainConfig:
    """``tiny`` (tests: 2 short scenes, small nets, 30 steps) or ``default`` (32 scenes × 60 s, 2400 steps; half
    the windows show what the semantic-4D runner perceived of the object, ``DataConfig.perceived``: the first run
    renders and runs the scenes once (about 25 CPU-minutes) and caches the views under ``build/wm_perceived``)."""
    if name == "tiny":
        cfg = TrainConfig(model=ModelConfig(token_dim=8, n_shape_tokens=1, point_hidden=16, mlp_hidden=32,
                                            action_dim=4, width=16, heads=2, depth=1, decoder_points=16,
                                            cond_dim=8, canonical_yaw=True,
                                            minor_axis_classes=(CLASS_IDS["pedestrian"],)),
                          data=DataConfig(seeds=(0, 1), duration_s=6.0, n_points=32),
                          augment=AugmentConfig(min_points=16), steps=30, batch=8, window=6, log_every=5,
                          sigreg_projections=64, restart_every=10, warmup=0)
    elif name == "default":
        ped, cyc = CLASS_IDS["pedestrian"], CLASS_IDS["cyclist"]
        cfg = TrainConfig(model=ModelConfig(canonical_yaw=True, minor_axis_classes=(ped,), heading_tracking=True,
                                            front_from_speed_classes=(ped, cyc), lam_motion=True,
                                            lam_latents="current", action_motion_head=True, motion_saturate=True,
                                            motion_head_sees_state=False),
                          data=DataConfig(seeds=tuple(range(32)), perceived=True),
                          augment=AugmentConfig(perceived_prob=0.5), motion_from_full=True,
                          seed=0)  # the dev-best of training seeds 0-3 (docs/experiments/world_model_perception)
    else:
        raise ConfigError(f"unknown world-model config {name!r}; expected tiny or default")
    from dataclasses import replace

    bad = sorted(set(overrides) - set(TrainConfig.__dataclass_fields__))
    if bad:
        raise ConfigError(f"unknown TrainConfig field(s): {', '.join(bad)}")
    cfg = replace(cfg, **overrides)
    if max(cfg.data.seeds) >= 1000:
        raise ConfigError("training seeds must be < 1000 (>= 1000 is the held-out benchmark)")
    if cfg.steps < 1 or cfg.batch < 2 or cfg.window < 3:
        raise ConfigError(f"steps={cfg.steps}, batch={cfg.batch}, window={cfg.window}: need >= 1, >= 2, >= 3")
    return cfg


def window_losses(model: WorldModel, points: torch.Tensor, cfg: TrainConfig,
                  generator: torch.Generator | None = None,
                  motion_points: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
    """points (B, L, n, 3) relative to the anchor -> loss terms (``total``, ``pred``, ``sigreg``, ``vq``, ``dec``,
    and ``motion`` with an action motion head) and ``codes`` (B·(L−2),) of the pairs. The pair motion (latent-action
    input, motion-head target) is measured on ``motion_points`` (B, L, m, 3) when given (``TrainConfig.
    motion_from_full``: the un-augmented point sets), else on ``points``."""
    L = points.shape[1]
    z = model.encoder(points)  # (B, L, T, d)
    zt, zn = z[:, 1:-1].flatten(0, 1), z[:, 2:].flatten(0, 1)  # (B(L-2), T, d)
    need_motion = model.cfg.lam_motion or model.cfg.action_motion_head
    mp = points if motion_points is None else motion_points
    motion = pair_motion(mp[:, 1:-1].flatten(0, 1), mp[:, 2:].flatten(0, 1)) if need_motion else None
    seen = motion
    if motion is not None and model.training and cfg.motion_noise_m > 0:
        sigma = torch.tensor([cfg.motion_noise_m] * 3 + [cfg.motion_noise_m * cfg.motion_noise_yaw_per_m],
                             dtype=motion.dtype, device=motion.device)
        seen = motion + sigma * torch.randn(motion.shape, generator=generator).to(motion.device)
    vq = model.lam(zt, zn, seen if model.cfg.lam_motion else None)
    ctx = torch.stack([z[:, j - 1:j + 1] for j in range(1, L - 1)], dim=1).flatten(0, 1)  # (B(L-2), 2, T, d)
    if model.training and cfg.context_dropout > 0:
        drop = (torch.rand(len(ctx), generator=generator) < cfg.context_dropout).to(ctx.device)
        ctx = torch.cat([torch.where(drop[:, None, None], ctx[:, 1], ctx[:, 0])[:, None], ctx[:, 1:]], dim=1)
    pred = model.predictor(ctx[:, -model.cfg.context:], vq.quantized)
    l_pred = (pred - zn.detach()).pow(2).mean()
    l_sig = sigreg(z.flatten(0, 1).flatten(1), cfg.sigreg_projections, generator=generator)
    dec, cen = model.decoder(z.detach().flatten(0, 1))
    tgt = points.flatten(0, 1)
    tc = tgt.mean(dim=1)
    l_dec = chamfer_m(dec - cen[:, None], tgt - tc[:, None]).mean() + (cen - tc).abs().sum(dim=1).mean()
    total = l_pred + cfg.beta_sigreg * l_sig + cfg.lambda_vq * vq.loss + cfg.lambda_dec * l_dec
    out = {"pred": l_pred, "sigreg": l_sig, "vq": vq.loss, "dec": l_dec, "codes": vq.index}
    if model.cfg.action_motion_head:
        assert motion is not None
        target = motion_features(motion, model.cfg)
        l_mot = (model.lam.decode_motion(vq.quantized, zt.detach()) - target).pow(2).mean()
        total = total + cfg.lambda_motion * l_mot
        out["motion"] = l_mot
    return {"total": total, **out}


def git_hash() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                              cwd=Path(__file__).parent, timeout=5).stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


@dataclass
class TrainResult:
    checkpoint: Path
    rows: list[dict]
    wall_s: float
    parameters: dict[str, int]


def _lr(cfg: TrainConfig, step: int) -> float:
    if step < cfg.warmup:
        return cfg.lr * (step + 1) / cfg.warmup
    p = (step - cfg.warmup) / max(cfg.steps - cfg.warmup, 1)
    return cfg.lr * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * min(p, 1.0))))


def train(cfg: TrainConfig, out_dir: str | Path, progress: bool = True, device: str = "cpu") -> TrainResult:
    """Train from scratch; writes OUT/checkpoint.pt (model + config + git hash + metrics), metrics.csv, metrics.json.
    device: ``cpu`` / ``cuda`` / ``auto`` (the random draws stay on the CPU generator, so a seed gives the same
    batches on every device). One process: SIGReg, the VQ usage and the encoder's BatchNorm are statistics of the
    whole batch, which data-parallel shards would change."""
    from genie4d_core.compute.device import resolve_device
    from genie4d_core.compute.distributed import refuse_distributed

    refuse_distributed("world-model training", "SIGReg, the codebook usage and BatchNorm are whole-batch statistics")
    dev = resolve_device(device)
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    trajs = build_dataset(cfg.data)
    if cfg.data.perceived:
        from genie4d_core.worldmodel.perceived import with_perceived_views

        trajs = with_perceived_views(trajs, cfg.data)
    sampler = WindowSampler(trajs, cfg.window, seed=cfg.seed, augment=cfg.augment, **cfg.model.frame_kwargs())
    model = WorldModel(cfg.model).to(dev)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    gen = torch.Generator().manual_seed(cfg.seed)
    rows: list[dict] = []
    data_s = time.perf_counter() - t_start
    bar = None
    if progress:
        try:
            from tqdm import tqdm

            bar = tqdm(total=cfg.steps, desc="world-model", mininterval=5.0)
        except ImportError:
            bar = None
    counts = np.zeros(cfg.model.n_codes, np.int64)
    step = 0
    for step in range(cfg.steps):
        for g in opt.param_groups:
            g["lr"] = _lr(cfg, step)
        b = sampler.sample(cfg.batch)
        model.train()
        losses = window_losses(model, torch.from_numpy(b["points"]).to(dev), cfg, gen,
                               torch.from_numpy(b["points_full"]).to(dev) if cfg.motion_from_full else None)
        opt.zero_grad(set_to_none=True)
        losses["total"].backward()
        gn = torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
        opt.step()
        counts += np.bincount(losses["codes"].cpu().numpy(), minlength=cfg.model.n_codes)
        restarted: list[int] = []
        if cfg.restart_every and (step + 1) % cfg.restart_every == 0 and step < cfg.restart_until * cfg.steps:
            restarted = model.lam.vq.restart_dead_codes(generator=gen)
        if bar is not None:
            bar.update(1)
        if (step + 1) % cfg.log_every == 0 or step == cfg.steps - 1:
            p = counts / max(counts.sum(), 1)
            row = {"step": step + 1, "wall_s": round(time.perf_counter() - t_start, 2), "lr": _lr(cfg, step),
                   **{k: float(v.detach()) for k, v in losses.items() if k != "codes"}, "grad_norm": float(gn),
                   "codes_used": int((counts > 0).sum()),
                   "perplexity": float(np.exp(-(p[p > 0] * np.log(p[p > 0])).sum())),
                   "restarted": len(restarted)}
            rows.append(row)
            counts[:] = 0
            if bar is not None:
                bar.set_postfix(pred=f"{row['pred']:.4f}", sig=f"{row['sigreg']:.4f}", codes=row["codes_used"])
        if cfg.max_wall_s is not None and time.perf_counter() - t_start > cfg.max_wall_s:
            break
    if bar is not None:
        bar.close()
    recalibrate_norm(model, sampler, cfg.batch)
    model.cpu()
    wall = time.perf_counter() - t_start
    ckpt = out / "checkpoint.pt"
    save_checkpoint(ckpt, model, cfg, {"steps_done": step + 1, "wall_s": wall, "data_s": data_s,
                                       "last": rows[-1] if rows else {}, "git": git_hash(),
                                       "n_trajectories": len(trajs)})
    with open(out / "metrics.csv", "w", newline="") as f:
        if rows:
            w = csv.DictWriter(f, fieldnames=list(rows[0]))
            w.writeheader()
            w.writerows(rows)
    (out / "metrics.json").write_text(json.dumps({"rows": rows, "wall_s": wall, "config": asdict(cfg)}, indent=1))
    return TrainResult(ckpt, rows, wall, model.parameter_counts())


@torch.no_grad()
def recalibrate_norm(model: WorldModel, sampler: WindowSampler, batch: int, n_batches: int = 30) -> None:
    """Re-estimate the encoder BatchNorm's running statistics with the final weights (cumulative average over
    ``n_batches`` training batches): the running averages kept during training lag behind the changing encoder,
    and inference uses them."""
    norm = model.encoder.norm
    norm.reset_running_stats()
    momentum, norm.momentum = norm.momentum, None
    model.eval()
    norm.train()
    for _ in range(n_batches):
        model.encoder(torch.from_numpy(sampler.sample(batch)["points"]).to(norm.running_mean.device))
    norm.momentum = momentum
    model.eval()


def save_checkpoint(path: str | Path, model: WorldModel, cfg: TrainConfig, info: dict) -> Path:
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    torch.save({"format": "genie4d-worldmodel-1", "model": model.state_dict(), "config": asdict(cfg), "info": info}, p)
    return p


def _config_from_dict(d: dict) -> TrainConfig:
    data = dict(d["data"])
    data["seeds"] = tuple(data["seeds"])
    model = dict(d["model"])
    for k in ("minor_axis_classes", "motion_aligned_classes", "front_from_speed_classes"):
        model[k] = tuple(model.get(k, ()))
    return TrainConfig(**{**d, "model": ModelConfig(**model), "data": DataConfig(**data),
                          "augment": AugmentConfig(**d["augment"])})


def load_checkpoint(path: str | Path) -> tuple[WorldModel, TrainConfig, dict]:
    """(model in eval mode, its TrainConfig, info) from a checkpoint; ConfigError when missing or not ours."""
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"world-model checkpoint {p} does not exist (train one with `genie4d train world-model`)")
    try:
        blob = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as e:  # any unpickling failure means the file is not a checkpoint
        raise ConfigError(f"{p} is not a readable world-model checkpoint: {e}") from e
    if not isinstance(blob, dict) or blob.get("format") != "genie4d-worldmodel-1":
        raise ConfigError(f"{p} is not a genie4d world-model checkpoint (format {blob.get('format')!r})"
                          if isinstance(blob, dict) else f"{p} is not a genie4d world-model checkpoint")
    cfg = _config_from_dict(blob["config"])
    model = WorldModel(cfg.model)
    model.load_state_dict(blob["model"])
    return model.eval(), cfg, blob.get("info", {})
