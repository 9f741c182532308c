"""World-model networks, data and training: shapes, true actions, a few steps reduce the loss, checkpoints."""
import math

import numpy as np
import pytest
import torch

from genie4d_core.errors import ConfigError
from genie4d_core.synth.scene import ACTION_NAMES, CLASS_IDS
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


def _tiny_with_default_options(**over):
    """The tiny nets with the default config's object frame and latent-action options (the shipped path)."""
    from dataclasses import fields, replace

    tiny, default = preset_config("tiny", **over), preset_config("default")
    sizes = {"token_dim", "n_shape_tokens", "point_hidden", "mlp_hidden", "cond_dim", "action_dim", "width",
             "heads", "depth", "decoder_points"}
    opts = {f.name: getattr(default.model, f.name) for f in fields(default.model) if f.name not in sizes}
    return replace(tiny, model=replace(tiny.model, **opts), motion_from_full=default.motion_from_full)


def test_default_config_uses_tracked_frames_and_motion_codes():
    cfg = preset_config("default")
    assert cfg.model.heading_tracking and cfg.model.lam_motion and cfg.model.action_motion_head
    assert cfg.model.lam_latents == "current" and cfg.motion_from_full
    assert cfg.model.motion_saturate and not cfg.model.motion_sqrt
    assert set(cfg.model.front_from_speed_classes) == {CLASS_IDS["pedestrian"], CLASS_IDS["cyclist"]}
    # half the windows show the object as the semantic-4D runner perceived it
    assert cfg.data.perceived and cfg.augment.perceived_prob == 0.5


@pytest.mark.parametrize("options", ["tiny", "default"])
def test_train_writes_checkpoint_that_loads(tmp_path, options):
    cfg = preset_config("tiny", steps=6, log_every=3) if options == "tiny" else \
        _tiny_with_default_options(steps=6, log_every=3)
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


def test_latent_action_model_inputs_and_their_validation():
    from dataclasses import replace

    cfg = preset_config("tiny")
    z = WorldModel(cfg.model).encoder(torch.randn(3, 2, 17, 3))
    motion = torch.randn(3, 4)
    # "current": z_{t+1} does not reach the code (only z_t and the observed motion do)
    m = WorldModel(replace(cfg.model, lam_motion=True, lam_latents="current"))
    e1 = m.lam.encode(z[:, 0], z[:, 1], motion)
    e2 = m.lam.encode(z[:, 0], torch.randn_like(z[:, 1]), motion)
    assert torch.allclose(e1, e2) and not torch.allclose(e1, m.lam.encode(z[:, 0], z[:, 1], motion + 1.0))
    m = WorldModel(replace(cfg.model, lam_motion=True, lam_latents="none"))
    assert torch.allclose(m.lam.encode(z[:, 0], z[:, 1], motion), m.lam.encode(-z[:, 0], z[:, 0], motion))
    with pytest.raises(ValueError, match="needs lam_motion"):
        WorldModel(replace(cfg.model, lam_latents="none"))
    with pytest.raises(ValueError, match="expected pair, current or none"):
        WorldModel(replace(cfg.model, lam_latents="both"))
    with pytest.raises(ValueError, match="must be > 0"):
        WorldModel(replace(cfg.model, front_step_m=-0.2))


def test_motion_features_scale_or_compress_the_motion():
    from dataclasses import replace

    from genie4d_core.worldmodel.model import ModelConfig, motion_features

    m = torch.tensor([[0.25, -1.0, 0.0, 0.0625]])
    assert torch.allclose(motion_features(m, ModelConfig()), torch.tensor([[1.0, -4.0, 0.0, 0.25]]))
    assert torch.allclose(motion_features(m, replace(ModelConfig(), motion_sqrt=True)),
                          torch.tensor([[1.0, -2.0, 0.0, 0.25]]))  # the yaw change stays linear


def test_saturated_motion_features_keep_the_direction_and_drop_the_pace():
    from dataclasses import replace

    from genie4d_core.worldmodel.model import ModelConfig, WorldModel, motion_features

    cfg = replace(ModelConfig(), motion_saturate=True)  # s = 0.06 m, 0.1 rad
    f = motion_features(torch.tensor([[0.06, 0.0, -0.06, -0.1]]), cfg)
    t1 = math.tanh(1.0)
    assert torch.allclose(f, torch.tensor([[t1, 0.0, t1, -t1]]))  # vertical part unsigned (a hop at any phase)
    # a cyclist's 0.7 m forward step and a walker's 0.26 m one: nearly the same feature; standing still: 0
    cyc, walk, stand = motion_features(torch.tensor([[0.7, 0.0, 0.0, 0.0], [0.26, 0.0, 0.0, 0.0],
                                                     [0.0, 0.0, 0.0, 0.0]]), cfg)
    assert (cyc - walk).abs().max() < 0.03 and (walk - stand).abs().max() > 0.95
    assert f.abs().max() < 1.0
    with pytest.raises(ValueError, match="choose one"):
        WorldModel(replace(cfg, motion_sqrt=True))
    for bad in ({"saturate_step_m": 0.0}, {"saturate_yaw_rad": -0.1}):
        with pytest.raises(ValueError, match="must be > 0"):
            WorldModel(replace(cfg, **bad))


