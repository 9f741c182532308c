"""Rollout API (WorldModelRunner) and the evaluation metrics / JSON / CLI of the world model."""
import argparse
import json

import numpy as np
import pytest
import torch

from genie4d_core.errors import ConfigError, Genie4DError
from genie4d_core.worldmodel.data import DataConfig, object_trajectories
from genie4d_core.worldmodel.evaluate import (
    DEFAULT_CHECKPOINT,
    JSON_KEYS,
    evaluate_model,
    purity_nmi,
)
from genie4d_core.worldmodel.model import WorldModel
from genie4d_core.worldmodel.rollout import ROLLOUT_DTYPE, WorldModelRunner
from genie4d_core.worldmodel.train import load_checkpoint, preset_config, save_checkpoint

torch.set_num_threads(1)


def _cloud(trajs, k: int, with_ids: bool) -> np.ndarray:
    fields = [("x", np.float32), ("y", np.float32), ("z", np.float32), ("label", np.uint32)]
    if with_ids:
        fields.append(("track_id", np.uint32))
    parts = []
    for o in trajs:
        a = np.zeros(o.points_m.shape[1], fields)
        a["x"], a["y"], a["z"] = o.points_m[k].T
        a["label"] = o.class_id
        if with_ids:
            a["track_id"] = o.instance_id
        parts.append(a)
    static = np.zeros(50, fields)
    static["x"] = np.linspace(-20, 20, 50)
    static["label"] = 4  # building: ignored
    return np.concatenate([*parts, static])


@pytest.fixture(scope="module")
def runner():
    torch.manual_seed(0)
    cfg = preset_config("tiny")
    return WorldModelRunner(WorldModel(cfg.model), cfg.data.step_s, cfg.data.n_points)


@pytest.fixture(scope="module")
def trajs():
    return object_trajectories(3, DataConfig(seeds=(3,), duration_s=4.0, n_points=32))


def test_runner_observe_and_rollout(runner, trajs):
    assert runner.codebook_size == 8 and runner.step_s == 0.2
    with pytest.raises(Genie4DError, match="no state yet"):
        runner.rollout(0, 3)
    assert runner.observe(_cloud(trajs, 0, True), 0.0) == []
    acts = runner.observe(_cloud(trajs, 1, True), 0.2)
    assert sorted(a.object_id for a in acts) == [o.instance_id for o in trajs]
    for a in acts:
        assert 0 <= a.action < 8 and a.probabilities.shape == (8,)
        assert abs(a.probabilities.sum() - 1.0) < 1e-9 and int(np.argmax(a.probabilities)) == a.action
    out = runner.rollout(3, 4)
    assert len(out) == 4
    for k, s in enumerate(out):
        assert s.dtype == ROLLOUT_DTYPE
        assert len(s) == len(trajs) * 16  # tiny decoder: 16 points per object
        assert np.allclose(s["t"], 0.2 * (k + 1))
        assert set(np.unique(s["label"])) == {o.class_id for o in trajs}
    one = runner.rollout(0, 2, object_id=trajs[0].instance_id)
    assert len(one) == 2


def test_runner_tracks_the_heading_of_each_object_with_a_tracking_model():
    from dataclasses import replace

    from genie4d_core.synth.scene import CLASS_IDS
    from genie4d_core.worldmodel.data import track_heading

    torch.manual_seed(0)
    cfg = preset_config("tiny")
    ped = CLASS_IDS["pedestrian"]
    # the default config's options on the tiny nets
    model = WorldModel(replace(cfg.model, heading_tracking=True, front_from_speed_classes=(ped,), lam_motion=True,
                               lam_latents="current", action_motion_head=True, motion_sqrt=True,
                               motion_head_sees_state=False))
    # the same points at every step (as in training): no registration, so the runner sees the training data's steps
    run = WorldModelRunner(model, cfg.data.step_s, cfg.data.n_points, register_motion=False)
    trajs = object_trajectories(4, DataConfig(seeds=(4,), duration_s=6.0, n_points=32))
    for k in range(12):
        run.observe(_cloud(trajs, k, True), 0.2 * k)
    for o in trajs:
        # the runner's per-observation updates give the same tracked heading as the training data's
        want = track_heading(o.points_m[:12].astype(np.float64), o.class_id in cfg.model.minor_axis_classes,
                             0.2 if o.class_id == ped else None)[-1]
        assert run.objects[o.instance_id].yaw_rad == pytest.approx(want, abs=1e-6)
    acts = run.observe(_cloud(trajs, 12, True), 2.4)
    assert len(acts) == len(trajs) and all(0 <= a.action < 8 for a in acts)
    assert len(run.rollout(1, 2)) == 2


