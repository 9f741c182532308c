"""The ``genie4d`` command line: one argparse sub-command per job.

Each sub-command lives in its own module and registers itself through :data:`SUBCOMMANDS`
(``name -> "module:register"``); modules are imported only when their command runs or ``--help`` is asked,
so that a missing optional dependency breaks only the command that needs it.
"""
from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Callable, Sequence

from genie4d_core import Genie4DError, __version__

# name -> (help line, "module:function"); the function takes the sub-parser and sets ``func`` on it.
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "doctor": (
        "check the installation: versions, message packages, a DDS pub/sub self-test",
        "genie4d_ros.doctor:register",
    ),
    "synth": (
        "generate a synthetic sequence (euroc, tum-dynamic, phone) with full ground truth in any format",
        "genie4d_core.cli.synth:register",
    ),
    "eval": (
        "evaluation commands that print and save figures: vio, semantic4d, all (report.html of every evaluation)",
        "genie4d_core.cli.eval:register",
    ),
    "train": (
        "train learned modules: semantic4d (pairwise 4D model + Semantic Injection Adapter), refiner (diffusion "
        "refiner, backbone frozen), world-model (latent actions + JEPA dynamics, perception frozen)",
        "genie4d_core.cli.train:register",
    ),
    "map": (
        "build a Gaussian-splatting map from a sequence (VIO poses + dense BA depth)",
        "genie4d_core.cli.map:register",
    ),
    "viz": (
        "qualitative figures of a recording: key-frames, dense flow, motion magnitude, corner trajectories, video",
        "genie4d_core.cli.viz:register",
    ),
    "view": (
        "serve the running graph's topics to Foxglove over a local WebSocket (foxglove-sdk)",
        "genie4d_ros.commands.view:register",
    ),
    "capture-server": (
        "live capture server: phones/desktop clients stream camera + IMU over WebSocket, published as ROS topics",
        "genie4d_ros.commands.capture_server:register",
    ),
    "capture": (
        "desktop capture client: stream --camera N, --video FILE or --bag FILE to a capture server",
        "genie4d_core.cli.capture:register",
    ),
    "info": (
        "describe a recording as genie4d reads it: streams, calibration, rates, duration, dropped messages",
        "genie4d_core.cli.info:register",
    ),
    "run": (
        "main job: replay a recording through the node graph, record every topic, write a report",
        "genie4d_ros.commands.run:register",
    ),
    "launch": (
        "run the node graph (config/graph.yaml) as one process per node, restarting crashed nodes",
        "genie4d_ros.commands.launch:register",
    ),
    "convert": (
        "convert a recording (EuRoC/TUM bag or folder, rosbag2, MCAP) to mcap, ros1, asl or tum",
        "genie4d_core.cli.convert:register",
    ),
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="genie4d",
        description="genie4d: visual-inertial Gaussian-splatting SLAM, semantic 4D and world model on ROS 2.",
    )
    parser.add_argument("--version", action="version", version=f"genie4d {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name, (help_line, target) in SUBCOMMANDS.items():
        module_name, func_name = target.split(":")
        register: Callable[[argparse.ArgumentParser], None] = getattr(importlib.import_module(module_name), func_name)
        register(sub.add_parser(name, help=help_line, description=help_line))
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except Genie4DError as exc:
        print(f"genie4d {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"genie4d {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
