"""The ROS-free sub-commands of ``genie4d`` (synth, info, convert, eval, train, map, viz, capture): argparse
front-ends over the library, importable and testable without ROS (``python -m genie4d_core.cli COMMAND``). The
``genie4d`` entry point (``genie4d_ros.cli``) adds the commands that need ROS (run, launch, doctor, view,
capture-server) to :data:`COMMANDS`.

Each command lives in its own module with a ``register(parser)`` function; only the module of the command that runs
is imported (``--help`` of the whole tool lists the commands without importing any)."""
from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from genie4d_core import Genie4DError, __version__

COMMANDS: dict[str, tuple[str, str]] = {
    "synth": ("generate a synthetic sequence (euroc, tum-dynamic, phone) with full ground truth in any format",
              "genie4d_core.cli.synth:register"),
    "eval": ("evaluation commands that print and save figures: vio, semantic4d, all (report.html of every "
             "evaluation)", "genie4d_core.cli.eval:register"),
    "train": ("train learned modules: semantic4d (pairwise 4D model + Semantic Injection Adapter), refiner "
              "(diffusion refiner, backbone frozen), world-model (latent actions + JEPA dynamics, perception frozen)",
              "genie4d_core.cli.train:register"),
    "export": ("export a learned model (semantic4d, refiner, world-model) to ONNX, checked against torch in ONNX "
               "Runtime", "genie4d_core.cli.export:register"),
    "map": ("build a Gaussian-splatting map from a sequence (VIO poses + dense BA depth)",
            "genie4d_core.cli.map:register"),
    "viz": ("qualitative figures of a recording: key-frames, dense flow, motion magnitude, corner trajectories, "
            "video", "genie4d_core.cli.viz:register"),
    "capture": ("desktop capture client: stream --camera N, --video FILE or --bag FILE to a capture server",
                "genie4d_core.cli.capture:register"),
    "info": ("describe a recording as genie4d reads it: streams, calibration, rates, duration, dropped messages",
             "genie4d_core.cli.info:register"),
    "convert": ("convert a recording (EuRoC/TUM bag or folder, rosbag2, MCAP) to mcap, ros1, asl or tum",
                "genie4d_core.cli.convert:register"),
}
"""Command name -> (help line, ``module:register``)."""


def build_parser(commands: dict[str, tuple[str, str]], command: str | None = None,
                 prog: str = "genie4d") -> argparse.ArgumentParser:
    """The parser of ``commands``; only ``command``'s module is imported and registers its options."""
    parser = argparse.ArgumentParser(
        prog=prog, description="genie4d: visual-inertial Gaussian-splatting SLAM, semantic 4D and world model on "
                               "ROS 2.")
    parser.add_argument("--version", action="version", version=f"genie4d {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name, (help_line, target) in commands.items():
        p = sub.add_parser(name, help=help_line, description=help_line)
        if name == command:
            module_name, func_name = target.split(":")
            getattr(importlib.import_module(module_name), func_name)(p)
    return parser


def run(commands: dict[str, tuple[str, str]], argv: Sequence[str] | None = None, prog: str = "genie4d") -> int:
    """Parse ``argv`` and run the command: its exit code, 2 on a Genie4DError (message on stderr), 130 on Ctrl-C."""
    argv = list(sys.argv[1:] if argv is None else argv)
    command = next((a for a in argv if not a.startswith("-")), None)
    args = build_parser(commands, command if command in commands else None, prog).parse_args(argv)
    args.argv = argv  # the command line itself (a command that re-launches itself, e.g. under torchrun)
    try:
        return int(args.func(args) or 0)
    except Genie4DError as exc:
        print(f"genie4d {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"genie4d {args.command}: interrupted", file=sys.stderr)
        return 130
