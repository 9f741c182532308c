"""Registration of an object's points between two observations (known answers) and the runner's registered
history: an object seen from a changing side moves by its own motion, not by the change of view."""
from __future__ import annotations

import numpy as np
import pytest

from genie4d_core.errors import ConfigError
from genie4d_core.worldmodel.data import rotate_yaw
from genie4d_core.worldmodel.registration import YawMotion, register_yaw


def _box(rng: np.random.Generator, n: int = 600) -> np.ndarray:
    """Points on the sides and top of a 0.6 x 1.8 x 1.7 m box (a cyclist-like shape, not symmetric in yaw)."""
    p = rng.uniform([-0.3, -0.9, 0.0], [0.3, 0.9, 1.7], (n, 3))
    face = rng.integers(0, 5, n)
    p[face == 0, 0], p[face == 1, 0], p[face == 2, 1], p[face == 3, 1] = -0.3, 0.3, -0.9, 0.9
    p[face == 4, 2] = 1.7
    return p


def test_register_yaw_recovers_a_known_motion_from_a_different_partial_view():
    rng = np.random.default_rng(0)
    body = _box(rng)
    true = YawMotion(0.12, np.array([0.25, -0.1, 0.0]), 0.0)
    seen_a = body[body[:, 0] + 0.3 * body[:, 1] < 0.1]  # one side seen before the step...
    moved = true.apply(body)
    sel_b = body[:, 0] + 0.2 * body[:, 1] < 0.15  # ...another side after it, with 1 cm noise
    seen_b = moved[sel_b] + rng.normal(0, 0.01, (int(sel_b.sum()), 3))
    m = register_yaw(seen_a, seen_b)
    assert m.yaw_rad == pytest.approx(0.12, abs=0.02)
    assert np.linalg.norm(m.t_m - true.t_m) < 0.03
    # the inverse takes the newer points back onto the older ones' surface
    back = register_yaw(seen_b, seen_a).apply(seen_b)
    assert np.linalg.norm(back.mean(0) - true.inverse_apply(seen_b).mean(0)) < 0.03
    # the centroids alone are off by the change of view
    raw = np.linalg.norm((seen_b.mean(0) - seen_a.mean(0)) - true.t_m)
    assert raw > 0.05


def test_register_yaw_refuses_bad_input():
    with pytest.raises(ConfigError, match="point sets"):
        register_yaw(np.zeros((2, 3)), np.zeros((5, 3)))
    with pytest.raises(ConfigError, match="keep_fraction"):
        register_yaw(np.ones((5, 3)), np.ones((5, 3)), keep_fraction=0.0)


def test_register_yaw_keeps_the_centroid_shift_when_the_fit_turns_too_far():
    rng = np.random.default_rng(1)
    p = _box(rng, 300)
    q = rotate_yaw(p, 0.4) + np.array([0.1, 0.0, 0.0])
    assert register_yaw(p, q).yaw_rad == pytest.approx(0.4, abs=0.02)
    m = register_yaw(p, q, max_yaw_rad=0.2)  # more than one step may turn: taken for a bad fit
    assert m.yaw_rad == 0.0 and np.allclose(m.t_m, q.mean(0) - p.mean(0))


def test_runner_history_holds_the_newest_points_moved_back():
    import torch

    from genie4d_core.worldmodel.model import WorldModel
    from genie4d_core.worldmodel.observation import OBS_DTYPE
    from genie4d_core.worldmodel.rollout import WorldModelRunner
    from genie4d_core.worldmodel.train import preset_config

    torch.manual_seed(0)
    cfg = preset_config("tiny")
    rng = np.random.default_rng(2)
    body = _box(rng) + np.array([2.0, 3.0, 0.0])
    step = np.array([0.3, 0.0, 0.0])

    def obs(points: np.ndarray) -> np.ndarray:
        o = np.zeros(len(points), OBS_DTYPE)
        o["x"], o["y"], o["z"] = points.T
        o["label"] = 8
        return o

    local = body - np.array([2.0, 3.0, 0.0])
    views = [body[local[:, 0] + 0.3 * local[:, 1] < 0.1], (body + step)[local[:, 0] + 0.2 * local[:, 1] < 0.15]]
    for registered in (True, False):
        run = WorldModelRunner(WorldModel(cfg.model), 0.2, 32, register_motion=registered)
        run.observe(obs(views[0]), 0.0)
        assert len(run.observe(obs(views[1]), 0.2)) == 1
        (obj,) = run.objects.values()
        seen_step = obj.history[1].mean(0) - obj.history[0].mean(0)
        err = np.linalg.norm(seen_step - step)
        if registered:
            assert len(obj.history[0]) == len(obj.history[1]) and err < 0.03, err
        else:
            assert err > 0.05, err  # the raw sets' centroids move with the view
