"""``genie4d train semantic4d``: train the pairwise semantic-4D model on synthetic sequences.

    genie4d train semantic4d --config default --variant adapter_semloss --steps 3000 --out runs/s4d
    genie4d train semantic4d --config default --variant adapter --init-from runs/base/checkpoint.pt --out runs/ad
    genie4d train semantic4d --out runs/s4d --resume runs/s4d/checkpoint.pt --steps 6000
    genie4d train refiner --out runs/refiner --export runs/refiner/refiner.pt   # the shipped refiner.pt recipe

Writes OUT/checkpoint.pt (model, optimizer, config, git hash, RNG states), OUT/metrics.csv and OUT/metrics.json
(the refiner also OUT/cache.pt: the frozen backbone's outputs on the training pairs, reused by later runs).
"""
from __future__ import annotations

import argparse
from dataclasses import replace

from genie4d_core.cli.options import add_device_options


def spawn_torchrun(args: argparse.Namespace) -> int | None:
    """With ``--nproc N`` > 1 outside torchrun: run this same command as N torchrun processes and return their exit
    code; None when the command should run here (one process, or already a torchrun rank)."""
    import os
    import subprocess

    from genie4d_core.compute.distributed import torchrun_command

    if args.nproc is None or args.nproc == 1 or "WORLD_SIZE" in os.environ:
        return None
    from genie4d_core.errors import ConfigError

    if getattr(args, "argv", None) is None:
        raise ConfigError("--nproc needs the command line it re-runs (genie4d_core.cli.run sets it)")
    cmd = torchrun_command(args.nproc, "genie4d_core.cli", strip_nproc(args.argv))
    print("running: " + " ".join(cmd), flush=True)
    return subprocess.call(cmd)


def strip_nproc(argv: list[str]) -> list[str]:
    """argv without ``--nproc N`` / ``--nproc=N`` (the spawned ranks must not spawn again)."""
    out, skip = [], False
    for a in argv:
        if skip:
            skip = False
        elif a == "--nproc":
            skip = True
        elif not a.startswith("--nproc="):
            out.append(a)
    return out


def cmd_train_semantic4d(args: argparse.Namespace) -> int:
    from genie4d_core.errors import ConfigError

    code = spawn_torchrun(args)
    if code is not None:
        return code
    from genie4d_core.semantic4d.train import preset_config, train

    over: dict = {"seed": args.seed}
    if args.batch is not None:
        over["batch"] = args.batch
    if args.steps is not None:
        over["steps"] = args.steps
    if args.lr is not None:
        over["lr"] = args.lr
    if args.bf16:
        over["bf16"] = True
    if args.lr_schedule is not None:
        over["lr_schedule"] = args.lr_schedule
    if args.lr_final_scale is not None:
        over["lr_final_scale"] = args.lr_final_scale
    cfg = preset_config(args.config, args.variant, **over)
    if args.lambda_sem is not None:
        if args.variant not in ("adapter_semloss", "slam") or args.lambda_sem <= 0:
            raise ConfigError(f"--lambda-sem {args.lambda_sem}: only for --variant adapter_semloss or slam, and > 0 "
                              "(the other variants are defined by having no semantic loss)")
        cfg = replace(cfg, loss=replace(cfg.loss, lambda_sem=args.lambda_sem))
    if args.data_seeds is not None:
        cfg = replace(cfg, data=replace(cfg.data, seeds=parse_seeds(args.data_seeds)))
    if (args.slam_cache or args.slam_geometry) and args.variant != "slam":
        raise ConfigError(f"{'--slam-cache' if args.slam_cache else '--slam-geometry'}: only for --variant slam")
    if args.slam_cache:
        cfg = replace(cfg, data=replace(cfg.data, slam_cache_dir=args.slam_cache))
    if args.slam_geometry:
        cfg = replace(cfg, model=replace(cfg.model, slam_geometry=True))
    if args.lambda_track_plain is not None:
        if not args.lambda_track_plain >= 0:  # also NaN
            raise ConfigError(f"--lambda-track-plain {args.lambda_track_plain}: must be >= 0")
        cfg = replace(cfg, loss=replace(cfg.loss, lambda_track_plain=args.lambda_track_plain))
    if args.pixel_head_channels is not None:
        if args.pixel_head_channels < 0:
            raise ConfigError(f"--pixel-head-channels {args.pixel_head_channels}: must be >= 0 (0 = off)")
        cfg = replace(cfg, model=replace(cfg.model, pixel_head_channels=args.pixel_head_channels))
    if args.dinov3_dir:
        cfg = replace(cfg, encoder=replace(cfg.encoder, name="dinov3", dinov3_dir=args.dinov3_dir))
        if cfg.model.use_adapter:
            from genie4d_core.semantic4d.encoders import build_encoder

            cfg = replace(cfg, model=replace(cfg.model, sem_channels=build_encoder(cfg.encoder).out_channels))
    from genie4d_core.compute.distributed import shutdown

    try:
        res = train(cfg, args.out, resume=args.resume, init_from=args.init_from, progress=not args.quiet,
                    device=args.device, workers=args.workers)
    finally:
        shutdown()  # a torchrun rank leaves its process group (nothing to do for one process)
    last = res.rows[-1] if res.rows else {}
    import os

    if os.environ.get("RANK", "0") == "0":
        print(f"checkpoint: {res.checkpoint}  steps: {cfg.steps}  wall: {res.wall_s:.1f} s  "
              f"parameters: {res.parameters}  last: {last}")
    return 0


