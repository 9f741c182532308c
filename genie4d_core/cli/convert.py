"""``genie4d convert IN OUT --format {mcap,ros1,asl,tum}``: any readable recording to any writable format."""
from __future__ import annotations

import argparse
import logging
import sys

from tqdm import tqdm

from genie4d_core.io import FORMATS, SourceOptions, open_source, open_writer
from genie4d_core.types import PoseSample

log = logging.getLogger("genie4d.convert")


def cmd_convert(args: argparse.Namespace) -> int:
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    options = SourceOptions(camera_topics=tuple(args.camera_topic) if args.camera_topic else None,
                            imu_topic=args.imu_topic, ground_truth_topic=args.gt_topic, calibration=args.calibration,
                            strict=args.strict)
    with open_source(args.input, options) as source:
        print(source.describe(), file=sys.stderr)
        layout = args.layout or ("tum" if "tum" in source.kind else "euroc")
        states = source.ground_truth_states()
        with open_writer(args.format, args.output, source.cameras, source.imu_noise, layout=layout,
                         camera_rate_hz=None) as writer:
            for sample in tqdm(source, desc="convert", unit="msg", disable=args.quiet, mininterval=1.0):
                if states is not None and isinstance(sample, PoseSample):
                    continue  # the full states are written below, where the format has a place for them
                writer.write(sample)
            if states is not None:
                writer.write_states(states)
        if source.skips:
            print(f"dropped input messages: {dict(source.skips)}", file=sys.stderr)
    print(writer.report.summary())
    return 0


def register(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("input", help="bag (.bag/.mcap), rosbag2 folder, EuRoC ASL folder or TUM folder")
    parser.add_argument("output", help="output path (.mcap file, .bag file, or a new folder for asl/tum)")
    parser.add_argument("--format", required=True, choices=FORMATS, help="output format")
    parser.add_argument("--layout", choices=("euroc", "tum"), help="ros1 topic layout (default: from the input)")
    parser.add_argument("--camera-topic", action="append", help="image topic to use as a camera (repeatable)")
    parser.add_argument("--imu-topic", help="IMU topic (default: the first sensor_msgs/Imu topic)")
    parser.add_argument("--gt-topic", help="ground-truth topic")
    parser.add_argument("--calibration", help="EuRoC-style sensor.yaml for cam0 when the input has none")
    parser.add_argument("--strict", action="store_true", help="fail on the first bad message instead of dropping it")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.set_defaults(func=cmd_convert)
