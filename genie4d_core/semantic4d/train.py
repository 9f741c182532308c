"""Training loop of the pairwise semantic-4D model (``genie4d train semantic4d``).

AdamW (lr 5e-5 default), batch 1, gradient clipping, optional bf16 autocast, deterministic seeding, checkpoints
holding the model + optimizer state, the full config and the git hash, resume from a checkpoint, a tqdm progress
bar with the loss terms and a metrics log (``metrics.csv`` + ``metrics.json``) beside the checkpoint.

Variants (the seed's ablation): ``baseline`` (no adapter, no L_sem), ``adapter`` (+ Semantic Injection Adapter),
``adapter_semloss`` (+ semantic-consistency loss).
"""
from __future__ import annotations

import contextlib
import csv
import json
import os
import random
import subprocess
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

from genie4d_core.errors import ConfigError
from genie4d_core.lr_schedule import SCHEDULES, scheduled_lr
from genie4d_core.semantic4d.data import DataConfig, PairSampler, PairStream, collate
from genie4d_core.semantic4d.encoders import EncoderConfig, FeatureCache, build_encoder
from genie4d_core.semantic4d.losses import LossConfig, pair_loss
from genie4d_core.semantic4d.model import ModelConfig, PairwiseModel, load_state_with_new_modules

VARIANTS = ("baseline", "adapter", "adapter_semloss", "slam")
"""Ablation variants: no adapter / + adapter / + semantic loss / + the SLAM's depth priors and poses as inputs."""
PRESETS = ("tiny", "default", "large")
"""Size presets: ``tiny`` (tests), ``default`` (the shipped models, one CPU), ``large`` (the one-GPU recipe)."""
SEM_CHANNELS = {"efficientnet-lite0": {8: 40, 16: 112}}
LAMBDA_SEM = 2.0
"""Weight of the semantic-consistency loss in the ``adapter_semloss`` variant. Chosen on validation
seeds 2000-2001 among 0.1 / 0.5 / 2.0 (training seeds 0 and 1 of the shipped recipe): mean APD@0.3 61.25 / 61.36 /
61.45 % (the adapter alone 61.26 %) and APD@0.3 on moving points 3.2 / 3.5 / 4.7 % (adapter 3.1 %); the
checkpoints shipped before that day used 0.1."""


@dataclass(frozen=True)
class TrainConfig:
    """Everything one training run depends on (stored in every checkpoint)."""

    model: ModelConfig = field(default_factory=ModelConfig)
    """Model sizes (``use_adapter`` distinguishes baseline and adapter variants)."""
    loss: LossConfig = field(default_factory=LossConfig)
    """Loss weights (``lambda_sem`` > 0 for the semantic-loss variant)."""
    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    """Frozen semantic encoder (used by the adapter and by L_sem)."""
    data: DataConfig = field(default_factory=DataConfig)
    """Training sequences and clip sampling."""
    steps: int = 2000
    """Optimiser steps (``batch`` pairs each)."""
    batch: int = 1
    """Pairs per optimiser step over all processes (the global batch; a multiple of the torchrun process count).
    The loss is the mean over the batch's pairs."""
    lr: float = 5e-5
    """AdamW learning rate (the peak of ``lr_schedule``)."""
    lr_schedule: str = "constant"
    """``constant`` (``lr`` at every step) or ``cosine`` (half a cosine from ``lr`` down to ``lr * lr_final_scale``
    at the last step, no warm-up: the schedule of a fine-tuning phase that starts from a trained checkpoint)."""
    lr_final_scale: float = 0.1
    """Final learning rate of the ``cosine`` schedule as a fraction of ``lr``."""
    weight_decay: float = 0.05
    """AdamW weight decay."""
    grad_clip: float = 1.0
    """Max global gradient norm."""
    bf16: bool = False
    """bf16 autocast for the forward pass (CPU autocast; off by default)."""
    seed: int = 0
    """Seed of torch / numpy / python RNGs and of the pair sampler."""
    log_every: int = 10
    """Steps between metrics-log rows."""
    ckpt_every: int = 500
    """Steps between checkpoints (the final step is always saved)."""
    threads: int = 1
    """torch intra-op threads (1 is fastest for this small model on a shared 2-core CPU)."""


