"""Training of the diffusion refiner (``genie4d train refiner``) on top of the FROZEN semantic-4D backbone.

1. ``build_cache``: the frozen backbone (a ``train.load_checkpoint`` checkpoint, default the shipped
   ``checkpoints/adapter_semloss.pt``) runs once over ``pairs`` (reference, target) pairs drawn by
   ``data.PairSampler`` from the training sequences (seeds 0-7); kept per pair: the coarse pointmaps of both heads
   (float16), the fused tokens of both frames (float16), the normalised residual target ΔX / s_c (float16, see
   ``refiner``) and the validity masks. Saved as ``OUT/cache.pt`` and reused by ``--resume`` / later runs with the
   same backbone, data and pair count.
2. ``train_refiner``: ε-prediction DDPM training of ``refiner.Denoiser`` on random cache batches: AdamW, cosine
   learning-rate decay with warm-up, gradient clipping, deterministic seeding, checkpoints (denoiser + optimizer +
   RNG states + config + git hash) with resume, a tqdm bar, ``metrics.csv`` / ``metrics.json`` beside the
   checkpoint, and an optional float16 export (what ships as ``checkpoints/refiner.pt``).
"""
from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

from genie4d_core.errors import ConfigError
from genie4d_core.lr_schedule import warmup_cosine
from genie4d_core.semantic4d.data import DataConfig, PairSampler, collate
from genie4d_core.semantic4d.refiner import (
    CHECKPOINT_DIR,
    Denoiser,
    RefinerConfig,
    backbone_fingerprint,
    check_config,
    linear_schedule,
    pointmap_scale,
    q_sample,
    refiner_checkpoint_blob,
    refiner_config_from_dict,
    residual_target,
    tokens_to_grid,
)
from genie4d_core.semantic4d.train import (
    git_hash,
    load_checkpoint,
    resumed_rows,
    seed_everything,
    write_metrics_files,
)

DEFAULT_BACKBONE = CHECKPOINT_DIR / "adapter_semloss.pt"
DEFAULT_STEPS = 28800
"""Optimiser steps of the ``default`` preset (the shipped refiner's)."""


@dataclass(frozen=True)
class RefinerTrainConfig:
    """Everything one refiner training run depends on (stored in every checkpoint)."""

    refiner: RefinerConfig = field(default_factory=RefinerConfig)
    """Denoiser sizes and schedule (``residual_std`` and ``clip_x0`` are set from the cache at the start)."""
    data: DataConfig = field(default_factory=DataConfig)
    """Training sequences and pair sampling (the backbone's training data: tum-dynamic seeds 0-7)."""
    pairs: int = 2400
    """Frame pairs in the frozen-backbone cache."""
    steps: int = 6000
    """Optimiser steps."""
    batch: int = 8
    """Pairs per step."""
    lr: float = 1e-3
    """Peak AdamW learning rate (linear warm-up over ``warmup`` steps, cosine decay to 5 % of it)."""
    warmup: int = 200
    """Warm-up steps."""
    weight_decay: float = 0.01
    """AdamW weight decay."""
    grad_clip: float = 1.0
    """Max global gradient norm."""
    seed: int = 0
    """Seed of torch / numpy / python RNGs, of the pair sampler and of the batch sampler."""
    log_every: int = 25
    """Steps between metrics-log rows."""
    ckpt_every: int = 500
    """Steps between checkpoints (the final step is always saved)."""
    threads: int = 1
    """torch intra-op threads."""


