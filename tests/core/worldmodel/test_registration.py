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


def test_register_yaw_with_half_the_object_missing_from_the_previous_view():
    """The segmentation lost the lower half at the previous step: only the kept share that can have a partner is
    fitted, from the no-motion start (the centroid shift is off by the missing half)."""
    rng = np.random.default_rng(3)
    body = _box(rng, 1200)
    true = YawMotion(-0.08, np.array([0.2, 0.1, 0.0]), 0.0)
    old = body[body[:, 2] > 0.9]
    new = true.apply(body)
    m = register_yaw(new, old)  # new -> old
    back = m.apply(new)
    assert np.linalg.norm(back - true.inverse_apply(new), axis=1).mean() < 0.03
    assert m.yaw_rad == pytest.approx(0.08, abs=0.02)
    assert np.linalg.norm(old.mean(0) - new.mean(0) - true.inverse_apply(new).mean(0) + new.mean(0)) > 0.3


def test_register_yaw_keeps_the_start_with_the_closest_fit():
    rng = np.random.default_rng(4)
    body = _box(rng, 400)
    true = YawMotion(0.1, np.array([0.3, 0.0, 0.05]), 0.0)
    dst = true.apply(body)
    plain = register_yaw(body, dst)
    far = YawMotion(1.2, np.array([5.0, -4.0, 0.0]), 0.0)  # a start far off: its fit is not the closest one
    with_far = register_yaw(body, dst, initial=(far,))
    assert with_far.yaw_rad == pytest.approx(plain.yaw_rad, abs=1e-6) and np.allclose(with_far.t_m, plain.t_m)
    exact = register_yaw(body, dst, initial=(true,))
    assert exact.rms_m <= plain.rms_m + 1e-12 and exact.rms_m < 1e-6
    assert np.linalg.norm(exact.t_m - true.t_m) < 1e-6


def test_registered_heading_turns_with_the_object_and_takes_fast_steps_as_forward():
    from genie4d_core.worldmodel.rollout import registered_heading

    back = YawMotion(0.1, np.zeros(3), 0.0)  # the newest points turned back by +0.1: the object turned by -0.1
    assert registered_heading(0.3, back, np.array([0.05, 0.0, 0.0]), 0.2) == pytest.approx(0.2)
    assert registered_heading(0.3, back, np.array([0.0, -0.5, 0.0]), 0.2) == pytest.approx(-np.pi / 2)
    assert registered_heading(0.3, back, np.array([0.0, -0.5, 0.0]), None) == pytest.approx(0.2)
    assert registered_heading(3.1, YawMotion(-0.1, np.zeros(3), 0.0), np.zeros(3), None) == \
        pytest.approx(3.2 - 2 * np.pi)


def test_runner_one_step_check_from_the_third_observation():
    import torch

    from genie4d_core.worldmodel.model import WorldModel
    from genie4d_core.worldmodel.observation import OBS_DTYPE
    from genie4d_core.worldmodel.rollout import WorldModelRunner
    from genie4d_core.worldmodel.train import preset_config

    torch.manual_seed(0)
    cfg = preset_config("tiny")
    model = WorldModel(cfg.model)
    body = _box(np.random.default_rng(5), 32) + np.array([2.0, 3.0, 0.0])

    def obs(points: np.ndarray) -> np.ndarray:
        o = np.zeros(len(points), OBS_DTYPE)
        o["x"], o["y"], o["z"] = points.T
        o["label"] = 8
        return o

    for step_m in (0.0, 0.15):
        checks = {}
        for registered in (True, False):
            run = WorldModelRunner(model, 0.2, 32, register_motion=registered)
            got = [run.observe(obs(body + np.array([k * step_m, 0.0, 0.0])), 0.2 * k) for k in range(4)]
            assert got[0] == [] and got[1][0].one_step is None
            checks[registered] = [g[0].one_step for g in got[2:]]
            assert all(c is not None for c in checks[registered])
        for a, b in zip(checks[True], checks[False], strict=True):  # exact rigid steps: registration changes nothing
            assert a.latent_error == pytest.approx(b.latent_error, rel=1e-3, abs=1e-6)
            assert a.copy_last_error == pytest.approx(b.copy_last_error, rel=1e-3, abs=1e-6)
        c = checks[True][-1]
        if step_m == 0.0:
            assert c.copy_last_error < 1e-9 and c.hold_still_error_m < 1e-3  # float32 distances
        else:
            assert c.copy_last_error >= 0.0 and 0.02 < c.hold_still_error_m <= step_m + 1e-6
            assert c.latent_error >= 0.0 and c.decoded_error_m > 0.0
