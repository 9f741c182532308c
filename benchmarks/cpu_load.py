"""Busy processes beside a benchmark's run (a robot's computer is never idle): each spins one core until the
benchmark that started it ends, also when the benchmark is killed."""
from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Iterator
from contextlib import contextmanager

HOG = "import os, sys\nparent = int(sys.argv[1])\nwhile os.getppid() == parent:\n    pass"
"""A CPU-bound process that ends with the benchmark, also when the benchmark is killed (run it with the
benchmark's pid as its argument: a parent that exits before the process starts is caught too)."""


@contextmanager
def busy_processes(n: int) -> Iterator[None]:
    """``n`` :data:`HOG` processes for the duration of the block, killed and reaped after it."""
    hogs = [subprocess.Popen([sys.executable, "-c", HOG, str(os.getpid())], start_new_session=True)
            for _ in range(n)]
    try:
        yield
    finally:
        for h in hogs:
            h.kill()
            h.wait()