def parse_seeds(text: str) -> tuple[int, ...]:
    """'8-15' / '8,9,12' / '0-3,8' -> sorted unique seeds; ConfigError for anything else or a held-out seed."""
    from genie4d_core.errors import ConfigError

    seeds: set[int] = set()
    try:
        for part in text.split(","):
            lo, dash, hi = part.strip().partition("-")
            a, b = int(lo), int(hi) if dash else int(lo)
            if a < 0 or b < a:
                raise ValueError(part)
            seeds.update(range(a, b + 1))
    except ValueError:
        raise ConfigError(f"--data-seeds {text!r}: expected seeds like 8-15 or 8,9,12") from None
    if max(seeds) >= 1000:
        raise ConfigError(f"--data-seeds {text!r}: seeds >= 1000 are the held-out benchmark")
    return tuple(sorted(seeds))


def cmd_train_refiner(args: argparse.Namespace) -> int:
    from genie4d_core.semantic4d.refiner_train import DEFAULT_BACKBONE, preset_refiner_config, train_refiner

    over: dict = {"seed": args.seed}
    for name in ("steps", "lr", "pairs", "batch"):
        if getattr(args, name) is not None:
            over[name] = getattr(args, name)
    cfg = preset_refiner_config(args.config, **over)
    if args.data_seeds is not None:
        cfg = replace(cfg, data=replace(cfg.data, seeds=parse_seeds(args.data_seeds)))
    net_over = {k: getattr(args, k) for k in ("init_noise_scale", "residual_pool", "ch0", "ch1", "heads")
                if getattr(args, k) is not None}
    if net_over:
        cfg = replace(cfg, refiner=replace(cfg.refiner, **net_over))
    res = train_refiner(cfg, args.out, backbone=args.backbone or DEFAULT_BACKBONE, resume=args.resume,
                        export=args.export, progress=not args.quiet, device=args.device)
    last = res.rows[-1] if res.rows else {}
    print(f"checkpoint: {res.checkpoint}  steps: {cfg.steps}  wall: {res.wall_s:.1f} s (+ cache {res.cache_s:.1f} s)  "
          f"parameters: {res.parameters}  last: {last}" + (f"  exported: {res.exported}" if res.exported else ""))
    return 0


