"""``genie4d viz SOURCE --out DIR``: qualitative figures of a recording's camera stream.

RGB key-frames at increasing time, dense optical flow (Farneback, HSV colour wheel), motion-magnitude maps and
Shi–Tomasi corner trajectories colour-coded by time (with a colour bar) for an early and a later window, as PNGs, plus
an MP4 (or GIF) of the tracks over time. ``--inset x,y,w,h`` adds a magnified zoom of that region to every panel.
"""
from __future__ import annotations

import argparse
import logging
from pathlib import Path


def run_viz(args: argparse.Namespace) -> int:
    from genie4d_core.viz import VizConfig, make_figures, parse_inset

    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    cfg = VizConfig(sensor=args.sensor, keyframes=args.keyframes, window_frames=args.window, max_corners=args.corners,
                    inset=parse_inset(args.inset), inset_zoom=args.zoom, video=args.video,
                    max_frames=args.max_frames, stride=args.stride, start_s=args.start)
    res = make_figures(Path(args.source), Path(args.out), cfg)
    info = res.info
    w = info["windows"]
    print(f"{info['frames']} frames {info['image_size'][0]}x{info['image_size'][1]} {info['encoding']} over "
          f"{info['duration_s']:.2f} s; flow scale {info['flow_scale_px_per_frame']:.2f} px/frame; tracks: early "
          f"{w['early']['tracks']}, later {w['later']['tracks']}")
    for name, path in res.paths.items():
        print(f"  {name:<17} {path}")
    return 0


def register(parser: argparse.ArgumentParser) -> None:
    parser.description = (__doc__ or "").split("\n\n")[1]
    parser.add_argument("source", help="any recording genie4d reads (bag, MCAP, rosbag2, EuRoC/TUM folder)")
    parser.add_argument("--out", required=True, help="output folder")
    parser.add_argument("--inset", help="zoom-in region x,y,w,h in source pixels")
    parser.add_argument("--zoom", type=float, default=2.0, help="inset magnification")
    parser.add_argument("--sensor", default="cam0", help="camera role (default cam0)")
    parser.add_argument("--keyframes", type=int, default=6, help="key-frames / flow panels")
    parser.add_argument("--window", type=int, default=20, help="frames per trajectory window")
    parser.add_argument("--corners", type=int, default=200, help="Shi–Tomasi corners per window")
    parser.add_argument("--video", choices=("mp4", "gif", "none"), default="mp4", help="video of the tracks")
    parser.add_argument("--max-frames", type=int, default=400, help="frames read from the source")
    parser.add_argument("--stride", type=int, default=1, help="keep every N-th frame")
    parser.add_argument("--start", type=float, default=0.0, help="skip this long from the start [s]")
    parser.set_defaults(func=run_viz)
