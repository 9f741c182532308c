"""``genie4d eval semantic4d``: APD / EPE / Chamfer of the semantic-4D variants and the classical KLT baseline.

    genie4d eval semantic4d --source tum-dynamic --seed 1000 --seed 1001 --json out/semantic4d.json
    genie4d eval semantic4d --checkpoint adapter_semloss=runs/s4d/checkpoint.pt
    genie4d eval semantic4d --no-refiner                 # without the diffusion refiner (no "full" variant)
    genie4d eval semantic4d --refiner runs/refiner/checkpoint.pt --refiner-steps 1 2 5 10 --png out/refiner.png
    genie4d eval semantic4d --depth-png out/apd_by_depth.png  # static-track APD@0.3 per reference-depth bin
    genie4d eval semantic4d --seed 1000 ... --seed 1009 --slam-cache build/slam_cache  # scenes, mean +- std

Rows: the model variants, ``classical`` (KLT tracks lifted with ground-truth depth and poses), ``classical_slam``
(the same tracks lifted with the SLAM's own poses and dense-BA depth: the VIO and the dense BA run on each sequence
first, cached with ``--slam-cache``) and ``classical_model_depth``. With several seeds it prints APD@0.3 per scene
and the mean +- standard deviation over the scenes; the JSON keeps ``per_scene`` and ``variants_std`` beside the
means (``variants``).

It also prints where the static tracks' error is: bias over the clip vs pair-to-pair spread, along vs across the
viewing ray, and the APD@0.3 with every frame held at the reference pair (0, 0) (equal = no use of parallax).

Without ``--checkpoint`` the variants shipped in ``genie4d_core/semantic4d/checkpoints/`` are evaluated. Only
synthetic presets are supported as ``--source`` (dense ground truth is needed); a path is rejected.
"""
from __future__ import annotations

import argparse
import json


def cmd_eval_semantic4d(args: argparse.Namespace) -> int:
    from genie4d_core.errors import ConfigError
    from genie4d_core.semantic4d.evaluate import EvalConfig, evaluate_semantic4d, shipped_checkpoints, write_json

    if args.source not in ("tum-dynamic", "euroc"):
        raise ConfigError(f"--source {args.source!r}: only the synthetic presets tum-dynamic and euroc have the dense "
                          "ground truth this evaluation needs")
    ckpts = shipped_checkpoints()
    for item in args.checkpoint or []:
        name, sep, path = item.partition("=")
        if not sep:
            raise ConfigError(f"--checkpoint {item!r}: expected VARIANT=PATH (variant baseline, adapter, "
                              "adapter_semloss)")
        ckpts[name] = path
    if args.checkpoint and args.only_given:
        ckpts = {k: v for k, v in ckpts.items() if any(c.startswith(k + "=") for c in args.checkpoint)}
    seeds = tuple(args.seed) if args.seed else EvalConfig().seeds
    cfg = EvalConfig(preset=args.source, seeds=seeds, slam_cache_dir=args.slam_cache)
    res = evaluate_semantic4d(ckpts, cfg, with_classical=not args.no_classical,
                              no_refiner=args.no_refiner, refiner=args.refiner,
                              refiner_steps=tuple(args.refiner_steps), device=args.device)
    if args.json:  # first: a figure that can not be written must not lose the evaluation
        print(f"wrote {write_json(res, args.json)}")
    cols = ("apd_0.1", "apd_0.3", "apd_0.5", "apd_mean", "epe_m", "apd_0.3_dynamic", "chamfer_cm")
    print(f"{'variant':<23}" + "".join(f"{c:>17}" for c in cols))
    for name, m in res["variants"].items():
        print(f"{name:<23}" + "".join(f"{m.get(c, float('nan')):>17.3f}" for c in cols))
    if len(seeds) > 1:
        print("APD@0.3 % per scene (seed), mean +- std over the scenes")
        print(f"{'variant':<23}" + "".join(f"{sd:>7}" for sd in seeds) + f"{'mean':>9}{'std':>7}")
        for name, sc in res["per_scene"].items():
            print(f"{name:<23}" + "".join(f"{sc[str(sd)]['apd_0.3']:>7.1f}" for sd in seeds)
                  + f"{res['variants'][name]['apd_0.3']:>9.1f}{res['variants_std'][name]['apd_0.3']:>7.1f}")
    if res["steps"]:
        print("module steps paired per scene: with - without, mean +- std (scenes where it helps / scenes)")
        for name, st in res["steps"].items():
            print(f"  {name:<28}" + "  ".join(f"{k} {v['mean']:+.2f} +- {v['std']:.2f} ({v['better']}/{v['scenes']})"
                                           for k, v in st.items()))
    if "classical_slam" in res["variants"]:
        print(f"classical_slam: {res['variants']['classical_slam']['coverage']:.0f} % of the points lifted from depth "
              "measured at their pixel")
    info = res["refiner"]
    if info["used"]:
        print(f"diffusion refiner on {info['base_variant']} ({info['checkpoint']}); backbone "
              f"{info['backbone_ms_per_frame']:.1f} ms/frame")
        print(f"{'K':>4}{'CD cm':>10}{'APD@0.3':>10}{'APD mean':>10}{'refiner ms':>12}{'% backbone':>12}")
        for pt in info["curve"]:
            print(f"{pt['K']:>4}{pt['chamfer_cm']:>10.2f}{pt['apd_0.3']:>10.1f}{pt['apd_mean']:>10.1f}"
                  f"{pt['refiner_ms_per_frame']:>12.2f}{100 * pt['ratio_to_backbone']:>12.1f}")
        c = info["chamfer_cm"]
        print(f"Chamfer w/o Diffusion {c['w/o Diffusion']:.2f} cm -> Full {c['Full']:.2f} cm "
              f"({c['change_percent']:+.1f} %)")
        if args.png:
            from genie4d_core.semantic4d.figures import refiner_curve_figure

            _write_figure(refiner_curve_figure, res, args.png, "--png")
    else:
        print(f"diffusion refiner: {info['note']}")
    bd = res["depth_breakdown"]
    if bd["variants"]:
        print("static tracks by reference depth: APD@0.3 % (share of tracks %)")
        print(f"{'variant':<23}" + "".join(f"{b:>17}" for b in bd["bins"]))
        for name, v in bd["variants"].items():
            print(f"{name:<23}" + "".join(f"{a:>10.1f} ({s:>4.1f})" for a, s in zip(v["apd_0.3"], v["share"],
                                                                                    strict=True)))
        if args.depth_png:
            from genie4d_core.semantic4d.figures import depth_breakdown_figure

            _write_figure(depth_breakdown_figure, res, args.depth_png, "--depth-png")
    print("static tracks: error = per-track bias over the clip + pair-to-pair spread [m], along / across the ray "
          "[m]; APD@0.3 % of the prediction and of every frame held at the reference pair (0, 0)")
    print(f"{'variant':<23}{'error':>8}{'bias':>8}{'spread':>8}{'along':>8}{'across':>8}{'APD@0.3':>9}{'held':>7}")
    for name, m in res["variants"].items():
        print(f"{name:<23}" + "".join(f"{m['static_' + k]:>8.3f}" for k in ("error_m", "bias_m", "spread_m",
                                                                            "along_ray_m", "across_ray_m"))
              + f"{m['static_apd_0.3']:>9.1f}{m['static_hold_apd_0.3']:>7.1f}")
    if not args.json:
        print(json.dumps(res["runtime"], indent=1))
    return 0


