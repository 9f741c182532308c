"""``genie4d synth``: generate a synthetic sequence with full ground truth in any genie4d format.

    genie4d synth --preset euroc --seed 0 --duration 10 --format mcap --out bags/euroc_synth_10s.mcap

The sensor streams go into the recording (the preset's camera as ``cam0``, IMU, depth/labels/instances where the
format holds them, ground-truth poses on the format's ground-truth topic or file); the full ground truth goes
beside it: ``<out without suffix>/gt/`` for file formats, ``<out>/gt/`` for folders (see ``gt/README.md``).
``--trajectory FILE`` replays a recorded motion (EuRoC state CSV or TUM groundtruth.txt) through a smooth spline
(low-passed: motion-capture jitter is not motion; see ``SplineTrajectory.from_recorded``).
"""
from __future__ import annotations

import argparse
import logging
from dataclasses import replace
from pathlib import Path

import numpy as np
from tqdm import tqdm

from genie4d_core.errors import ConfigError
from genie4d_core.io import FORMATS, open_writer
from genie4d_core.synth.recorded import named_or_recorded_trajectory
from genie4d_core.types import ImageFrame, PoseSample

OVERRIDABLE = ("distort", "motion_blur", "exposure_variation", "noise_sigma_dn", "resolution_scale")


def depth_m_to_mm(depth_m: np.ndarray) -> np.ndarray:
    """32FC1 metres -> 16UC1 millimetres (0 = no data, as RGB-D drivers publish it; compresses far better)."""
    mm = np.nan_to_num(depth_m, nan=0.0, posinf=0.0) * 1000.0
    return np.clip(np.round(mm), 0, 65535).astype(np.uint16)


def ground_truth_dir(out: Path, fmt: str) -> Path:
    return out if fmt in ("asl", "tum") else out.parent / out.stem


def cmd_synth(args: argparse.Namespace) -> int:
    from genie4d_core.synth import generate

    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    out = Path(args.out)
    overrides = {k: v for k, v in ((k, getattr(args, k)) for k in OVERRIDABLE) if v is not None}
    trajectory = (named_or_recorded_trajectory(args.trajectory, args.preset, args.place_in_scene)
                  if args.trajectory else None)
    seq = generate(args.preset, args.seed, args.duration, trajectory, **overrides)
    gt_root = ground_truth_dir(out, args.format)
    if (gt_root / "gt").exists():
        raise ConfigError(f"ground truth folder {gt_root / 'gt'} exists already; choose a new --out")
    sensors = args.sensors.split(",") if args.sensors else None
    image_sensor = seq.preset.image_sensor
    if sensors is not None:  # the CLI calls the preset's camera cam0, like every reader does
        sensors = [image_sensor if s == "cam0" else s for s in sensors]
    layout = args.layout or ("tum" if args.preset.startswith("tum") else "euroc")
    camera = replace(seq.camera, name="cam0")
    writer = open_writer(args.format, out, {"cam0": camera}, seq.imu_noise, layout=layout,
                         camera_rate_hz=seq.preset.frame_rate_hz)
    poses = seq.camera_poses() if layout == "tum" or args.format == "tum" else seq.body_poses()
    poses = poses[:: max(1, round(len(poses) / max(1.0, seq.duration_s * args.gt_rate_hz)))]
    frames_dir = gt_root / "gt" / "frames" if args.gt_frames else None
    n_frames = len(seq.frame_times_ns())
    with writer, tqdm(total=n_frames, unit="frame", desc=f"synth {args.preset}", disable=args.quiet) as bar:
        pending = iter(poses)
        next_pose: PoseSample | None = next(pending, None)
        for sample in seq.iter_samples(sensors, frames_dir=frames_dir):
            while next_pose is not None and next_pose.t_ns <= sample.t_ns:
                if args.format != "asl":
                    writer.write(next_pose)
                next_pose = next(pending, None)
            if isinstance(sample, ImageFrame):
                if sample.sensor == "depth" and args.depth_encoding == "16UC1":
                    sample = replace(sample, image=depth_m_to_mm(sample.image), encoding="16UC1")
                if sample.sensor == image_sensor:
                    sample = replace(sample, sensor="cam0")
                    bar.update(1)
                writer.write(sample)
            else:
                writer.write(sample)
        if args.format == "asl":
            writer.write_states(seq.states())
    paths = seq.write_ground_truth(gt_root, frames=False)
    print(writer.report.summary())
    print(f"ground truth in {gt_root / 'gt'} ({', '.join(sorted(paths))})")
    return 0


def register(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--preset", required=True, choices=("euroc", "tum-dynamic", "phone"))
    parser.add_argument("--seed", type=int, default=0, help="same seed -> byte-identical output")
    parser.add_argument("--duration", type=float, default=10.0, help="sequence length [s]")
    parser.add_argument("--trajectory", help="EuRoC state CSV or TUM trajectory to follow (smooth spline), or "
                                             "'circuit' (laps around the street, the camera looking outward)")
    parser.add_argument("--place-in-scene", action="store_true",
                        help="move the --trajectory into the street (rigid yaw + translation; the motion is unchanged)")
    parser.add_argument("--format", required=True, choices=FORMATS)
    parser.add_argument("--layout", choices=("euroc", "tum"), help="ros1 topic layout (default: from the preset)")
    parser.add_argument("--out", required=True, help=".mcap / .bag file, or a new folder for asl / tum")
    parser.add_argument("--sensors", help="streams written to the recording, e.g. imu,cam0 (default: all: "
                                          "imu,cam0,depth,labels,instances)")
    parser.add_argument("--gt-frames", action=argparse.BooleanOptionalAction, default=True,
                        help="write per-frame depth/labels/instances to gt/frames (default: yes)")
    parser.add_argument("--depth-encoding", choices=("32FC1", "16UC1"), default="32FC1",
                        help="depth images in metres (float) or millimetres (uint16) in the recording")
    parser.add_argument("--gt-rate-hz", type=float, default=100.0, help="rate of the ground-truth poses in the bag")
    parser.add_argument("--distort", action=argparse.BooleanOptionalAction, default=None, help="radtan lens")
    parser.add_argument("--motion-blur", action=argparse.BooleanOptionalAction, default=None)
    parser.add_argument("--exposure-variation", type=float, help="relative auto-exposure amplitude")
    parser.add_argument("--noise-sigma-dn", type=float, help="image noise std. dev. [0..255]")
    parser.add_argument("--resolution-scale", type=float, help="scale the preset's image size")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.set_defaults(func=cmd_synth)