def test_runner_refuses_bad_actions_and_horizons(runner, trajs):
    runner.observe(_cloud(trajs, 2, True), 0.4)
    with pytest.raises(ConfigError, match=r"outside the codebook: valid latent actions are 0\.\.7"):
        runner.rollout(8, 1)
    with pytest.raises(ConfigError, match="outside the codebook"):
        runner.rollout(-1, 1)
    with pytest.raises(ConfigError, match="integer codebook index"):
        runner.rollout(1.5, 1)
    with pytest.raises(ConfigError, match="horizon"):
        runner.rollout(0, 0)
    with pytest.raises(ConfigError, match="unknown object_id"):
        runner.rollout(0, 1, object_id=999)
    with pytest.raises(ConfigError, match="fields"):
        runner.observe(np.zeros(3, [("x", np.float32)]), 1.0)
    with pytest.raises(ConfigError, match="not after"):
        runner.observe(_cloud(trajs, 3, True), 0.1)


def test_runner_without_ids_clusters_and_associates(trajs):
    cfg = preset_config("tiny")
    r = WorldModelRunner(WorldModel(cfg.model), 0.2, 32)
    r.observe(_cloud(trajs, 0, False), 0.0)
    first = set(r.objects)
    acts = r.observe(_cloud(trajs, 1, False), 0.2)
    assert len(acts) == len(r.objects) >= 1
    assert {a.object_id for a in acts} <= first | set(r.objects)


def test_runner_clusters_across_dynamic_labels_and_keeps_the_object_when_its_label_flips():
    from genie4d_core.synth.scene import CLASS_IDS
    from genie4d_core.worldmodel.observation import OBS_DTYPE

    cfg = preset_config("tiny")
    rng = np.random.default_rng(3)
    r = WorldModelRunner(WorldModel(cfg.model), 0.2, 32)

    def rider(x0: float, n_ped: int) -> np.ndarray:  # 120 points of one body, n_ped of them labelled pedestrian
        o = np.zeros(120, OBS_DTYPE)
        o["x"], o["y"], o["z"] = rng.normal(x0, 0.15, 120), rng.normal(2.0, 0.3, 120), rng.uniform(0, 1.7, 120)
        o["label"] = CLASS_IDS["cyclist"]
        o["label"][:n_ped] = CLASS_IDS["pedestrian"]
        return o

    r.observe(rider(0.0, 40), 0.0)
    (oid,) = r.objects
    assert r.objects[oid].label == CLASS_IDS["cyclist"]  # one object, its majority label
    acts = r.observe(rider(0.3, 80), 0.2)  # the majority flips to pedestrian: still the same object
    assert [a.object_id for a in acts] == [oid] and r.objects[oid].label == CLASS_IDS["pedestrian"]


def test_purity_nmi_known_values():
    a = np.array([0, 0, 1, 1, 2, 2])
    assert purity_nmi(a, a) == pytest.approx((1.0, 1.0))
    assert purity_nmi(np.array([5, 5, 7, 7, 9, 9]), a) == pytest.approx((1.0, 1.0))  # names do not matter
    p, n = purity_nmi(np.zeros(6, int), a)
    assert p == pytest.approx(1 / 3) and n == 0.0
    with pytest.raises(ConfigError):
        purity_nmi(np.zeros(3), np.zeros(4))


