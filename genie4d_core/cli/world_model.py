"""``genie4d train world-model`` / ``genie4d eval world-model``: the object-centric latent-action world model.

    genie4d train world-model --out runs/wm                      # default config (the shipped checkpoint's)
    genie4d train world-model --out runs/wm --max-minutes 25 --ship   # + copy to genie4d_core/worldmodel/checkpoints
    genie4d eval world-model --source tum-dynamic --seed 1000 --seed 1001 --json out/wm.json
    genie4d eval world-model --source /path/to/synth_export      # a `genie4d synth` folder (gt/tracks.npz)
    genie4d eval world-model --perception --seed 1000 --json out/wm_perception.json   # on the semantic-4D output

The evaluation prints a table, writes the JSON (exactly the issue's keys) and beside it ``<stem>_details.json``
(confusion, controllability, per-horizon decoded errors) and ``<stem>.png`` (codes vs true actions + rollouts).
"""
from __future__ import annotations

import argparse
import shutil
from pathlib import Path


def cmd_train_world_model(args: argparse.Namespace) -> int:
    from genie4d_core.worldmodel.train import preset_config, train

    over: dict = {} if args.seed is None else {"seed": args.seed}
    if args.steps is not None:
        over["steps"] = args.steps
    if args.lr is not None:
        over["lr"] = args.lr
    if args.max_minutes is not None:
        over["max_wall_s"] = 60.0 * args.max_minutes
    cfg = preset_config(args.config, **over)
    res = train(cfg, args.out, progress=not args.quiet, device=args.device)
    last = res.rows[-1] if res.rows else {}
    print(f"checkpoint: {res.checkpoint}  wall: {res.wall_s:.1f} s  parameters: {res.parameters['total']}  "
          f"last: " + ", ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in last.items()))
    if args.ship:
        from genie4d_core.worldmodel.evaluate import DEFAULT_CHECKPOINT

        DEFAULT_CHECKPOINT.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(res.checkpoint, DEFAULT_CHECKPOINT)
        print(f"shipped as {DEFAULT_CHECKPOINT}")
    return 0


def print_table(res: dict) -> None:
    from genie4d_core.benchmark.table import format_value
    from genie4d_core.worldmodel.evaluate import table_rows

    rows = table_rows(res)
    w = max(len(r[0]) for r in rows) + 2
    print(f"{'metric':<{w}}{'value':>12}{'baseline':>12}  {'target':<24}met")
    for name, value, base, target, met in rows:
        print(f"{name:<{w}}{format_value(value):>12}{format_value(base):>12}  {target:<24}"
              f"{'' if met is None else ('yes' if met else 'NO')}")
    print(f"data: {res['details']['data']}")


def cmd_eval_perception(args: argparse.Namespace) -> int:
    """The world model on the semantic-4D runner's output (``worldmodel.perception_eval``)."""
    import json

    from genie4d_core.errors import ConfigError
    from genie4d_core.worldmodel.perception_eval import PerceptionEvalConfig, evaluate_on_perception, summary_line

    if args.stride is not None:
        raise ConfigError("--stride does not apply to --perception (every step is scored)")
    if args.source != "tum-dynamic":
        raise ConfigError(f"--perception renders synthetic tum-dynamic scenes; --source {args.source!r} is not one")
    seeds = tuple(args.seed) if args.seed else (1000, 1001, 1002, 1003)
    if min(seeds) < 1000:
        raise ConfigError(f"held-out seeds are >= 1000, got {min(seeds)}")
    cfg = PerceptionEvalConfig(seeds=seeds, duration_s=args.duration_s, max_points=args.max_points)
    res = evaluate_on_perception(args.checkpoint, cfg, progress=True)
    for name in ("ground_truth_points", "perception"):
        print(summary_line(name, res[name]))
    js = Path(args.json) if args.json else Path("out") / "world_model_perception.json"
    js.parent.mkdir(parents=True, exist_ok=True)
    js.write_text(json.dumps(res, indent=1))
    print(f"wrote {js}")
    return 0


def cmd_eval_world_model(args: argparse.Namespace) -> int:
    import json

    from genie4d_core.worldmodel.evaluate import EvalConfig, evaluate_world_model_source, write_json

    if args.perception:
        return cmd_eval_perception(args)
    js = Path(args.json) if args.json else Path("out") / "world_model.json"
    png = js.with_suffix(".png")
    cfg = EvalConfig(duration_s=args.duration_s, stride=2 if args.stride is None else args.stride)
    res = evaluate_world_model_source(args.source, tuple(args.seed) if args.seed else None, args.checkpoint,
                                      out_png=png, cfg=cfg)
    print_table(res)
    print(f"wrote {write_json(res['metrics'], js)}")
    details = js.with_name(js.stem + "_details.json")
    details.write_text(json.dumps(res["details"], indent=1))
    print(f"wrote {details} and {png}")
    return 0


def register_train(sub) -> None:
    """Add ``world-model`` to the ``genie4d train`` sub-parsers."""
    p = sub.add_parser("world-model", help="latent-action world model (8 codes, JEPA predictor + SIGReg)",
                       description="train the object-centric world model on synthetic tum-dynamic object points")
    p.add_argument("--config", choices=("tiny", "default"), default="default", help="model/data size preset")
    p.add_argument("--steps", type=int, help="optimiser steps (default: the config's)")
    p.add_argument("--lr", type=float, help="AdamW peak learning rate")
    p.add_argument("--seed", type=int, help="seed of all RNGs and of the window sampler (default: the config's; "
                                            "the default config's, 1, gives the shipped checkpoint)")
    p.add_argument("--max-minutes", type=float, help="stop (and save) after this much wall time")
    p.add_argument("--out", required=True, help="output folder (checkpoint.pt, metrics.csv, metrics.json)")
    p.add_argument("--ship", action="store_true", help="also copy the checkpoint to the shipped default")
    from genie4d_core.cli.options import add_device_options

    add_device_options(p, distributed=False)
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_train_world_model)


def register_eval(sub) -> None:
    """Add ``world-model`` to the ``genie4d eval`` sub-parsers."""
    p = sub.add_parser("world-model", help="codebook use, action purity/NMI, k-step prediction vs copy-last",
                       description="evaluate the world model on held-out synthetic worlds")
    p.add_argument("--source", default="tum-dynamic",
                   help="synthetic preset (held-out seeds) or a `genie4d synth` export folder")
    p.add_argument("--seed", type=int, action="append", help="held-out seed >= 1000 (repeatable; default "
                                                             "1000-1003)")
    p.add_argument("--checkpoint", help="checkpoint (default: the shipped one)")
    p.add_argument("--duration-s", type=float, default=60.0, help="length of each held-out scene [s]")
    p.add_argument("--stride", type=int, help="steps between evaluation windows (default 2; refused with "
                                              "--perception, which scores every step)")
    p.add_argument("--json", help="result JSON (default out/world_model.json, PNG and details beside it; with "
                                  "--perception out/world_model_perception.json, the JSON only)")
    p.add_argument("--perception", action="store_true",
                   help="on the semantic-4D runner's output of rendered scenes (labelled surfaces grouped into "
                        "objects, as the world_model node gets them) beside the true objects' points")
    p.add_argument("--max-points", type=int, default=76800,
                   help="--perception: points the semantic-4D runner samples per keyframe")
    p.set_defaults(func=cmd_eval_world_model)