def cmd_train_place_vocabulary(args: argparse.Namespace) -> int:
    from genie4d_core.errors import ConfigError
    from genie4d_core.slam.loop.train import train_place_vocabulary

    seeds = parse_seeds(args.seeds)
    if any(s < 500 for s in seeds):
        raise ConfigError("--seeds: the place vocabulary trains on worlds 500 and up (below 500: evaluation seeds)")
    vocab = train_place_vocabulary(args.out, presets=[p for p in args.presets.split(",") if p], seeds=seeds,
                                   duration_s=args.duration, every_n_frames=args.every, n_words=args.words,
                                   progress=not args.quiet)
    print(f"vocabulary: {vocab.size} words -> {args.out}")
    return 0


def register(parser: argparse.ArgumentParser) -> None:
    from genie4d_core.lr_schedule import SCHEDULES

    sub = parser.add_subparsers(dest="target", metavar="TARGET")
    sub.required = True
    p = sub.add_parser("semantic4d", help="pairwise 4D model (+ Semantic Injection Adapter, semantic loss)",
                       description="train the pairwise semantic-4D model on synthetic tum-dynamic sequences")
    p.add_argument("--config", choices=("tiny", "default", "large"), default="default",  # train.PRESETS
                   help="model/data size preset (large: the one-GPU recipe of docs/training.md)")
    p.add_argument("--variant", choices=("baseline", "adapter", "adapter_semloss", "slam"), default="adapter_semloss",
                   help="ablation variant: no adapter / + adapter / + adapter and semantic loss / + the SLAM's depth "
                        "priors and relative poses as inputs (the VIO and the dense BA run on each training sequence "
                        "first)")
    p.add_argument("--slam-cache", metavar="DIR",
                   help="--variant slam: cache the SLAM inputs of each training sequence here")
    p.add_argument("--slam-geometry", action="store_true",
                   help="--variant slam: also blend the SLAM's own 3D points into both heads through a learned "
                        "per-pixel gate (ModelConfig.slam_geometry)")
    p.add_argument("--steps", type=int, help="optimiser steps (default: the config's)")
    p.add_argument("--lr", type=float, help="AdamW learning rate (default 5e-5)")
    p.add_argument("--lr-schedule", choices=SCHEDULES,
                   help="constant (default) or cosine from --lr to --lr * --lr-final-scale at the last step")
    p.add_argument("--lr-final-scale", type=float, help="final fraction of --lr of the cosine schedule (default 0.1)")
    p.add_argument("--seed", type=int, default=0, help="seed of all RNGs and of the pair sampler")
    p.add_argument("--lambda-sem", type=float,
                   help="weight of the semantic-consistency loss (adapter_semloss only; default 2.0)")
    p.add_argument("--lambda-track-plain", type=float,
                   help="weight of a confidence-free regression of the tracking head (default 0 = off; keeps a "
                        "gradient on pixels the model gets badly wrong, such as moving objects)")
    p.add_argument("--pixel-head-channels", type=int, metavar="C",
                   help="width of the image-guided full-resolution refinement of both heads (default 0 = off; "
                        "zero-initialised, so --init-from a model without one starts exactly at that model)")
    p.add_argument("--data-seeds", metavar="SEEDS",
                   help="synthetic training sequences, e.g. 0-31 or 0,3,8 (default: the config's, 0-7 for default; "
                        "< 1000)")
    p.add_argument("--out", required=True, help="output folder (checkpoint.pt, metrics.csv, metrics.json)")
    p.add_argument("--resume", help="continue this run from its checkpoint")
    p.add_argument("--init-from", help="initialise weights from another checkpoint (e.g. a baseline)")
    p.add_argument("--dinov3-dir", help="use a local DINOv3 ViT directory as the semantic encoder")
    p.add_argument("--bf16", action="store_true", help="bf16 autocast (on the chosen device)")
    p.add_argument("--batch", type=int, metavar="B",
                   help="pairs per step over all processes (default 1; a multiple of --nproc)")
    add_device_options(p, distributed=True)
    p.add_argument("--workers", type=int, default=0, metavar="N",
                   help="DataLoader processes rendering the coming pairs ahead of the model (default 0: in the "
                        "training process); the same pairs either way")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_train_semantic4d)
    from genie4d_core.cli import world_model

    world_model.register_train(sub)

    r = sub.add_parser("refiner", help="diffusion refiner of the pointmaps (backbone frozen)",
                       description="train the conditional diffusion refiner on the frozen semantic-4D backbone's "
                                   "outputs over synthetic tum-dynamic training pairs")
    r.add_argument("--out", required=True, help="output folder (checkpoint.pt, cache.pt, metrics.csv, metrics.json)")
    r.add_argument("--config", choices=("tiny", "default"), default="default", help="refiner/data size preset")
    r.add_argument("--steps", type=int, help="optimiser steps (default: the config's)")
    r.add_argument("--backbone", help="frozen backbone checkpoint (default: the shipped adapter_semloss.pt)")
    r.add_argument("--lr", type=float, help="peak AdamW learning rate (default 1e-3)")
    r.add_argument("--pairs", type=int, help="training pairs in the frozen-backbone cache (default 2400)")
    r.add_argument("--batch", type=int, help="pairs per step (default 8)")
    r.add_argument("--seed", type=int, default=0, help="seed of all RNGs, the pair sampler and the batch sampler")
    r.add_argument("--data-seeds", metavar="SEEDS",
                   help="synthetic sequences of the cache, e.g. 8-15 or 8,9,12 (default: the config's; < 1000)")
    r.add_argument("--resume", help="continue this run from its checkpoint")
    r.add_argument("--export", help="also write a float16 copy without optimizer state here (what ships)")
    r.add_argument("--init-noise-scale", type=float,
                   help="default temperature of the initial sampling noise stored in the checkpoint (default: the "
                        "config's, 0.5)")
    r.add_argument("--heads", choices=("both", "recon"),  # refiner.REFINE_HEADS (not imported: --help loads no torch)
                   help="heads whose refined output is used at inference: both or recon (the tracking head passes "
                        "through unchanged; the default config's); the denoiser is trained on both either way")
    r.add_argument("--residual-pool", type=int, metavar="P",
                   help="diffuse the residual at 1/P resolution (P x P block means; a divisor of the unshuffle 4; "
                        "default: the config's, 4; 1 = every pixel)")
    r.add_argument("--ch0", type=int, help="denoiser channels at 1/4 resolution (default: the config's, 16)")
    r.add_argument("--ch1", type=int, help="denoiser channels at 1/8 resolution (default: the config's, 32)")
    add_device_options(r, distributed=False)
    r.add_argument("--quiet", action="store_true", help="no progress bar")
    r.set_defaults(func=cmd_train_refiner)

    v = sub.add_parser("place-vocabulary", help="ORB visual vocabulary of the loop closure's place recognition",
                       description="render synthetic training worlds and cluster their ORB descriptors into the "
                                   "binary vocabulary loop closure uses (the shipped one: the defaults)")
    v.add_argument("--out", required=True, help="vocabulary file (.npz)")
    v.add_argument("--presets", default="euroc,tum-dynamic,phone", help="comma-separated presets")
    v.add_argument("--seeds", default="500-505", help="training worlds, e.g. 500-505 (>= 500: not evaluation seeds)")
    v.add_argument("--duration", type=float, default=30.0, help="seconds of each world [s]")
    v.add_argument("--every", type=int, default=10, help="use every N-th frame")
    v.add_argument("--words", type=int, default=1024, help="vocabulary size")
    v.add_argument("--quiet", action="store_true", help="no progress bar")
    v.set_defaults(func=cmd_train_place_vocabulary)