def test_evaluate_model_has_exactly_the_issue_keys(tmp_path):
    cfg = preset_config("tiny")
    model = WorldModel(cfg.model)
    trajs = object_trajectories(1000, DataConfig(seeds=(1000,), duration_s=5.0, n_points=32))
    res = evaluate_model(model, trajs, window=12, stride=4, out_png=tmp_path / "wm.png")
    assert tuple(res["metrics"]) == JSON_KEYS
    m = res["metrics"]
    assert 1 <= m["codes_used"] <= 8 and 1.0 <= m["perplexity"] <= 8.0 + 1e-9
    assert 0 < m["purity"] <= 1 and 0 <= m["nmi"] <= 1
    assert all(np.isfinite(m[k]) for k in JSON_KEYS)
    assert m["hold_still_error_m"] > 0 and (tmp_path / "wm.png").stat().st_size > 10_000
    assert res["details"]["controllability"]["n_starts"] > 0


def test_cli_eval_world_model_writes_json(tmp_path, capsys):
    from genie4d_core.cli.world_model import register_eval, register_train

    cfg = preset_config("tiny")
    ckpt = save_checkpoint(tmp_path / "c.pt", WorldModel(cfg.model), cfg, {})
    train_parser = argparse.ArgumentParser()
    register_train(train_parser.add_subparsers(dest="target"))
    assert train_parser.parse_args(["world-model", "--out", "x"]).func.__name__ == "cmd_train_world_model"
    assert train_parser.parse_args(["world-model", "--out", "x"]).seed is None  # the config's seed
    targs = train_parser.parse_args(["world-model", "--out", str(tmp_path / "t"), "--config", "tiny", "--steps", "2",
                                     "--seed", "3", "--quiet"])
    assert targs.func(targs) == 0
    _, tcfg, _ = load_checkpoint(tmp_path / "t" / "checkpoint.pt")
    assert tcfg.seed == 3 and tcfg.steps == 2 and preset_config("default").seed == 0
    parser = argparse.ArgumentParser()
    register_eval(parser.add_subparsers(dest="stage"))
    js = tmp_path / "wm.json"
    args = parser.parse_args(["world-model", "--source", "tum-dynamic", "--seed", "1001", "--checkpoint", str(ckpt),
                              "--json", str(js), "--duration-s", "5", "--stride", "4"])
    assert args.func(args) == 0
    assert tuple(json.loads(js.read_text())) == JSON_KEYS
    assert (tmp_path / "wm_details.json").is_file() and (tmp_path / "wm.png").is_file()
    assert "purity vs true actions" in capsys.readouterr().out
    bad = parser.parse_args(["world-model", "--seed", "5", "--checkpoint", str(ckpt)])
    with pytest.raises(ConfigError, match=">= 1000"):
        bad.func(bad)
    missing = parser.parse_args(["world-model", "--source", str(tmp_path), "--checkpoint", str(ckpt)])
    with pytest.raises(ConfigError, match="not a synthetic preset"):
        missing.func(missing)


def test_shipped_checkpoint_is_small_and_loads():
    if not DEFAULT_CHECKPOINT.is_file():
        pytest.fail(f"no shipped checkpoint at {DEFAULT_CHECKPOINT}")
    assert DEFAULT_CHECKPOINT.stat().st_size < 2_000_000
    r = WorldModelRunner.from_checkpoint(None)
    assert r.codebook_size == 8 and 0.1 <= r.step_s <= 0.5


@pytest.mark.slow
def test_suite_stage_world_model_table(tmp_path):
    from genie4d_core.benchmark.suite import STAGES, SuiteContext, resolve

    stage = next(s for s in STAGES if s.key == "world_model")
    fn, why = resolve(stage)
    assert fn is not None, why
    table = fn(SuiteContext(out_dir=tmp_path, seeds=(1000,), machine="test"))
    assert table.status == "ok" and table.rows
    names = [r[0] for r in table.rows]
    assert "purity vs true actions" in names and "codes used (of 8)" in names
    assert (tmp_path / "world_model.png").is_file()
