"""numpy's BLAS thread pool, kept at one thread while the CPU mapping pipeline runs.

OpenBLAS (numpy's BLAS, and the copy OpenCV ships) leaves its worker threads busy-waiting for new work for a long
while after every multi-threaded call (its thread timeout, ~2^28 cycles by default, about 0.1 s). On a 2-core
machine those spinning threads take the cores from OpenCV's own worker threads: a DIS optical-flow call at 752x480
measured 14.3 ms back to back, 25.7 ms right after a 600 x 600 matrix product, 15.5 ms after the same product with
one BLAS thread. The dense BA's own BLAS products (6 x 2P by 2P x 6 per edge, the 6n x nP Schur product) were no
faster on two threads. So the dense BA runs with one BLAS thread (:func:`single_threaded_blas`), and so does the
``genie4d map`` command's on-line loop (VIO, dense BA, mapper): on the synthetic EuRoC benchmark (seed 0, 30 s,
2-core machine) its on-line time fell from 0.302 to 0.275 s per keyframe with the same map.
"""
from __future__ import annotations

from contextlib import AbstractContextManager

from threadpoolctl import ThreadpoolController

_controller: ThreadpoolController | None = None


def blas_thread_counts() -> list[int]:
    """Threads of every BLAS library loaded in this process (numpy's OpenBLAS, OpenCV's), in load order."""
    return [lib["num_threads"] for lib in _blas_controller().info() if lib["user_api"] == "blas"]


def single_threaded_blas() -> AbstractContextManager:
    """Context manager: every loaded BLAS library at one thread inside, the previous counts restored on exit
    (~20 µs a use). Torch's own thread pool is not touched."""
    return _blas_controller().limit(limits=1, user_api="blas")


def _blas_controller() -> ThreadpoolController:
    # Finding the loaded libraries costs ~2 ms: once per process (numpy and cv2 are loaded by the callers' imports).
    global _controller
    if _controller is None:
        import cv2  # noqa: F401  (its OpenBLAS copy must be loaded to be found)
        import numpy  # noqa: F401

        _controller = ThreadpoolController()
    return _controller
