"""``genie4d eval <stage>``: evaluation commands that print and save figures (JSON + PNG).

``genie4d eval vio --source PATH_OR_PRESET [--seed N] [--duration S] [--json FILE] [--out DIR]`` runs the VIO, IMU-only
dead reckoning and vision-only mono VO on a recording (any format genie4d reads, with ground truth) or on a freshly
generated synthetic preset, and reports ATE SE(3)/Sim(3), Sim(3) scale, RPE per metre, real-time factor, frames,
keyframes and lost segments.

``genie4d eval all [--out DIR] [--presets euroc] [--seeds 2] [--duration 20]`` runs every evaluation that exists on
the held-out synthetic benchmark (generator seeds from 1000 up) and writes ``report.html``, ``results.json`` and the
PNGs; tables whose issue has not landed appear as "not available" sections.
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import platform
import sys
from pathlib import Path

from genie4d_core.errors import ConfigError

PRESETS = ("euroc", "tum-dynamic", "phone")


def _fmt(x, spec: str = ".4f") -> str:
    return "-" if x is None else format(x, spec)


def print_odometry(result: dict) -> None:
    """The lines ``genie4d eval vio`` prints (``eval all`` prints the same per sequence)."""
    v = result["vio"]
    print(f"VIO      ATE se3 {_fmt(v['ate_rmse_se3_m'])} m  sim3 {_fmt(v['ate_rmse_sim3_m'])} m  scale "
          f"{_fmt(v['sim3_scale'])}  RPE {_fmt(v['rpe_trans_m_per_m'])} m/m  "
          f"realtime x{_fmt(v['realtime_factor'], '.1f')}  frames {v['frames']} keyframes {v['keyframes']} "
          f"lost {v['lost_segments']}")
    print(f"         first metric pose after {_fmt(v['first_metric_pose_s'], '.2f')} s (error "
          f"{_fmt(v['first_pose_error_m'])} m), largest pose jump {_fmt(v['max_jump_m'])} m, optimiser failures "
          f"{v['optimiser_failures']}, smoother restarts {v['smoother_restarts']}")
    if "loop_closures" in v:
        print(f"loops    {v['loop_closures']} closed ({v['false_loops']} false), odometry ATE se3 "
              f"{_fmt(v['ate_rmse_se3_m_odometry'])} m -> optimised {_fmt(v['ate_rmse_se3_m'])} m, "
              f"{_fmt(v['loop_ms_per_keyframe'], '.1f')} ms per keyframe")
    if "blackout" in v:
        b = v["blackout"]
        line = (f"blackout {b['length_s']:.1f} s at {b['start_s']:.1f} s ({b['images_dropped']} images): "
                + ("the odometry bridged it" if not b["segments_after"] else "the odometry lost track"))
        if "frames" in b:  # with loop closure
            e = b["error_after_m"] or {}
            line += ("" if not b["segments_after"] else f", re-joined {b['rejoined_after_s']:.2f} s after the "
                     "images returned" if b["rejoined"] else ", never re-joined") + \
                f", {b['frames']} frame(s) at the end, live error after it median {_fmt(e.get('median'))} m, max " \
                f"{_fmt(e.get('max'))} m"
        print(line)
    if "localisation" in v:
        lo = v["localisation"]
        e = lo["error_m"] or {}
        print(f"map      {lo['map_keyframes']} keyframes from {lo['map']}: "
              + (f"localised after {lo['localised_after_s']:.2f} s" if lo["localised"] else "not localised")
              + f", live error median {_fmt(e.get('median'))} m, p95 {_fmt(e.get('p95'))} m, max "
                f"{_fmt(e.get('max'))} m")
    if "saved_map" in v:
        print(f"map      {v['saved_map']['keyframes']} keyframes saved to {v['saved_map']['folder']}")
    for key, label in (("imu_only", "IMU-only"), ("mono_vo", "mono VO")):
        if key in result:
            b = result[key]
            print(f"{label:<8} ATE se3 {_fmt(b['ate_rmse_se3_m'])} m  sim3 {_fmt(b['ate_rmse_sim3_m'])} m  scale "
                  f"{_fmt(b['sim3_scale'])}")


def eval_vio(args: argparse.Namespace) -> int:
    from genie4d_core.config.loop_closure import LoopClosureConfig
    from genie4d_core.slam.evaluate import evaluate_odometry
    from genie4d_core.types import ImageFrame, ImuNoise, ImuSample

    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.source in PRESETS:
        from genie4d_core.synth.inputs import synthetic_odometry_inputs

        trajectory = None
        if args.trajectory_start and not args.trajectory:
            raise ConfigError("--trajectory-start needs --trajectory")
        if args.trajectory:
            from genie4d_core.synth.recorded import named_or_recorded_trajectory

            trajectory = named_or_recorded_trajectory(args.trajectory, args.source, True, args.trajectory_start)
        print(f"rendering {args.source} seed {args.seed}, {args.duration:.0f} s ...", file=sys.stderr)
        inp = synthetic_odometry_inputs(args.source, args.seed, args.duration, trajectory, args.sensor_seed)
        camera, noise, gt, duration = inp.camera, inp.imu_noise, inp.gt, inp.duration_s
        samples = lambda: inp.samples  # noqa: E731
        name = inp.name
    else:
        from genie4d_core.io import open_source

        path = Path(args.source)
        with open_source(path) as src:
            camera, noise, gt = src.cameras.get("cam0"), src.imu_noise, src.ground_truth()
        if camera is None:
            raise ConfigError(f"{path} has no camera calibration for cam0")

        def samples():
            with open_source(path) as s:
                yield from (x for x in s if isinstance(x, ImuSample | ImageFrame))

        stamps = [g.t_ns for g in gt]
        duration = (stamps[-1] - stamps[0]) * 1e-9 if stamps else 0.0
        name = path.name
    blackout = None
    if args.blackout:
        try:
            start, length = (float(x) for x in args.blackout.split(":"))
        except ValueError:
            raise ConfigError(f"--blackout {args.blackout!r}: expected START:LENGTH in seconds, e.g. 30:3") from None
        if start < 0 or length <= 0:
            raise ConfigError(f"--blackout {args.blackout!r}: START must be >= 0 and LENGTH > 0")
        blackout = (start, length)
    loops = args.loop_closure or args.save_map or args.load_map
    result = evaluate_odometry(samples, camera, noise or ImuNoise(), gt,
                               duration, out_png=out / "vio_trajectory.png", title=f"VIO on {name}",
                               baselines=not args.no_baselines, out_trajectories=out,
                               loop_closure=LoopClosureConfig() if loops else None, blackout_s=blackout,
                               save_map=Path(args.save_map) if args.save_map else None,
                               load_map=Path(args.load_map) if args.load_map else None)
    result.update({"source": args.source, "seed": args.seed if args.source in PRESETS else None,
                   "trajectory": getattr(args, "trajectory", None),
                   "duration_s": duration, "machine": f"{platform.machine()}, {os.cpu_count()} cores",
                   "command": "genie4d eval vio " + " ".join(sys.argv[3:])})
    print_odometry(result)
    json_path = Path(args.json) if args.json else out / "vio.json"
    json_path.write_text(json.dumps(result, indent=2, default=str))
    print(f"wrote {json_path}, {out / 'vio_trajectory.png'} and the trajectories {out / 'vio_estimate_tum.txt'}, "
          f"{out / 'vio_groundtruth_tum.txt'} ({result['estimate_frame']} frame)")
    return 0


def eval_all(args: argparse.Namespace) -> int:
    from genie4d_core.benchmark.report import write_report
    from genie4d_core.benchmark.suite import HELDOUT_SEED_BASE, STAGES, SuiteContext, machine_description, run_suite

    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    presets = tuple(p.strip() for p in args.presets.split(",") if p.strip())
    for p in presets:
        if p not in PRESETS:
            raise ConfigError(f"unknown preset {p!r}; choose from {', '.join(PRESETS)}")
    if args.seed_list:
        seeds = tuple(int(x) for x in args.seed_list.split(","))
    else:
        seeds = tuple(range(args.first_seed, args.first_seed + args.seeds))
    if not seeds or args.duration <= 0:
        raise ConfigError("eval all needs at least one seed and a positive --duration")
    only = None
    if args.only:
        only = tuple(x.strip() for x in args.only.split(","))
        unknown = set(only) - {s.key for s in STAGES}
        if unknown:
            raise ConfigError(f"unknown stage(s) {', '.join(sorted(unknown))}; stages: "
                              f"{', '.join(s.key for s in STAGES)}")
    out = Path(args.out)
    command = "genie4d eval all " + " ".join(sys.argv[3:]) if sys.argv[1:3] == ["eval", "all"] else \
        "genie4d eval all " + " ".join(f"--{k.replace('_', '-')} {v}" for k, v in vars(args).items()
                                       if k in ("out", "presets", "seeds", "duration") and v is not None)
    ctx = SuiteContext(out_dir=out, presets=presets, seeds=seeds, duration_s=args.duration, command=command.strip(),
                       machine=machine_description())
    if any(s < HELDOUT_SEED_BASE for s in seeds):
        print(f"warning: seeds below {HELDOUT_SEED_BASE} are not the held-out benchmark", file=sys.stderr)
    tables = run_suite(ctx, only, progress=lambda msg: print(msg, file=sys.stderr))
    for name, res in ctx.cache.get("ate_runs", {}).items():
        print(f"== {name}")
        print_odometry(res)
    for t in tables:
        if t.status != "ok":
            print(f"{t.key:<12} {t.reason}")
        elif t.key == "runtime":
            for row in t.rows:
                print(f"runtime      {row[0]:<58} {t.cell('ms per frame', row[2]):>8} ms/frame")
    runs = {name: {k: v for k, v in r.items() if k != "plot"} for name, r in ctx.cache.get("ate_runs", {}).items()}
    html_path, json_path = write_report(out, tables, {"command": ctx.command, "machine": ctx.machine,
                                                      "data": ctx.data_text(), "presets": list(presets),
                                                      "seeds": list(seeds), "duration_s": args.duration},
                                        {"odometry_runs": runs})
    print(f"wrote {html_path}, {json_path} and {len([p for p in out.glob('*.png')])} PNGs in {out}")
    return 0


def register(parser: argparse.ArgumentParser) -> None:
    from genie4d_core.cli import eval_semantic4d

    sub = parser.add_subparsers(dest="stage", metavar="STAGE")
    sub.required = True
    eval_semantic4d.register(sub.add_parser("semantic4d", help="APD/EPE/Chamfer of the semantic-4D variants + KLT "
                                                              "baseline"))
    from genie4d_core.cli import world_model

    world_model.register_eval(sub)
    vio = sub.add_parser("vio", help="odometry accuracy and speed (VIO vs IMU-only vs mono VO)",
                         description="genie4d eval vio: " + (__doc__ or "").split("\n\n")[1])
    vio.add_argument("--source", required=True, help=f"recording with ground truth, or a preset: {', '.join(PRESETS)}")
    vio.add_argument("--seed", type=int, default=0, help="seed of a generated preset")
    vio.add_argument("--sensor-seed", type=int,
                     help="seed of a generated preset's sensor noise (IMU, image), default --seed: the same world "
                          "seen again with other sensor noise")
    vio.add_argument("--duration", type=float, default=60.0, help="length of a generated preset [s]")
    vio.add_argument("--trajectory", help="with a preset: follow this recorded EuRoC CSV / TUM trajectory, placed in "
                                          "the street (rigid yaw + translation), or 'circuit' (three laps around "
                                          "the street, about 5 min)")
    vio.add_argument("--json", help="where to write the JSON (default: OUT/vio.json)")
    vio.add_argument("--out", default="out/eval_vio", help="folder for the JSON and the PNG")
    vio.add_argument("--no-baselines", action="store_true", help="skip IMU-only and mono VO")
    vio.add_argument("--loop-closure", action="store_true",
                     help="close loops over the keyframes (place recognition + 4-DoF pose graph): score the optimised "
                          "trajectory, the odometry's ATE as ate_rmse_se3_m_odometry, loop_closures and false_loops")
    vio.add_argument("--trajectory-start", type=float, default=0.0,
                     help="with --trajectory: begin this far into the file [s] (placed as the whole file is: a later "
                          "run through the same places)")
    vio.add_argument("--blackout", metavar="START:LENGTH",
                     help="drop the camera's images for LENGTH s from START s (the IMU goes on): the VIO loses track; "
                          "with loop closure, reports when the next segment re-joins the map")
    vio.add_argument("--save-map", metavar="DIR",
                     help="write the run's place map (keyframes, landmarks, optimised poses, its alignment to the "
                          "ground truth) to DIR (implies --loop-closure)")
    vio.add_argument("--load-map", metavar="DIR",
                     help="localise in a place map saved by --save-map: when, and the live pose error under the "
                          "map's stored alignment (implies --loop-closure)")
    vio.set_defaults(func=eval_vio)
    every = sub.add_parser("all", help="every evaluation on the held-out synthetic benchmark: report.html + JSON + PNG",
                           description="genie4d eval all: " + (__doc__ or "").split("\n\n")[2])
    every.add_argument("--out", default="out/eval_all", help="folder for report.html, results.json and the PNGs")
    every.add_argument("--presets", default="euroc", help=f"comma-separated presets ({', '.join(PRESETS)})")
    every.add_argument("--seeds", type=int, default=2, help="number of held-out seeds per preset")
    every.add_argument("--first-seed", type=int, default=1000, help="first held-out seed")
    every.add_argument("--seed-list", help="explicit comma-separated seeds (overrides --seeds/--first-seed)")
    every.add_argument("--duration", type=float, default=20.0, help="length of each generated sequence [s]")
    every.add_argument("--only", help="comma-separated stage keys to run (default: all)")
    every.set_defaults(func=eval_all)