def test_action_motion_head_is_trained_to_decode_the_pair_motion():
    from dataclasses import replace

    from genie4d_core.worldmodel.data import build_dataset

    torch.manual_seed(0)
    base = preset_config("tiny", lambda_motion=5.0)
    with pytest.raises(ValueError, match="no action motion head"):
        WorldModel(base.model).lam.decode_motion(torch.zeros(2, 4), torch.zeros(2, 2, 8))
    cfg = replace(base, model=replace(base.model, lam_motion=True, lam_latents="current", action_motion_head=True))
    model = WorldModel(cfg.model)
    sampler = WindowSampler(build_dataset(cfg.data), cfg.window, seed=0, **cfg.model.frame_kwargs())
    b = torch.from_numpy(sampler.sample(16)["points"])
    first = window_losses(model, b, cfg)
    assert {"motion", "pred", "total"} <= set(first) and first["motion"] > 0
    opt = torch.optim.Adam(model.parameters(), 3e-3)
    for _ in range(40):
        opt.zero_grad()
        window_losses(model, b, cfg)["total"].backward()
        opt.step()
    assert window_losses(model, b, cfg)["motion"] < 0.5 * first["motion"]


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


def _box_walker(yaw_rad: float, centre_xy=(0.0, 0.0)) -> np.ndarray:
    """A pedestrian-like box (0.24 m long along its heading, 0.44 m wide), 64 surface-ish points."""
    rng = np.random.default_rng(3)
    p = rng.uniform([-0.12, -0.22, 0.0], [0.12, 0.22, 1.7], (64, 3))
    return rotate_yaw(p, np.float64(yaw_rad)) + np.array([*centre_xy, 0.0])


def test_heading_step_keeps_the_sign_through_a_turn_and_takes_a_fast_step_as_forward():
    from genie4d_core.worldmodel.data import heading_step

    # an in-place turn of 0.24 rad per step through two full turns: the tracked heading never jumps by a half
    # turn, although the symmetric shape's per-step canonical yaw does
    yaw, prev = None, None
    for k in range(52):
        yaw = heading_step(yaw, _box_walker(0.24 * k), None if k == 0 else np.zeros(3), minor=True,
                           front_step_m=0.2)
        if prev is not None:
            assert abs(np.angle(np.exp(1j * (yaw - prev)))) < 0.3
        prev = yaw
    # a slow step backwards along the axis keeps the heading, a fast one (> 0.2 m) flips it to the travel direction
    y0 = heading_step(None, _box_walker(0.0), None, minor=True, front_step_m=0.2)
    back = -np.array([np.cos(y0), np.sin(y0), 0.0])
    assert abs(heading_step(y0, _box_walker(0.0), 0.14 * back, minor=True, front_step_m=0.2) - y0) < 1e-6
    flipped = heading_step(y0, _box_walker(0.0), 0.26 * back, minor=True, front_step_m=0.2)
    assert abs(np.angle(np.exp(1j * (flipped - y0 - np.pi)))) < 1e-6
    # without front_step_m (shapes whose front can be read) the step never flips it
    assert abs(heading_step(y0, _box_walker(0.0), 0.26 * back, minor=True) - y0) < 1e-6


def test_fast_step_rule_mends_a_cyclist_whose_shape_sign_is_wrong():
    from genie4d_core.worldmodel.data import track_heading

    # an elongated set whose third moment points backwards (its heavy end in front, so the skew is negative
    # along the travel direction +x): the shape alone gives yaw π and continuity keeps it
    rng = np.random.default_rng(0)
    x = np.concatenate([rng.uniform(-1.0, 1.0, 40), rng.uniform(0.6, 1.0, 24)])
    body = np.stack([x, rng.uniform(-0.15, 0.15, len(x)), rng.uniform(0.0, 1.5, len(x))], axis=1)
    pts = np.stack([body + np.array([0.6 * k, 0.0, 0.0]) for k in range(10)])  # 0.6 m per step forward (3 m/s)
    err = lambda yaw: np.abs(np.angle(np.exp(1j * yaw)))  # noqa: E731  (true heading 0)
    assert (err(track_heading(pts, minor=False)) > 3.0).all()
    fixed = track_heading(pts, minor=False, front_step_m=0.2)
    assert err(fixed[0]) > 3.0 and (err(fixed[1:]) < 0.05).all()  # mended at the first step (axis of a random set)
    # riding backwards slowly (0.16 m per step) does not flip a right heading
    slow_back = np.stack([body[::-1] * [-1, 1, 1] - np.array([0.16 * k, 0.0, 0.0]) for k in range(10)])
    assert (err(track_heading(slow_back, minor=False, front_step_m=0.2)) < 0.05).all()


def test_tracked_heading_follows_the_true_heading_of_synthetic_walkers():
    from genie4d_core.synth.scene import CLASS_IDS
    from genie4d_core.worldmodel.data import track_heading

    trajs = object_trajectories(5, DataConfig(seeds=(5,), duration_s=40.0, n_points=48))
    for o in trajs:
        walker = o.kind == "walker"
        tracked = track_heading(o.points_m.astype(np.float64), minor=walker, front_step_m=0.2 if walker else None)
        err = np.abs(np.angle(np.exp(1j * (tracked - o.heading_rad))))
        per_step = np.abs(np.angle(np.exp(1j * (canonical_yaw(o.points_m, walker) - o.heading_rad))))
        # the per-step canonical frame of a walker is half the time turned by π; the tracked one mostly is not
        assert (err < np.pi / 4).mean() > 0.75, (o.kind, (err < np.pi / 4).mean())
        if walker:
            assert (err < np.pi / 4).mean() > (per_step < np.pi / 4).mean()
    # the sampler rotates windows by the tracked heading
    ped = CLASS_IDS["pedestrian"]
    s = WindowSampler(trajs, 4, seed=0, canonical=True, minor_axis_classes=(ped,), heading_tracking=True,
                      front_from_speed_classes=(ped,))
    b = s.windows([(1, 10)])
    assert b["yaw_rad"][0] == pytest.approx(s.tracked_yaw[1][11])