def preset_config(name: str = "default", variant: str = "adapter_semloss", **overrides: object) -> TrainConfig:
    """``tiny`` (tests: 64x48 random-conv features, 2 tiny seeds), ``default`` (160x120 tum-dynamic,
    EfficientNet-Lite0 stride 8) or ``large`` (320x240, width 256, depth 4+4, 128 scenes, batch 8: meant for one
    GPU); ``variant`` in VARIANTS; overrides replace TrainConfig fields."""
    if variant not in VARIANTS:
        raise ConfigError(f"unknown variant {variant!r}; expected one of {', '.join(VARIANTS)}")
    if name == "tiny":
        enc = EncoderConfig(name="random-conv", random_conv_channels=16)
        model = ModelConfig(patch_size=8, dim=32, enc_depth=1, dec_depth=1, heads=4, mlp_ratio=2.0,
                            adapter_heads=8, sem_channels=16)
        data = DataConfig(seeds=(0,), duration_s=1.0, resolution_scale=0.1, clip_len=4, strides=(1, 2),
                          multiple=8)
        cfg = TrainConfig(model=model, encoder=enc, data=data, steps=20, lr=1e-3, log_every=1, ckpt_every=10)
    elif name == "default":
        enc = EncoderConfig(name="efficientnet-lite0", efficientnet_stride=8)
        cfg = TrainConfig(model=ModelConfig(sem_channels=40), encoder=enc)
    elif name == "large":  # the one-GPU scaling recipe (docs/training.md): 320 x 240, 4x the width, 128 scenes
        enc = EncoderConfig(name="efficientnet-lite0", efficientnet_stride=8)
        model = ModelConfig(dim=256, heads=8, enc_depth=4, dec_depth=4, mlp_ratio=4.0, sem_channels=40)
        data = DataConfig(seeds=tuple(range(128)), resolution_scale=0.5)
        cfg = TrainConfig(model=model, encoder=enc, data=data, steps=20000, batch=8, lr=1e-4, lr_schedule="cosine",
                          ckpt_every=1000)
    else:
        raise ConfigError(f"unknown config {name!r}; expected {', '.join(PRESETS)}")
    slam = variant == "slam"
    cfg = replace(cfg, model=replace(cfg.model, use_adapter=variant != "baseline", slam_prior=slam),
                  loss=replace(cfg.loss, lambda_sem=LAMBDA_SEM if variant in ("adapter_semloss", "slam") else 0.0),
                  data=replace(cfg.data, slam_prior=slam))
    return replace(cfg, **overrides) if overrides else cfg


def config_from_dict(d: dict) -> TrainConfig:
    """Inverse of ``dataclasses.asdict`` for TrainConfig (tuples restored)."""
    data = dict(d["data"])
    data["seeds"], data["strides"] = tuple(data["seeds"]), tuple(data["strides"])
    top = {k: v for k, v in d.items() if k not in ("model", "loss", "encoder", "data")}
    return TrainConfig(model=ModelConfig(**d["model"]), loss=LossConfig(**d["loss"]),
                       encoder=EncoderConfig(**d["encoder"]), data=DataConfig(**data), **top)


def git_hash() -> str:
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5,
                             cwd=Path(__file__).resolve().parent)
        return out.stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


SLAM_KEYS = ("prior_i", "prior_j", "pose_j_i", "geo_track", "geo_recon")
"""The SLAM's inputs of a pair (:meth:`~genie4d_core.semantic4d.data.SequenceFrames.slam_inputs`)."""


def slam_inputs(batch: dict[str, torch.Tensor], model_cfg: ModelConfig) -> dict[str, torch.Tensor]:
    """The model's SLAM keyword arguments from a batch: those it reads (``prior_*``, ``pose_j_i``; ``geo_*`` with
    ``slam_geometry``), none for a model without ``slam_prior``."""
    if not model_cfg.slam_prior:
        return {}
    if "prior_i" not in batch:
        raise ConfigError("a SLAM-conditioned model needs pairs with the SLAM's inputs (DataConfig.slam_prior)")
    return {k: batch[k] for k in SLAM_KEYS[:3] + (SLAM_KEYS[3:] if model_cfg.slam_geometry else ())}


def variant_of(cfg: TrainConfig) -> str:
    if cfg.model.slam_prior:
        return "slam"
    if not cfg.model.use_adapter:
        return "baseline"
    return "adapter_semloss" if cfg.loss.lambda_sem > 0 else "adapter"


