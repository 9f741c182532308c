"""One BLAS thread inside the dense BA and the map command's on-line loop (genie4d_core.blas; the dense BA's own use:
tests/core/slam/test_dense_ba.py)."""
from __future__ import annotations

import numpy as np
from threadpoolctl import threadpool_limits

from genie4d_core.blas import blas_thread_counts, single_threaded_blas


def test_single_threaded_blas_limits_and_restores():
    with threadpool_limits(limits=2, user_api="blas"):  # as on a 2-core machine, whatever this one has
        before = blas_thread_counts()
        assert before and all(n == 2 for n in before)  # numpy's OpenBLAS (and OpenCV's copy) are found
        with single_threaded_blas():
            assert blas_thread_counts() == [1] * len(before)
            a = np.random.default_rng(0).normal(size=(64, 64))
            np.testing.assert_allclose(a @ np.linalg.inv(a), np.eye(64), atol=1e-8)  # BLAS still works
        assert blas_thread_counts() == before