def _write_figure(plot, res: dict, path: str, flag: str) -> None:
    """``plot(res, path)``, with an unwritable path refused clearly (after the JSON, which is already written)."""
    from genie4d_core.errors import ConfigError

    try:
        print(f"wrote {plot(res, path)}")
    except OSError as exc:
        raise ConfigError(f"{flag} {path}: can not write the figure ({exc}); the evaluation itself is done"
                          " (--json keeps it)") from exc


def register(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--source", default="tum-dynamic", help="synthetic preset (tum-dynamic or euroc)")
    parser.add_argument("--seed", type=int, action="append", help="held-out seed (repeatable; default 1000 1001)")
    parser.add_argument("--checkpoint", action="append", help="VARIANT=PATH (repeatable); default: shipped ones")
    parser.add_argument("--only-given", action="store_true", help="evaluate only the --checkpoint variants")
    parser.add_argument("--no-classical", action="store_true", help="skip the KLT baselines")
    parser.add_argument("--slam-cache", metavar="DIR",
                        help="cache the SLAM geometry (VIO poses, dense-BA depth) of each sequence here")
    parser.add_argument("--json", help="write the result JSON here")
    parser.add_argument("--no-refiner", action="store_true",
                        help="evaluate without the diffusion refiner (no 'full' variant)")
    parser.add_argument("--refiner", help="refiner checkpoint (default: the shipped checkpoints/refiner.pt if present)")
    parser.add_argument("--device", default="cpu", help="where the networks run: cpu (default), cuda, auto")
    parser.add_argument("--refiner-steps", type=int, nargs="+", default=[1, 2, 5, 10], metavar="K",
                        help="refiner step counts of the accuracy/latency curve (default 1 2 5 10)")
    parser.add_argument("--png", help="save the refiner accuracy/latency-vs-K curve here")
    parser.add_argument("--depth-png", metavar="PNG",
                        help="save the static-track APD@0.3 per reference-depth bin of every variant here")
    parser.set_defaults(func=cmd_eval_semantic4d)