@dataclass
class TrainResult:
    checkpoint: Path
    rows: list[dict]
    wall_s: float
    parameters: dict[str, int]


def save_checkpoint(path: Path, model: PairwiseModel, opt: torch.optim.Optimizer, cfg: TrainConfig, step: int,
                    sampler_state: dict, wall_s: float, with_optimizer: bool = True) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    blob = {"model": model.state_dict(), "config": asdict(cfg), "step": step, "git": git_hash(),
            "variant": variant_of(cfg), "torch_rng": torch.get_rng_state(), "sampler_rng": sampler_state,
            "wall_s": wall_s, "parameters": model.parameter_counts()}
    if with_optimizer:
        blob["optimizer"] = opt.state_dict()
    tmp = path.with_suffix(".tmp")
    torch.save(blob, tmp)
    tmp.replace(path)
    return path


def load_checkpoint(path: str | Path) -> tuple[PairwiseModel, TrainConfig, dict]:
    """(model in eval mode, config, raw checkpoint dict). ConfigError if the file is missing or not ours."""
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"checkpoint {p} does not exist")
    blob = torch.load(p, map_location="cpu", weights_only=False)
    if not isinstance(blob, dict) or "config" not in blob or "model" not in blob:
        raise ConfigError(f"{p} is not a genie4d semantic4d checkpoint (no config/model)")
    cfg = config_from_dict(blob["config"])
    model = PairwiseModel(cfg.model)
    model.load_state_dict(blob["model"])
    return model.eval(), cfg, blob


