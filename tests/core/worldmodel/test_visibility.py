"""Which object points a camera sees (known answers on a hand-made depth image) and the visible-view windows of
training: only the seen points are kept, the same ones at every step."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from genie4d_core.errors import ConfigError
from genie4d_core.worldmodel.data import subsample_points
from genie4d_core.worldmodel.visibility import anchor_visibility


def test_anchor_visibility_tests_the_image_the_front_and_the_depth():
    K = np.array([[100.0, 0, 50.0], [0, 100.0, 40.0], [0, 0, 1]])
    depth = np.zeros((80, 100), np.float32)
    depth[:, :50] = 5.0  # a wall at 5 m on the left half, nothing on the right
    pts = np.array([[-0.5, 0.0, 4.0],   # left, in front of the wall: seen
                    [-0.5, 0.0, 8.0],   # left, behind the wall: hidden
                    [0.5, 0.0, 8.0],    # right, nothing in front: seen
                    [0.0, 0.0, -2.0],   # behind the camera
                    [9.0, 0.0, 2.0]])   # outside the image
    seen = anchor_visibility(pts, np.eye(4), K, depth)
    assert seen.tolist() == [True, False, True, False, False]
    with pytest.raises(ConfigError, match="depth_tolerance_m"):
        anchor_visibility(pts, np.eye(4), K, depth, depth_tolerance_m=0.0)


def test_visible_windows_keep_only_the_seen_points_at_every_step():
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(3, 4, 20, 3)).astype(np.float32)
    vis = np.zeros((3, 20), bool)
    vis[0, [1, 4, 7]] = True  # fewer seen than kept: repeated
    vis[1, :15] = True
    out = subsample_points(pts, 10, rng, visible=vis)
    for b in (0, 1):
        kept = [int(np.flatnonzero((pts[b, 0] == p).all(1))[0]) for p in out[b, 0]]
        assert set(kept) <= set(np.flatnonzero(vis[b]))
        for step in range(4):  # the same points at every step
            assert np.array_equal(out[b, step], pts[b, step][kept])
    assert set([int(np.flatnonzero((pts[0, 0] == p).all(1))[0]) for p in out[0, 0]]) == {1, 4, 7}


def test_motion_noise_reaches_the_latent_action_model_only_in_training():
    from dataclasses import replace

    from genie4d_core.worldmodel.model import WorldModel
    from genie4d_core.worldmodel.train import preset_config, window_losses

    torch.manual_seed(0)
    cfg = preset_config("tiny")
    model = WorldModel(replace(cfg.model, lam_motion=True))
    seen = []
    lam_forward = model.lam.forward

    def spy(zt, zn, motion=None):
        seen.append(motion.clone())
        return lam_forward(zt, zn, motion)

    model.lam.forward = spy
    pts = torch.randn(4, cfg.window, 16, 3)
    for noise, train_mode in ((0.0, True), (0.05, True), (0.05, False)):
        model.train(train_mode)
        window_losses(model, pts, replace(cfg, motion_noise_m=noise), torch.Generator().manual_seed(1))
    clean, noisy, evaluated = seen
    assert not torch.allclose(clean, noisy) and torch.allclose(clean, evaluated)
    assert 0.02 < (noisy - clean)[:, :3].std().item() < 0.08  # σ 5 cm on the step