def preset_refiner_config(name: str = "default", **overrides: object) -> RefinerTrainConfig:
    """``tiny`` (tests: 64 x 48 frames of one short sequence, a few pairs, small net) or ``default`` (what ships:
    the residual diffused at 1/4 resolution, 16 / 32 channels, 28 800 steps, initial-noise temperature 0.5, the
    refined output used on the reconstruction head only — chosen on validation for the 13,000-step
    backbone, where refining the tracking head too cost APD)."""
    if name == "tiny":
        data = DataConfig(seeds=(0,), duration_s=1.0, resolution_scale=0.1, clip_len=4, strides=(1, 2), multiple=8)
        cfg = RefinerTrainConfig(refiner=RefinerConfig(token_dim=32, ch0=16, ch1=32), data=data, pairs=6, steps=20,
                                 batch=4, lr=3e-3, warmup=2, log_every=1, ckpt_every=10)
    elif name == "default":
        cfg = RefinerTrainConfig(refiner=RefinerConfig(residual_pool=4, ch0=16, ch1=32, init_noise_scale=0.5,
                                                       heads="recon"), steps=DEFAULT_STEPS)
    else:
        raise ConfigError(f"unknown refiner config {name!r}; expected tiny or default")
    return replace(cfg, **overrides) if overrides else cfg


def train_config_from_dict(d: dict) -> RefinerTrainConfig:
    data = dict(d["data"])
    data["seeds"], data["strides"] = tuple(data["seeds"]), tuple(data["strides"])
    top = {k: v for k, v in d.items() if k not in ("refiner", "data")}
    return RefinerTrainConfig(refiner=refiner_config_from_dict(d["refiner"]), data=DataConfig(**data), **top)


# --- frozen-backbone cache -------------------------------------------------------------------------------------------
@dataclass
class RefinerCache:
    """Frozen-backbone outputs of N training pairs (tensors on CPU)."""

    xc: torch.Tensor
    """[N, 6, H, W] float16 coarse pointmaps (track | recon), backbone scale."""
    F_i: torch.Tensor
    """[N, h*w, D] float16 fused tokens of frame i."""
    F_j: torch.Tensor
    """[N, h*w, D] float16 fused tokens of frame j."""
    r: torch.Tensor
    """[N, 6, H, W] float16 normalised residual ΔX / s_c (0 at invalid pixels)."""
    valid: torch.Tensor
    """[N, 2, H, W] bool validity of frame i (track) and frame j (recon)."""
    key: dict
    """What the cache was built from (backbone path + step, data config, pair count, seed)."""

    def __len__(self) -> int:
        return int(self.xc.shape[0])

    def batch(self, idx: torch.Tensor) -> dict[str, torch.Tensor]:
        """float32 batch: xc [B,6,H,W], F_i/F_j [B,D,h,w], r [B,6,H,W], valid6 [B,6,H,W] bool."""
        xc = self.xc[idx].float()
        H, W = xc.shape[-2:]
        v = self.valid[idx]
        return {"xc": xc, "F_i": tokens_to_grid(self.F_i[idx].float(), H, W),
                "F_j": tokens_to_grid(self.F_j[idx].float(), H, W), "r": self.r[idx].float(),
                "valid6": torch.cat([v[:, :1].expand(-1, 3, -1, -1), v[:, 1:].expand(-1, 3, -1, -1)], dim=1)}


def load_backbone(backbone: str | Path | tuple) -> tuple[torch.nn.Module, object, dict]:
    """(frozen model in eval mode, its TrainConfig, key dict) from a checkpoint path or a (model, TrainConfig)."""
    if isinstance(backbone, tuple):
        model, bcfg = backbone
        key = {"backbone": "in-memory"}
    else:
        model, bcfg, blob = load_checkpoint(backbone)
        key = {"backbone": str(Path(backbone).resolve()), "backbone_step": int(blob.get("step", -1))}
    for p in model.parameters():
        p.requires_grad_(False)
    return model.eval(), bcfg, key


