"""World-model networks, data and training: shapes, true actions, a few steps reduce the loss, checkpoints."""
import numpy as np
import pytest
import torch

from genie4d_core.errors import ConfigError
from genie4d_core.synth.scene import ACTION_NAMES
from genie4d_core.worldmodel.data import (
    DataConfig,
    WindowSampler,
    canonical_yaw,
    object_trajectories,
    rotate_yaw,
    subsample_points,
)
from genie4d_core.worldmodel.model import WorldModel
from genie4d_core.worldmodel.train import load_checkpoint, preset_config, save_checkpoint, train, window_losses

torch.set_num_threads(1)


def test_object_trajectories_follow_true_actions():
    cfg = DataConfig(seeds=(0,), duration_s=12.0, n_points=32)
    trajs = object_trajectories(0, cfg)
    assert [o.kind for o in trajs] == ["cyclist", "walker", "walker", "walker"]  # tum-dynamic: 1 + 3
    for o in trajs:
        assert o.points_m.shape == (61, 32, 3) and o.action.shape == (60,)
        step = np.linalg.norm(np.diff(o.points_m.mean(axis=1), axis=0)[:, :2], axis=1)
        stop = (o.action == ACTION_NAMES.index("stop")) & o.pure
        fwd = (o.action == ACTION_NAMES.index("forward")) & o.pure
        if stop.any():
            assert step[stop].max() < 0.02
        if fwd.any():
            assert step[fwd].min() > 0.2  # >= 1.3 m/s * 0.2 s
    with pytest.raises(ConfigError):
        object_trajectories(0, DataConfig(step_s=0.0))


def test_window_sampler_layout_and_augmentation():
    trajs = object_trajectories(1, DataConfig(seeds=(1,), duration_s=6.0, n_points=32))
    s = WindowSampler(trajs, 6, seed=0)
    b = s.sample(5)
    assert b["points"].shape == (5, 6, 32, 3) and b["action"].shape == (5, 5)
    assert np.allclose(b["points"][:, 1].mean(axis=1), 0.0, atol=1e-5)  # anchored at the current step
    rng = np.random.default_rng(0)
    sub = subsample_points(b["points"], 20, rng, partial_prob=1.0)
    assert sub.shape == (5, 6, 20, 3)
    # the same points are kept at every step: the kept set moves rigidly with the object between steps
    full_step = b["points"][:, 2] - b["points"][:, 1]
    kept_step = sub[:, 2] - sub[:, 1]
    assert all(any(np.allclose(kept_step[w, 0], full_step[w, i], atol=1e-6) for i in range(32)) for w in range(5))
    with pytest.raises(ConfigError):
        WindowSampler(trajs, 2)


def test_canonical_yaw_recovers_the_rotation_of_an_asymmetric_shape():
    rng = np.random.default_rng(0)
    body = np.concatenate([rng.uniform([-0.5, -0.06, 0.4], [0.5, 0.06, 0.75], (60, 3)),  # long frame
                           rng.uniform([-0.4, -0.2, 0.8], [0.05, 0.2, 1.5], (30, 3))])  # rider at the rear
    base = canonical_yaw(body)
    for yaw in (0.3, 2.0, -2.5):
        rotated = rotate_yaw(body, np.array(yaw))
        got = canonical_yaw(rotated)
        assert abs(np.angle(np.exp(1j * (got - base - yaw)))) < 1e-6
        back = rotate_yaw(rotated, np.array(-yaw))
        assert np.allclose(back, body, atol=1e-6)
    trajs = object_trajectories(2, DataConfig(seeds=(2,), duration_s=3.0, n_points=32))
    b = WindowSampler(trajs, 4, seed=0, canonical=True).sample(6)
    assert np.allclose(canonical_yaw(b["points"][:, 1]), 0.0, atol=1e-5)  # current step in its own frame
    cyc = b["class_id"] == 7
    if cyc.any():  # the cyclist's frame is its heading (front/back told apart by the rider)
        d = np.angle(np.exp(1j * (b["yaw_rad"][cyc] - b["heading_rad"][cyc, 1])))
        assert np.all(np.abs(d) < 0.1)


def test_model_shapes_and_rollout():
    cfg = preset_config("tiny")
    m = WorldModel(cfg.model)
    z = m.encoder(torch.randn(3, 5, 17, 3))
    T, d = cfg.model.n_tokens, cfg.model.token_dim
    assert z.shape == (3, 5, T, d)
    out = m.lam(z[:, 0], z[:, 1])
    assert out.index.shape == (3,)
    pred = m.rollout(z[:, :2], torch.tensor([[0, 1, 7]] * 3))
    assert pred.shape == (3, 3, T, d)
    pts, cen = m.decoder(z[:, 0])
    assert pts.shape == (3, cfg.model.decoder_points, 3) and cen.shape == (3, 3)
    with pytest.raises(ConfigError, match=r"outside|out of range"):
        m.rollout(z[:, :2], torch.tensor([[8]] * 3))