class SemanticFeatures:
    """Frozen encoder + per-(sequence, frame) feature cache for a batch of pairs."""

    def __init__(self, cfg: EncoderConfig, device: torch.device | None = None) -> None:
        self.encoder = build_encoder(cfg)
        if device is not None:
            self.encoder.to(device)
        self.cache = FeatureCache(self.encoder, max_items=512)

    def pair(self, seq_key: int, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        """Features [B, C, h, w] of frames i and j of a batch (B pairs from sequence seq_key)."""
        fi = [self.cache.get((seq_key, int(i)), img) for i, img in zip(batch["i"], batch["img_i"], strict=True)]
        fj = [self.cache.get((seq_key, int(j)), img) for j, img in zip(batch["j"], batch["img_j"], strict=True)]
        return torch.stack(fi), torch.stack(fj)


def train(cfg: TrainConfig, out_dir: str | Path, *, resume: str | Path | None = None,
          init_from: str | Path | None = None, progress: bool = True,
          on_step: Callable[[int, dict], None] | None = None, device: str = "cpu", workers: int = 0
          ) -> TrainResult:
    """Train ``cfg.steps`` steps; writes out_dir/{checkpoint.pt, metrics.csv, metrics.json}.

    resume: a checkpoint of THIS run (model, optimizer, RNG states, step) to continue from.
    init_from: a checkpoint whose weights initialise the model (e.g. a baseline for the adapter variants: the
    zero-initialised adapter then starts exactly at the baseline; the same for a pixel head the source lacks); step
    counting starts at 0.
    device: ``cpu`` / ``cuda`` / ``auto`` (``compute.device.resolve_device``).
    workers: DataLoader worker processes that render the coming pairs ahead of the model (0 = render in this
    process); the same pairs in the same order either way (``data.PairStream``).

    Under torchrun (WORLD_SIZE > 1) the run is data-parallel (``compute.distributed``): every rank draws the same
    global batch of ``cfg.batch`` pairs and trains on its shard; DDP averages the gradients, so the steps equal a
    single process's at the same ``cfg.batch``. Only rank 0 writes the checkpoint, the metrics and the progress bar.
    """
    from genie4d_core.compute.device import autocast, resolve_device, to_device
    from genie4d_core.compute.distributed import barrier, env_world_size, init_distributed, mean_over_ranks, shard

    if cfg.lr_schedule not in SCHEDULES or not 0.0 < cfg.lr_final_scale <= 1.0:
        raise ConfigError(f"lr_schedule must be one of {', '.join(SCHEDULES)} and lr_final_scale in (0, 1], got "
                          f"{cfg.lr_schedule!r} and {cfg.lr_final_scale}")
    if cfg.batch < 1:
        raise ConfigError(f"batch must be >= 1 pair per step, got {cfg.batch}")
    dev = resolve_device(device, local_rank=int(os.environ.get("LOCAL_RANK", "0")) if env_world_size() > 1 else None)
    ctx = init_distributed(dev)
    if cfg.batch % ctx.world_size:
        raise ConfigError(f"batch {cfg.batch} does not split over {ctx.world_size} processes: use a multiple of the "
                          "process count (the global batch is the same for any number of processes)")
    out = Path(out_dir)
    if ctx.is_main:
        out.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(max(1, cfg.threads))
    seed_everything(cfg.seed)
    net = PairwiseModel(cfg.model)
    sampler = PairSampler(cfg.data, seed=cfg.seed)
    needs_sem = cfg.model.use_adapter or cfg.loss.lambda_sem > 0
    feats = SemanticFeatures(cfg.encoder, dev) if needs_sem else None
    if feats is not None and cfg.model.use_adapter and feats.encoder.out_channels != cfg.model.sem_channels:
        raise ConfigError(f"encoder {cfg.encoder.name} gives {feats.encoder.out_channels} channels but "
                          f"ModelConfig.sem_channels is {cfg.model.sem_channels}")
    step0, rows, wall0 = 0, [], 0.0
    if init_from is not None:
        src = torch.load(init_from, map_location="cpu", weights_only=False)["model"]
        load_state_with_new_modules(net, src, f"init_from {init_from}")
    blob = None
    if resume is not None:
        blob = torch.load(resume, map_location="cpu", weights_only=False)
        net.load_state_dict(blob["model"])
    net.to(dev)
    opt = torch.optim.AdamW([p for p in net.parameters() if p.requires_grad], lr=cfg.lr,
                            weight_decay=cfg.weight_decay)
    if blob is not None:
        if "optimizer" in blob:
            opt.load_state_dict(blob["optimizer"])
        torch.set_rng_state(blob["torch_rng"])
        sampler.rng.bit_generator.state = blob["sampler_rng"]
        step0, wall0 = int(blob["step"]), float(blob.get("wall_s", 0.0))
        rows = resumed_rows(out, step0)
    model: torch.nn.Module = net
    if ctx.distributed:
        model = torch.nn.parallel.DistributedDataParallel(net, device_ids=[dev.index] if dev.type == "cuda" else None)
    ckpt = out / "checkpoint.pt"
    model.train()
    t0 = time.perf_counter()
    bar = None
    if progress and ctx.is_main:
        from tqdm import tqdm
        bar = tqdm(total=cfg.steps, initial=step0, desc=f"train semantic4d ({variant_of(cfg)})", unit="step")
    adapter = cfg.model.use_adapter
    if workers < 0:
        raise ConfigError(f"workers must be >= 0, got {workers}")
    stream = None
    if workers > 0 and cfg.steps > step0:
        ds = PairStream(cfg.data, cfg.seed, sampler.rng.bit_generator.state, cfg.steps - step0, cfg.batch, ctx.rank,
                        ctx.world_size)
        stream = iter(torch.utils.data.DataLoader(ds, batch_size=None, num_workers=workers, prefetch_factor=4,
                                                  multiprocessing_context="spawn"))
    for step in range(step0 + 1, cfg.steps + 1):
        drawn = [sampler.draw() for _ in range(cfg.batch)]  # the same global batch on every rank ...
        local = shard(drawn, ctx)  # ... of which each renders and trains on its own shard
        opt.zero_grad(set_to_none=True)
        sums: dict[str, float] = {}
        for k, d_k in enumerate(local):
            if stream is None:
                q, pair = sampler.pair(d_k)
            else:
                got, q, pair = next(stream)
                if tuple(int(x) for x in got) != d_k:
                    raise RuntimeError(f"data worker out of step: pair {got} where {d_k} was drawn")
            batch = to_device(collate([pair]), dev)
            F_i = F_j = None
            if feats is not None:
                F_i, F_j = feats.pair(q, batch)
            last = k == len(local) - 1
            with contextlib.nullcontext() if last or not ctx.distributed else model.no_sync():
                with autocast(dev, cfg.bf16):
                    o = model(batch["img_i"], batch["img_j"], F_i if adapter else None, F_j if adapter else None,
                              **slam_inputs(batch, cfg.model))
                o.X_track, o.X_recon = o.X_track.float(), o.X_recon.float()
                o.conf_track, o.conf_recon = o.conf_track.float(), o.conf_recon.float()
                terms = pair_loss(o, batch, cfg.loss, F_i, F_j)
                (terms.total / len(local)).backward()
            for name, v in terms.as_dict().items():
                sums[name] = sums.get(name, 0.0) + v / len(local)
        logged = step % cfg.log_every == 0 or step == cfg.steps
        # the terms of rank 0's shard between log rows: one collective less per step (a shard's loss is as good a
        # progress display as the mean, and every rank must take part in a mean)
        d = mean_over_ranks(sums, ctx) if logged or on_step is not None else sums
        gnorm = float(torch.nn.utils.clip_grad_norm_(net.parameters(), cfg.grad_clip))
        lr = scheduled_lr(cfg.lr_schedule, step, cfg.steps, cfg.lr, cfg.lr_final_scale)
        for g in opt.param_groups:
            g["lr"] = lr
        opt.step()
        if logged:
            wall = wall0 + time.perf_counter() - t0
            rows.append({"step": step, **{k: round(v, 6) for k, v in d.items()}, "lr": round(lr, 9),
                         "grad_norm": round(gnorm, 4), "wall_s": round(wall, 2),
                         "pairs_per_s": round((step - step0) * cfg.batch / max(wall - wall0, 1e-9), 3)})
        if on_step is not None:
            on_step(step, d)
        if bar is not None:
            bar.update(1)
            bar.set_postfix(loss=f"{d['loss']:.3f}", track=f"{d['track']:.3f}", recon=f"{d['recon']:.3f}",
                            sem=f"{d['sem']:.3f}")
        if step % cfg.ckpt_every == 0 or step == cfg.steps:
            if ctx.is_main:
                save_checkpoint(ckpt, net, opt, cfg, step, sampler.rng.bit_generator.state,
                                wall0 + time.perf_counter() - t0)
                write_metrics(out, rows, cfg)
            barrier(ctx)
    if bar is not None:
        bar.close()
    if ctx.is_main:
        write_metrics(out, rows, cfg)
    barrier(ctx)
    return TrainResult(ckpt, rows, wall0 + time.perf_counter() - t0, net.parameter_counts())


def write_metrics(out: Path, rows: list[dict], cfg: TrainConfig) -> None:
    write_metrics_files(out, rows, {"config": asdict(cfg), "variant": variant_of(cfg), "git": git_hash()})


def write_metrics_files(out: Path, rows: list[dict], header: dict) -> None:
    """OUT/metrics.csv (the union of the rows' keys, in first-seen order) and OUT/metrics.json (``header`` + rows)
    of a training run; nothing when there are no rows. Shared by every training loop of the package."""
    if not rows:
        return
    with open(out / "metrics.csv", "w", newline="") as fh:
        names = list(dict.fromkeys(k for r in rows for k in r))  # union, in first-seen order
        w = csv.DictWriter(fh, fieldnames=names, restval="")
        w.writeheader()
        w.writerows(rows)
    (out / "metrics.json").write_text(json.dumps({**header, "rows": rows}, indent=1))


def resumed_rows(out: Path, step: int) -> list[dict]:
    """The metric rows of OUT/metrics.json up to ``step`` (a resumed run continues its log), [] without a log."""
    mpath = out / "metrics.json"
    return [r for r in json.loads(mpath.read_text())["rows"] if r["step"] <= step] if mpath.is_file() else []


def export_checkpoint(src: str | Path, dst: str | Path, half: bool = True) -> Path:
    """Copy a checkpoint without the optimizer state, weights stored as float16 when ``half`` (what ships in the
    repository; ``load_checkpoint`` casts them back to float32)."""
    blob = torch.load(src, map_location="cpu", weights_only=False)
    blob.pop("optimizer", None)
    if half:
        blob["model"] = {k: v.half() if v.is_floating_point() else v for k, v in blob["model"].items()}
        blob["stored_dtype"] = "float16"
    dst = Path(dst)
    dst.parent.mkdir(parents=True, exist_ok=True)
    torch.save(blob, dst)
    return dst
