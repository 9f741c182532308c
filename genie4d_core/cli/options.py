"""Options shared by several commands (registered torch-free: ``--help`` imports no torch)."""
from __future__ import annotations

import argparse


def add_device_options(p: argparse.ArgumentParser, distributed: bool) -> None:
    """--device (and, for a loop that supports it, --nproc) of a training command."""
    from genie4d_core.compute import DEVICES  # torch-free: --help imports no torch

    p.add_argument("--device", default="cpu", metavar="{" + ",".join(DEVICES) + "}",
                   help="where to train: cpu (default), cuda (cuda:N), auto (CUDA when available)")
    if distributed:
        p.add_argument("--nproc", type=int, metavar="N",
                       help="data-parallel processes on this machine (runs the command under torchrun; gloo on "
                            "CPU, NCCL on CUDA); or start it with torchrun yourself")
