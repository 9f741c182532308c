"""``genie4d train semantic4d``: train the pairwise semantic-4D model on synthetic sequences.

    genie4d train semantic4d --config default --variant adapter_semloss --steps 3000 --out runs/s4d
    genie4d train semantic4d --config default --variant adapter --init-from runs/base/checkpoint.pt --out runs/ad
    genie4d train semantic4d --out runs/s4d --resume runs/s4d/checkpoint.pt --steps 6000

Writes OUT/checkpoint.pt (model, optimizer, config, git hash, RNG states), OUT/metrics.csv and OUT/metrics.json.
"""
from __future__ import annotations

import argparse
from dataclasses import replace


def cmd_train_semantic4d(args: argparse.Namespace) -> int:
    from genie4d_core.semantic4d.train import preset_config, train

    over: dict = {"seed": args.seed}
    if args.steps is not None:
        over["steps"] = args.steps
    if args.lr is not None:
        over["lr"] = args.lr
    if args.bf16:
        over["bf16"] = True
    cfg = preset_config(args.config, args.variant, **over)
    if args.dinov3_dir:
        cfg = replace(cfg, encoder=replace(cfg.encoder, name="dinov3", dinov3_dir=args.dinov3_dir))
        if cfg.model.use_adapter:
            from genie4d_core.semantic4d.encoders import build_encoder

            cfg = replace(cfg, model=replace(cfg.model, sem_channels=build_encoder(cfg.encoder).out_channels))
    res = train(cfg, args.out, resume=args.resume, init_from=args.init_from, progress=not args.quiet)
    last = res.rows[-1] if res.rows else {}
    print(f"checkpoint: {res.checkpoint}  steps: {cfg.steps}  wall: {res.wall_s:.1f} s  "
          f"parameters: {res.parameters}  last: {last}")
    return 0


def register(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="target", metavar="TARGET")
    sub.required = True
    p = sub.add_parser("semantic4d", help="pairwise 4D model (+ Semantic Injection Adapter, semantic loss)",
                       description="train the pairwise semantic-4D model on synthetic tum-dynamic sequences")
    p.add_argument("--config", choices=("tiny", "default"), default="default", help="model/data size preset")
    p.add_argument("--variant", choices=("baseline", "adapter", "adapter_semloss"), default="adapter_semloss",
                   help="ablation variant: no adapter / + adapter / + adapter and semantic loss")
    p.add_argument("--steps", type=int, help="optimiser steps (default: the config's)")
    p.add_argument("--lr", type=float, help="AdamW learning rate (default 5e-5)")
    p.add_argument("--seed", type=int, default=0, help="seed of all RNGs and of the pair sampler")
    p.add_argument("--out", required=True, help="output folder (checkpoint.pt, metrics.csv, metrics.json)")
    p.add_argument("--resume", help="continue this run from its checkpoint")
    p.add_argument("--init-from", help="initialise weights from another checkpoint (e.g. a baseline)")
    p.add_argument("--dinov3-dir", help="use a local DINOv3 ViT directory as the semantic encoder")
    p.add_argument("--bf16", action="store_true", help="bf16 autocast")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_train_semantic4d)
