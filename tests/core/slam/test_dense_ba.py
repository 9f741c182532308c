"""Dense BA on a synthetic window with known poses and depth: converges from perturbed inputs."""
from __future__ import annotations

import numpy as np
import pytest

from genie4d_core.slam.dense_ba import DenseBA, DenseBAConfig, DenseBAError
from genie4d_core.synth import generate


@pytest.fixture(scope="module")
def seq():
    return generate("euroc", 0, 8.0, distort=False, resolution_scale=0.5, motion_blur=False)


def _gt_depth(seq, k, ba):
    import cv2

    return cv2.resize(seq.render_frame(k, with_image=False).depth_m, (ba.w, ba.h), interpolation=cv2.INTER_NEAREST)


def test_converges_from_perturbed_poses_and_depth(seq):
    ba = DenseBA(seq.camera, DenseBAConfig(window=4, iterations=6))
    rng = np.random.default_rng(0)
    frames = list(range(100, 140, 10))
    res = None
    init_err, gt_T = [], []
    for k in frames:
        f = seq.render_frame(k)
        gt_T.append(f.T_world_cam)
        T = f.T_world_cam.copy()
        T[:3, 3] += rng.normal(0, 0.01, 3)
        gd = _gt_depth(seq, k, ba)
        d0 = np.where(gd > 0, gd * rng.uniform(0.7, 1.3, gd.shape), 0).astype(np.float32)
        init_err.append(np.median(np.abs(d0[gd > 0] - gd[gd > 0]) / gd[gd > 0]))
        res = ba.add_keyframe(f.t_ns, f.image, T, depth_init_m=d0)
    assert res is not None and res.depth_m.shape == (4, ba.h, ba.w) and len(res.edges) >= 6
    assert res.cost_history[-1] < 0.7 * res.cost_history[0]
    errs = []
    for i, k in enumerate(frames):
        gd = _gt_depth(seq, k, ba)
        ok = (gd > 0) & (res.depth_m[i] > 0)
        errs.append(np.median(np.abs(res.depth_m[i][ok] - gd[ok]) / gd[ok]))
    print("dense-BA depth median AbsRel init", np.round(init_err, 3), "-> refined", np.round(errs, 3))
    assert np.mean(errs[:-1]) < np.mean(init_err[:-1])
    t_err = [np.linalg.norm(res.T_world_cam[i][:3, 3] - gt_T[i][:3, 3]) for i in range(4)]
    assert max(t_err) < 0.1
    assert np.all((res.confidence >= 0) & (res.confidence <= 1))


def test_rejects_nan_pose(seq):
    ba = DenseBA(seq.camera)
    f = seq.render_frame(0)
    T = f.T_world_cam.copy()
    T[1, 1] = np.nan
    with pytest.raises(DenseBAError, match="finite"):
        ba.add_keyframe(f.t_ns, f.image, T)