@torch.no_grad()
def build_cache(backbone: str | Path | tuple, data: DataConfig, pairs: int, seed: int = 0,
                progress: bool = False) -> RefinerCache:
    """Run the frozen backbone over ``pairs`` sampled training pairs (see the module docstring)."""
    from genie4d_core.semantic4d.encoders import FeatureCache, build_encoder

    if pairs < 1:
        raise ConfigError(f"refiner cache: need at least 1 pair, got {pairs}")
    if any(s >= 1000 for s in data.seeds):
        raise ConfigError(f"refiner cache: training seeds must stay below the held-out base 1000, got {data.seeds}")
    model, bcfg, key = load_backbone(backbone)
    feats = FeatureCache(build_encoder(bcfg.encoder), max_items=4096) if bcfg.model.use_adapter else None
    sampler = PairSampler(data, seed=seed)
    xcs, fis, fjs, rs, vs = [], [], [], [], []
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=pairs, desc="refiner cache (frozen backbone)", unit="pair")
    for _ in range(pairs):
        q, pair = sampler.sample()
        b = collate([pair])
        si = sj = None
        if feats is not None:
            si = feats.get((q, int(b["i"][0])), b["img_i"][0])[None]
            sj = feats.get((q, int(b["j"][0])), b["img_j"][0])[None]
        o = model(b["img_i"], b["img_j"], si, sj)
        r, _ = residual_target(o, b)
        xcs.append(torch.cat([o.X_track, o.X_recon], dim=1).half())
        fis.append(o.F_fused_i.half())
        fjs.append(o.F_fused_j.half())
        rs.append(r.half())
        vs.append(torch.stack([b["valid_i"], b["valid_j"]], dim=1))
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    key = {**key, "data": asdict(data), "pairs": int(pairs), "seed": int(seed)}
    return RefinerCache(torch.cat(xcs), torch.cat(fis), torch.cat(fjs), torch.cat(rs), torch.cat(vs), key)


def save_cache(cache: RefinerCache, path: Path) -> Path:
    tmp = path.with_suffix(".tmp")
    torch.save(asdict(cache), tmp)
    tmp.replace(path)
    return path


def load_cache(path: Path) -> RefinerCache | None:
    if not path.is_file():
        return None
    d = torch.load(path, map_location="cpu", weights_only=False)
    return RefinerCache(**d)


