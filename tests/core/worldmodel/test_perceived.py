"""Perceived object views for world-model training: what the semantic-4D runner shows of each true object, in the
object's body frame, cached; and training windows that carry such a view along the object's true motion."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from genie4d_core.errors import ConfigError
from genie4d_core.worldmodel import perceived as pv
from genie4d_core.worldmodel.data import AugmentConfig, DataConfig, WindowSampler, object_trajectories, rotate_yaw


def test_perceived_views_are_body_frame_clusters_of_the_true_objects_and_cached(tmp_path, monkeypatch):
    monkeypatch.setattr(pv, "CACHE_DIR", tmp_path)
    cfg = DataConfig(seeds=(1000,), duration_s=1.2, perceived=True)
    trajs = pv.with_perceived_views(object_trajectories(1000, cfg), cfg)
    assert len(list(tmp_path.glob("*.npz"))) == 1
    inside = []
    for o in trajs:
        assert o.perceived is not None and len(o.perceived) == len(o.t_s)
        for k, v in enumerate(o.perceived):
            if v is None:
                continue
            # given to the nearest true object (< match_m), in its body frame
            assert v.dtype == np.float32 and np.linalg.norm(v.mean(axis=0)) < pv.PerceiveConfig().match_m
            world = rotate_yaw(v.astype(np.float64), o.heading_rad[k]) + o.points_m[k].mean(axis=0)
            lo, hi = o.points_m[k].min(axis=0), o.points_m[k].max(axis=0)
            inside.append(np.all((world > lo - 0.3) & (world < hi + 0.3), axis=1).mean())
    # back in the world most views lie within their object's true extent (some spill where the labels do)
    assert len(inside) >= 5 and np.median(inside) > 0.9
    again = pv.with_perceived_views(object_trajectories(1000, cfg), cfg)  # from the cache: the same views
    for a, b in zip(trajs, again, strict=True):
        assert all((x is None and y is None) or np.array_equal(x, y) for x, y in zip(a.perceived, b.perceived,
                                                                                   strict=True))
    with pytest.raises(ConfigError, match="centroids"):
        pv.perceived_views(1000, 1.2, 0.2, np.zeros((2, 7)), np.zeros((2, 7)))


def test_perceived_window_carries_the_view_along_the_true_motion():
    base = object_trajectories(3, DataConfig(seeds=(3,), duration_s=2.0, n_points=16))[0]
    rng = np.random.default_rng(0)
    view = rng.uniform(-0.3, 0.3, (40, 3)).astype(np.float32)
    o = replace(base, perceived=tuple(view if k == 2 else None for k in range(len(base.t_s))))
    aug = AugmentConfig(min_points=16, noise_m=0.0, perceived_prob=1.0, min_perceived=8)
    sampler = WindowSampler([o], 4, augment=aug)
    b = sampler.windows([(0, 1)])  # current step s + 1 = 2: the step with the view
    world = b["points"][0] + b["anchor_m"][0]  # no canonical frame: points are relative to the anchor only
    for j in range(4):
        body = rotate_yaw(world[j] - o.points_m[1 + j].mean(axis=0), -o.heading_rad[1 + j])
        d = np.linalg.norm(body[:, None] - view[None], axis=2).min(axis=1)
        assert d.max() < 1e-4  # every point is one of the view's, placed by the true pose of that step
    other = sampler.windows([(0, 0)])  # current step 1 has no view: true surface points as before
    for j in range(4):
        d = np.linalg.norm((other["points"][0, j] + other["anchor_m"][0])[:, None] - o.points_m[j][None], axis=2)
        assert d.min(axis=1).max() < 1e-4
