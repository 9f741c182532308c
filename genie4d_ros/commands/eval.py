"""``genie4d eval <stage>``: evaluation commands that print and save figures (JSON + PNG).

``genie4d eval vio --source PATH_OR_PRESET [--seed N] [--duration S] [--json FILE] [--out DIR]`` runs the VIO, IMU-only
dead reckoning and vision-only mono VO on a recording (any format genie4d reads, with ground truth) or on a freshly
generated synthetic preset, and reports ATE SE(3)/Sim(3), Sim(3) scale, RPE per metre, real-time factor, frames,
keyframes and lost segments.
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


def eval_vio(args: argparse.Namespace) -> int:
    from genie4d_core.slam.evaluate import evaluate_odometry
    from genie4d_core.types import ImageFrame, ImuNoise, ImuSample

    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.source in PRESETS:
        from genie4d_core.geometry import quat_wxyz_to_xyzw
        from genie4d_core.synth import generate
        from genie4d_core.types import PoseSample

        seq = generate(args.source, args.seed, args.duration)
        print(f"rendering {args.source} seed {args.seed}, {args.duration:.0f} s ...", file=sys.stderr)
        cached = [s for s in seq.iter_samples(["imu", seq.preset.image_sensor])]
        cached = [s if not (isinstance(s, ImageFrame) and s.sensor == seq.preset.image_sensor) else
                  ImageFrame(s.t_ns, s.image, s.encoding, "cam0", s.frame_id) for s in cached]
        gt = [PoseSample(g.t_ns, g.p_world_m, quat_wxyz_to_xyzw(g.quat_world_body_wxyz)) for g in seq.states()]
        camera, noise, duration = seq.camera, seq.imu_noise, seq.duration_s
        samples = lambda: cached  # noqa: E731
        name = f"{args.source} seed {args.seed}"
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
    result = evaluate_odometry(samples, camera, noise or ImuNoise(), gt,
                               duration, out_png=out / "vio_trajectory.png", title=f"VIO on {name}",
                               baselines=not args.no_baselines)
    result.update({"source": args.source, "seed": args.seed if args.source in PRESETS else None,
                   "duration_s": duration, "machine": f"{platform.machine()}, {os.cpu_count()} cores",
                   "command": "genie4d eval vio " + " ".join(sys.argv[3:])})
    v = result["vio"]
    print(f"VIO      ATE se3 {_fmt(v['ate_rmse_se3_m'])} m  sim3 {_fmt(v['ate_rmse_sim3_m'])} m  scale "
          f"{_fmt(v['sim3_scale'])}  RPE {_fmt(v['rpe_trans_m_per_m'])} m/m  "
          f"realtime x{_fmt(v['realtime_factor'], '.1f')}  frames {v['frames']} keyframes {v['keyframes']} "
          f"lost {v['lost_segments']}")
    for key, label in (("imu_only", "IMU-only"), ("mono_vo", "mono VO")):
        if key in result:
            b = result[key]
            print(f"{label:<8} ATE se3 {_fmt(b['ate_rmse_se3_m'])} m  sim3 {_fmt(b['ate_rmse_sim3_m'])} m  scale "
                  f"{_fmt(b['sim3_scale'])}")
    json_path = Path(args.json) if args.json else out / "vio.json"
    json_path.write_text(json.dumps(result, indent=2, default=str))
    print(f"wrote {json_path} and {out / 'vio_trajectory.png'}")
    return 0


def register(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="stage", metavar="STAGE")
    sub.required = True
    vio = sub.add_parser("vio", help="odometry accuracy and speed (VIO vs IMU-only vs mono VO)",
                         description="genie4d eval vio: " + (__doc__ or "").split("\n\n")[1])
    vio.add_argument("--source", required=True, help=f"recording with ground truth, or a preset: {', '.join(PRESETS)}")
    vio.add_argument("--seed", type=int, default=0, help="seed of a generated preset")
    vio.add_argument("--duration", type=float, default=60.0, help="length of a generated preset [s]")
    vio.add_argument("--json", help="where to write the JSON (default: OUT/vio.json)")
    vio.add_argument("--out", default="out/eval_vio", help="folder for the JSON and the PNG")
    vio.add_argument("--no-baselines", action="store_true", help="skip IMU-only and mono VO")
    vio.set_defaults(func=eval_vio)
