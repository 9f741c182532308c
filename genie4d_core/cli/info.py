"""``genie4d info SOURCE``: what a recording holds, as genie4d reads it (streams and roles, calibration, rates,
duration, ground truth), after one full streaming pass that also counts any dropped messages."""
from __future__ import annotations

import argparse
import json
from collections import Counter, defaultdict

from tqdm import tqdm

from genie4d_core.io import SourceOptions, open_source
from genie4d_core.io.base import SensorSource
from genie4d_core.types import ImageFrame, ImuSample, PoseSample


def summarize(source: SensorSource, progress: bool = False) -> dict:
    """One pass over the source: per-stream counts, first/last stamps and mean rates."""
    first: dict[str, int] = {}
    last: dict[str, int] = {}
    counts: Counter = Counter()
    shapes: dict[str, str] = {}
    for s in tqdm(source, desc="reading", unit="msg", disable=not progress, mininterval=1.0):
        if isinstance(s, ImageFrame):
            key = f"image:{s.sensor}"
            shapes.setdefault(key, f"{s.width}x{s.height} {s.encoding}")
        elif isinstance(s, ImuSample):
            key = "imu"
        else:
            assert isinstance(s, PoseSample)
            key = f"ground_truth:{s.parent_frame}->{s.child_frame}"
        first.setdefault(key, s.t_ns)
        last[key] = s.t_ns
        counts[key] += 1
    streams = defaultdict(dict)
    for key, n in sorted(counts.items()):
        span_s = (last[key] - first[key]) * 1e-9
        streams[key] = {"messages": n, "rate_hz": round((n - 1) / span_s, 2) if span_s > 0 else None,
                        **({"format": shapes[key]} if key in shapes else {})}
    t0, t1 = (min(first.values()), max(last.values())) if first else (None, None)
    return {
        "path": str(source.path), "kind": source.kind,
        "duration_s": round((t1 - t0) * 1e-9, 3) if first else 0.0, "start_ns": t0,
        "streams": dict(streams),
        "cameras": {n: {"width": c.width, "height": c.height, "fx": c.fx, "fy": c.fy, "cx": c.cx, "cy": c.cy,
                        "distortion_model": c.distortion_model, "distortion": list(c.distortion)}
                    for n, c in source.cameras.items()},
        "imu_noise": vars(source.imu_noise) if source.imu_noise else None,
        "dropped": dict(source.skips),
    }


def cmd_info(args: argparse.Namespace) -> int:
    with open_source(args.source, SourceOptions(calibration=args.calibration, strict=args.strict)) as source:
        if not args.json:
            print(source.describe())
        info = summarize(source, progress=not args.json)
    if args.json:
        print(json.dumps(info, indent=2))
    else:
        print(f"duration {info['duration_s']} s")
        for key, s in info["streams"].items():
            print(f"  {key:<32} {s['messages']:>7} msgs  {s['rate_hz'] or '-':>8} Hz  {s.get('format', '')}")
        print(f"dropped: {info['dropped'] or 'none'}")
    return 0


def register(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("source", help="bag (.bag/.mcap), rosbag2 folder, EuRoC ASL folder or TUM folder")
    parser.add_argument("--calibration", help="EuRoC-style sensor.yaml for cam0 when the source has none")
    parser.add_argument("--strict", action="store_true", help="fail on the first bad message instead of dropping it")
    parser.add_argument("--json", action="store_true", help="machine-readable output")
    parser.set_defaults(func=cmd_info)
