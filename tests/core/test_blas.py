"""One BLAS thread inside the dense BA and the map command's on-line loop (genie4d_core.blas)."""
from __future__ import annotations

import cv2
import numpy as np
from threadpoolctl import threadpool_limits

from genie4d_core.blas import blas_thread_counts, single_threaded_blas
from genie4d_core.slam.dense_ba import DenseBA, DenseBAConfig
from genie4d_core.synth import generate


def test_single_threaded_blas_limits_and_restores():
    with threadpool_limits(limits=2, user_api="blas"):  # as on a 2-core machine, whatever this one has
        before = blas_thread_counts()
        assert before and all(n == 2 for n in before)  # numpy's OpenBLAS (and OpenCV's copy) are found
        with single_threaded_blas():
            assert blas_thread_counts() == [1] * len(before)
            a = np.random.default_rng(0).normal(size=(64, 64))
            np.testing.assert_allclose(a @ np.linalg.inv(a), np.eye(64), atol=1e-8)  # BLAS still works
        assert blas_thread_counts() == before


def test_dense_ba_runs_its_flow_and_solve_with_one_blas_thread():
    seq = generate("euroc", 0, 2.0, distort=False, resolution_scale=0.25, motion_blur=False)
    ba = DenseBA(seq.camera, DenseBAConfig(window=3, iterations=1))
    seen: list[list[int]] = []

    class Probe:  # the real DIS, recording the BLAS threads at each call
        def __init__(self, dis):
            self.dis = dis

        def calc(self, a, b, flow):
            seen.append(blas_thread_counts())
            return self.dis.calc(a, b, flow)

    ba._dis = Probe(cv2.DISOpticalFlow_create(ba.config.dis_preset))
    with threadpool_limits(limits=2, user_api="blas"):
        for k in (10, 14, 18):
            f = seq.render_frame(k)
            res = ba.add_keyframe(f.t_ns, f.image, f.T_world_cam)
        assert res is not None and np.isfinite(res.T_world_cam).all()
        assert seen and all(counts == [1] * len(counts) for counts in seen)
        assert all(n == 2 for n in blas_thread_counts())  # restored for the caller