def test_a_few_training_steps_reduce_the_loss():
    torch.manual_seed(0)
    cfg = preset_config("tiny", beta_sigreg=1.0)
    trajs = object_trajectories(0, cfg.data)
    b = WindowSampler(trajs, cfg.window, seed=0, canonical=True).sample(12)
    pts = torch.from_numpy(b["points"])
    m = WorldModel(cfg.model)
    opt = torch.optim.Adam(m.parameters(), lr=3e-3)
    gen = lambda: torch.Generator().manual_seed(0)  # noqa: E731 - same projections before and after
    with torch.no_grad():
        before = window_losses(m, pts, cfg, gen())
    for _ in range(25):
        loss = window_losses(m, pts, cfg, gen())
        opt.zero_grad()
        loss["total"].backward()
        opt.step()
    with torch.no_grad():
        after = window_losses(m, pts, cfg, gen())
    assert float(after["total"]) < 0.7 * float(before["total"])
    assert float(after["dec"]) < float(before["dec"])


def test_train_writes_checkpoint_that_loads(tmp_path):
    cfg = preset_config("tiny", steps=6, log_every=3)
    res = train(cfg, tmp_path / "run", progress=False)
    assert res.checkpoint.is_file() and (tmp_path / "run" / "metrics.csv").is_file()
    assert len(res.rows) == 2 and all(np.isfinite(r["total"]) for r in res.rows)
    model, cfg2, info = load_checkpoint(res.checkpoint)
    assert cfg2 == cfg and info["steps_done"] == 6
    save_checkpoint(tmp_path / "again.pt", model, cfg2, info)
    assert load_checkpoint(tmp_path / "again.pt")[1] == cfg


def test_config_and_checkpoint_errors(tmp_path):
    with pytest.raises(ConfigError, match="< 1000"):
        preset_config("tiny", data=DataConfig(seeds=(1000,)))
    with pytest.raises(ConfigError, match="unknown"):
        preset_config("huge")
    with pytest.raises(ConfigError, match="unknown TrainConfig"):
        preset_config("tiny", nope=1)
    with pytest.raises(ConfigError, match="does not exist"):
        load_checkpoint(tmp_path / "missing.pt")
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(ConfigError, match="not a readable"):
        load_checkpoint(bad)
    torch.save({"format": "other"}, tmp_path / "other.pt")
    with pytest.raises(ConfigError, match="not a genie4d"):
        load_checkpoint(tmp_path / "other.pt")


def test_pair_motion_is_the_centroid_shift_and_axis_yaw_change():
    from genie4d_core.worldmodel.model import pair_motion

    rng = np.random.default_rng(0)
    p = rng.normal(size=(40, 3)) * np.array([1.0, 0.3, 0.5])  # elongated along x
    for yaw, expect in ((0.3, 0.3), (-0.5, -0.5), (3.0, 3.0 - np.pi)):  # an axis has no sign: 3 rad = 3 - π
        shift = np.array([0.2, -0.1, 0.05])
        q = rotate_yaw(p[None], np.array([yaw]))[0] + shift
        q = q[rng.permutation(len(q))][:30]  # no correspondences needed (a subset, shuffled)
        m = pair_motion(torch.tensor(p[None], dtype=torch.float32), torch.tensor(q[None], dtype=torch.float32))[0]
        assert m.shape == (4,)
        assert abs(float(m[3]) - expect) < 0.15, (yaw, float(m[3]))
    exact = rotate_yaw(p[None], np.array([0.4]))[0] + np.array([0.3, 0.0, 0.0])
    m = pair_motion(torch.tensor(p[None]), torch.tensor(exact[None]))[0].numpy()
    assert np.allclose(m[:3], exact.mean(0) - p.mean(0), atol=1e-9) and abs(m[3] - 0.4) < 1e-6


def test_latent_action_model_with_motion_needs_it():
    from dataclasses import replace

    cfg = preset_config("tiny")
    m = WorldModel(replace(cfg.model, lam_motion=True))
    z = m.encoder(torch.randn(3, 2, 17, 3))
    with pytest.raises(ValueError, match="observed motion"):
        m.lam(z[:, 0], z[:, 1])
    assert m.lam(z[:, 0], z[:, 1], torch.zeros(3, 4)).index.shape == (3,)


def test_motion_aligned_yaw_turns_the_frame_to_the_direction_of_travel():
    from genie4d_core.worldmodel.data import motion_aligned_yaw

    yaw = np.array([0.0, 0.0, 0.0, np.pi / 2])
    step = np.array([[-0.1, 0.0], [0.1, 0.0], [-0.01, 0.0], [0.0, -0.1]])
    assert np.allclose(motion_aligned_yaw(yaw, step), [np.pi, 0.0, 0.0, -np.pi / 2])
    # in the sampler: every pedestrian window that moved along its axis did so towards +x of its frame
    from genie4d_core.synth.scene import CLASS_IDS

    ped = CLASS_IDS["pedestrian"]
    trajs = object_trajectories(2, DataConfig(seeds=(2,), duration_s=20.0, n_points=32))
    b = WindowSampler(trajs, 4, seed=0, canonical=True, minor_axis_classes=(ped,),
                      motion_aligned_classes=(ped,)).sample(200)
    step_x = -b["points"][:, 0].mean(axis=1)[:, 0]  # step t−1 -> t in the window frame
    is_ped = b["class_id"] == ped
    assert is_ped.any() and (step_x[is_ped] >= -0.02 - 1e-6).all()
    assert (step_x[is_ped] > 0.1).any()