def residual_stats(cache: RefinerCache) -> tuple[float, float]:
    """(std of ΔX / s_c over valid pixels, 99.99th percentile of |ΔX / s_c| / std) over up to 256 evenly spaced
    pairs of the cache."""
    sel = torch.linspace(0, len(cache) - 1, min(len(cache), 256)).round().long().unique()
    valid = cache.valid[sel]
    v = torch.cat([valid[:, :1].expand(-1, 3, -1, -1), valid[:, 1:].expand(-1, 3, -1, -1)], dim=1)
    vals = cache.r[sel][v].float()
    if vals.numel() == 0:
        raise ConfigError("refiner cache has no valid pixels")
    std = float(vals.pow(2).mean().sqrt().clamp(min=1e-6))
    sub = vals[:: max(1, vals.numel() // 2_000_000)].abs() / std
    return std, float(torch.quantile(sub, 0.9999))


# --- training --------------------------------------------------------------------------------------------------------
def denoise_loss(net: Denoiser, sched, b: dict[str, torch.Tensor], cfg: RefinerConfig, t: torch.Tensor,
                 noise: torch.Tensor) -> torch.Tensor:
    """Masked x0-MSE of a cache batch (the denoiser is x0-parameterised, see ``refiner.Denoiser``): valid pixels
    weight 1, invalid ones ``invalid_weight`` (for ``residual_pool`` > 1: against the block means, each block
    weighted by its mean pixel weight, see ``Denoiser.state_target``). t [B] int64, noise of the state's shape
    [B, 6·s², H/u, W/u] (patch space)."""
    s_c = pointmap_scale(b["xc"])
    cond = net.condition(b["xc"] / s_c, b["F_i"], b["F_j"])
    x0, w = net.state_target(b["r"] / cfg.residual_std,
                             torch.where(b["valid6"], 1.0, max(cfg.invalid_weight, 1e-6)))
    z = q_sample(sched, x0, t, noise)
    x0_hat = net(z, t, cond)
    return ((x0_hat - x0).pow(2) * w).sum() / w.sum()


def lr_at(step: int, cfg: RefinerTrainConfig) -> float:
    return warmup_cosine(step, cfg.steps, cfg.lr, 0.05, cfg.warmup)


@dataclass
class RefinerTrainResult:
    checkpoint: Path
    rows: list[dict]
    wall_s: float
    cache_s: float
    parameters: int
    exported: Path | None = None


def save_refiner_checkpoint(path: Path, net: Denoiser, opt: torch.optim.Optimizer | None, cfg: RefinerTrainConfig,
                            step: int, batch_rng: dict | None, wall_s: float, cache_key: dict,
                            fingerprint: str | None = None) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    blob = refiner_checkpoint_blob(net, cfg.refiner, train_config=asdict(cfg), step=step, git=git_hash(),
                                   wall_s=wall_s, cache=cache_key, torch_rng=torch.get_rng_state(),
                                   batch_rng=batch_rng, parameters=sum(p.numel() for p in net.parameters()),
                                   backbone_fingerprint=fingerprint)
    if opt is not None:
        blob["optimizer"] = opt.state_dict()
    tmp = path.with_suffix(".tmp")
    torch.save(blob, tmp)
    tmp.replace(path)
    return path


SAMPLING_FIELDS = ("sample_steps", "eta", "init_noise_scale", "seed", "heads")


def export_refiner(src: str | Path, dst: str | Path, **sampling: object) -> Path:
    """Copy a refiner checkpoint without optimizer/RNG state, weights as float16 (``load_refiner`` casts back).
    ``sampling``: new defaults of the inference-only fields (sample_steps, eta, init_noise_scale, seed, heads); they
    do not touch the trained weights."""
    bad = set(sampling) - set(SAMPLING_FIELDS)
    if bad:
        raise ConfigError(f"export_refiner: only {', '.join(SAMPLING_FIELDS)} can be changed at export, got {bad}")
    blob = torch.load(src, map_location="cpu", weights_only=False)
    for k in ("optimizer", "torch_rng", "batch_rng"):
        blob.pop(k, None)
    blob["config"] = {**blob["config"], **sampling}
    blob["model"] = {k: v.half() if v.is_floating_point() else v for k, v in blob["model"].items()}
    blob["stored_dtype"] = "float16"
    dst = Path(dst)
    dst.parent.mkdir(parents=True, exist_ok=True)
    torch.save(blob, dst)
    return dst


def train_refiner(cfg: RefinerTrainConfig, out_dir: str | Path, *, backbone: str | Path | tuple = DEFAULT_BACKBONE,
                  resume: str | Path | None = None, export: str | Path | None = None, progress: bool = True,
                  on_step: Callable[[int, dict], None] | None = None, device: str = "cpu") -> RefinerTrainResult:
    """Train ``cfg.steps`` steps; writes OUT/{cache.pt, checkpoint.pt, metrics.csv, metrics.json} (+ ``export``).

    backbone: frozen backbone checkpoint path (or an in-memory (model, TrainConfig) pair, tests). resume: a
    checkpoint of THIS run to continue from (denoiser, optimizer, RNG states, step). device: where the denoiser
    trains (``cpu`` / ``cuda`` / ``auto``; the cache is built on the CPU and the noise drawn from the CPU generator,
    so a seed gives the same draws on every device). One process (the frozen-backbone cache is built once)."""
    from genie4d_core.compute.device import resolve_device
    from genie4d_core.compute.distributed import refuse_distributed

    refuse_distributed("refiner training", "its frozen-backbone cache is built by one process")
    dev = resolve_device(device)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(max(1, cfg.threads))
    seed_everything(cfg.seed)
    if cfg.steps < 1 or cfg.batch < 1:
        raise ConfigError(f"refiner training needs steps >= 1 and batch >= 1, got {cfg.steps} and {cfg.batch}")
    check_config(cfg.refiner)  # before the minutes-long cache build
    t_cache = time.perf_counter()
    cpath = out / "cache.pt"
    cache = load_cache(cpath) if not isinstance(backbone, tuple) else None
    want = {"data": asdict(cfg.data), "pairs": int(cfg.pairs), "seed": int(cfg.seed)}
    if not isinstance(backbone, tuple):
        want["backbone"] = str(Path(backbone).resolve())
    if cache is None or any(cache.key.get(k) != v for k, v in want.items()):
        cache = build_cache(backbone, cfg.data, cfg.pairs, cfg.seed, progress=progress)
        if not isinstance(backbone, tuple):
            save_cache(cache, cpath)
    cache_s = time.perf_counter() - t_cache
    fingerprint = backbone_fingerprint(load_backbone(backbone)[0])
    std, q = residual_stats(cache)
    token_dim = int(cache.F_i.shape[-1])
    rcfg = replace(cfg.refiner, residual_std=std, clip_x0=float(max(4.0, math.ceil(q))), token_dim=token_dim)
    cfg = replace(cfg, refiner=rcfg)
    net = Denoiser(rcfg)
    sched = linear_schedule(rcfg.train_steps, rcfg.beta_start, rcfg.beta_end)
    rng = np.random.default_rng([int(cfg.seed), 0xD1FF])
    step0, rows, wall0 = 0, [], 0.0
    blob = None
    if resume is not None:
        rp = Path(resume)
        if not rp.is_file():
            raise ConfigError(f"--resume {rp}: no such checkpoint")
        blob = torch.load(rp, map_location="cpu", weights_only=False)
        if blob.get("kind") != "refiner" or "optimizer" not in blob:
            raise ConfigError(f"--resume {rp}: not a refiner training checkpoint (with optimizer state)")
        net.load_state_dict(blob["model"])
        torch.set_rng_state(blob["torch_rng"])
        rng.bit_generator.state = blob["batch_rng"]
        step0, wall0 = int(blob["step"]), float(blob.get("wall_s", 0.0))
        rows = resumed_rows(out, step0)
    net.to(dev)
    opt = torch.optim.AdamW(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    if blob is not None:
        opt.load_state_dict(blob["optimizer"])
    ckpt = out / "checkpoint.pt"
    net.train()
    t0 = time.perf_counter()
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=cfg.steps, initial=step0, desc="train refiner", unit="step")
    n = len(cache)
    for step in range(step0 + 1, cfg.steps + 1):
        idx = torch.from_numpy(rng.integers(0, n, size=cfg.batch))
        b = cache.batch(idx)
        t = torch.randint(0, rcfg.train_steps, (cfg.batch,))
        noise = (net.to_patches(torch.randn_like(b["r"])) if rcfg.residual_pool == 1
                 else torch.randn(net.state_shape(cfg.batch, *b["r"].shape[-2:])))
        b, t, noise = {k: v.to(dev) for k, v in b.items()}, t.to(dev), noise.to(dev)
        for g in opt.param_groups:
            g["lr"] = lr_at(step, cfg)
        loss = denoise_loss(net, sched, b, rcfg, t, noise)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        gnorm = float(torch.nn.utils.clip_grad_norm_(net.parameters(), cfg.grad_clip))
        opt.step()
        lv = float(loss.detach())
        if not math.isfinite(lv):
            raise ConfigError(f"refiner training diverged at step {step} (loss {lv}); lower --lr")
        if step % cfg.log_every == 0 or step == cfg.steps:
            rows.append({"step": step, "loss": round(lv, 6), "lr": round(lr_at(step, cfg), 8),
                         "grad_norm": round(gnorm, 4), "wall_s": round(wall0 + time.perf_counter() - t0, 2)})
        if on_step is not None:
            on_step(step, {"loss": lv})
        if bar is not None:
            bar.update(1)
            bar.set_postfix(loss=f"{lv:.4f}")
        if step % cfg.ckpt_every == 0 or step == cfg.steps:
            save_refiner_checkpoint(ckpt, net, opt, cfg, step, rng.bit_generator.state,
                                    wall0 + time.perf_counter() - t0, cache.key, fingerprint)
            write_metrics(out, rows, cfg)
    if bar is not None:
        bar.close()
    write_metrics(out, rows, cfg)
    exported = export_refiner(ckpt, export) if export is not None else None
    return RefinerTrainResult(ckpt, rows, wall0 + time.perf_counter() - t0, cache_s,
                              sum(p.numel() for p in net.parameters()), exported)


def write_metrics(out: Path, rows: list[dict], cfg: RefinerTrainConfig) -> None:
    write_metrics_files(out, rows, {"config": asdict(cfg), "git": git_hash()})
