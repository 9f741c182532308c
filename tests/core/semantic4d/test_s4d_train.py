"""A few training steps on the tiny config reduce the loss; checkpoints, resume, metrics log, CLI module."""
import argparse
import json

import pytest
import torch

from genie4d_core.cli.train import register
from genie4d_core.semantic4d.train import load_checkpoint, preset_config, train, variant_of


def test_tiny_training_reduces_loss_and_checkpoints(tmp_path):
    cfg = preset_config("tiny", "adapter_semloss", steps=16, ckpt_every=8)
    res = train(cfg, tmp_path / "run", progress=False)
    losses = [r["loss"] for r in res.rows]
    assert len(losses) == 16
    assert sum(losses[-4:]) / 4 < 0.8 * sum(losses[:4]) / 4, losses
    model, cfg2, blob = load_checkpoint(res.checkpoint)
    assert cfg2 == cfg and blob["step"] == 16 and blob["git"] and blob["variant"] == "adapter_semloss"
    assert "optimizer" in blob and model.adapter is not None
    assert (tmp_path / "run" / "metrics.csv").read_text().startswith("step,loss,track,recon,sem")
    assert json.loads((tmp_path / "run" / "metrics.json").read_text())["rows"][-1]["step"] == 16


def test_deterministic_and_resume_matches_straight_run(tmp_path):
    cfg = preset_config("tiny", "baseline", steps=6, ckpt_every=3)
    a = train(cfg, tmp_path / "a", progress=False)
    b = train(cfg, tmp_path / "b", progress=False)
    assert [r["loss"] for r in a.rows] == [r["loss"] for r in b.rows]
    half = train(preset_config("tiny", "baseline", steps=3, ckpt_every=3), tmp_path / "c", progress=False)
    resumed = train(cfg, tmp_path / "c", resume=half.checkpoint, progress=False)
    assert [r["step"] for r in resumed.rows] == list(range(1, 7))
    sa = torch.load(a.checkpoint, weights_only=False)["model"]
    sc = torch.load(resumed.checkpoint, weights_only=False)["model"]
    for k in sa:
        torch.testing.assert_close(sa[k], sc[k], rtol=1e-5, atol=1e-6)


def test_adapter_initialised_from_baseline(tmp_path):
    base = train(preset_config("tiny", "baseline", steps=2), tmp_path / "base", progress=False)
    ad = train(preset_config("tiny", "adapter", steps=1, lr=0.0), tmp_path / "ad", init_from=base.checkpoint,
               progress=False)
    mb, _, _ = load_checkpoint(base.checkpoint)
    ma, _, _ = load_checkpoint(ad.checkpoint)
    x = torch.rand(1, 3, 48, 64)
    s = torch.rand(1, 16, 6, 8)
    with torch.no_grad():
        torch.testing.assert_close(mb(x, x).X_track, ma(x, x, s, s).X_track)


def test_command_module_parses():
    p = argparse.ArgumentParser()
    register(p)
    a = p.parse_args(["semantic4d", "--steps", "3", "--out", "x", "--config", "tiny", "--seed", "2"])
    assert a.steps == 3 and a.config == "tiny" and a.seed == 2 and a.variant == "adapter_semloss" and a.func
    assert a.lr_schedule is None and a.lr_final_scale is None
    a = p.parse_args(["semantic4d", "--out", "x", "--lr-schedule", "cosine", "--lr-final-scale", "0.1"])
    assert a.lr_schedule == "cosine" and a.lr_final_scale == 0.1


def test_lambda_sem_option(tmp_path):
    import pytest

    from genie4d_core.errors import ConfigError

    p = argparse.ArgumentParser()
    register(p)
    for bad in (["--variant", "baseline", "--lambda-sem", "0.5"], ["--lambda-sem", "0"]):
        a = p.parse_args(["semantic4d", "--config", "tiny", "--out", str(tmp_path / "x"), *bad])
        with pytest.raises(ConfigError, match="lambda-sem"):
            a.func(a)
    assert not (tmp_path / "x").exists()
    a = p.parse_args(["semantic4d", "--config", "tiny", "--steps", "1", "--quiet", "--lambda-sem", "0.5",
                      "--out", str(tmp_path / "ok")])
    assert a.func(a) == 0
    _, cfg, _ = load_checkpoint(tmp_path / "ok" / "checkpoint.pt")
    assert cfg.loss.lambda_sem == 0.5 and cfg.model.use_adapter


NEW_OPTIONS = [  # flag, refused values, an accepted value, its check on the checkpoint's config
    ("--data-seeds", ("1000", "x-2"), "1,3", lambda c: c.data.seeds == (1, 3)),
    ("--lambda-track-plain", ("-1", "nan"), "0.5", lambda c: c.loss.lambda_track_plain == 0.5),
    ("--pixel-head-channels", ("-2",), "4", lambda c: c.model.pixel_head_channels == 4),
]


@pytest.mark.parametrize(("flag", "bad_values", "good", "check"), NEW_OPTIONS, ids=[o[0] for o in NEW_OPTIONS])
def test_training_options_are_refused_or_applied(tmp_path, flag, bad_values, good, check):
    from genie4d_core.errors import ConfigError

    p = argparse.ArgumentParser()
    register(p)
    for bad in bad_values:
        a = p.parse_args(["semantic4d", "--config", "tiny", "--out", str(tmp_path / "x"), flag, bad])
        with pytest.raises(ConfigError, match=flag):
            a.func(a)
    assert not (tmp_path / "x").exists()
    a = p.parse_args(["semantic4d", "--config", "tiny", "--steps", "2", "--quiet", "--variant", "baseline", flag, good,
                      "--out", str(tmp_path / "ok")])
    assert a.func(a) == 0
    _, cfg, _ = load_checkpoint(tmp_path / "ok" / "checkpoint.pt")
    assert check(cfg)
    rows = json.loads((tmp_path / "ok" / "metrics.json").read_text())["rows"]
    assert all((r["track_plain"] > 0) == (flag == "--lambda-track-plain") for r in rows)


def test_cosine_schedule_is_applied_and_logged(tmp_path):
    cfg = preset_config("tiny", "baseline", steps=5, lr=1e-3, lr_schedule="cosine", lr_final_scale=0.2)
    res = train(cfg, tmp_path / "cos", progress=False)
    lrs = [r["lr"] for r in res.rows]
    assert 0.9e-3 < lrs[0] < 1e-3 and abs(lrs[-1] - 2e-4) < 1e-12 and lrs == sorted(lrs, reverse=True)
    blob = torch.load(res.checkpoint, weights_only=False)
    assert blob["optimizer"]["param_groups"][0]["lr"] == lrs[-1]
    const = train(preset_config("tiny", "baseline", steps=2), tmp_path / "const", progress=False)
    assert {r["lr"] for r in const.rows} == {preset_config("tiny", "baseline").lr}


def test_bad_schedule_is_refused(tmp_path):
    import pytest

    from genie4d_core.errors import ConfigError

    with pytest.raises(ConfigError, match="lr_schedule"):
        train(preset_config("tiny", "baseline", steps=1, lr_schedule="step"), tmp_path / "a", progress=False)
    with pytest.raises(ConfigError, match="lr_final_scale"):
        train(preset_config("tiny", "baseline", steps=1, lr_schedule="cosine", lr_final_scale=0.0), tmp_path / "b",
              progress=False)


def test_large_recipe_runs_on_the_cpu(tmp_path):
    """The one-GPU recipe (docs/training.md) as a CPU smoke test: one step of one pair on one scene, 320 x 240."""
    from dataclasses import replace

    cfg = preset_config("large")
    assert (cfg.model.dim, cfg.data.resolution_scale, len(cfg.data.seeds), cfg.batch) == (256, 0.5, 128, 8)
    cfg = replace(cfg, steps=1, batch=1, data=replace(cfg.data, seeds=(0,), duration_s=3.0, clip_len=4))
    res = train(cfg, tmp_path, progress=False)
    assert res.parameters["total"] > 12_000_000  # the default model has 0.35 M
    assert torch.isfinite(torch.tensor(res.rows[-1]["loss"]))
    model, loaded, _ = load_checkpoint(res.checkpoint)
    assert loaded.model.dim == 256 and loaded.batch == 1 and model.parameter_counts() == res.parameters


def test_global_batch_is_the_mean_over_its_pairs(tmp_path):
    """batch 2 in one process: two pairs per step and the step's loss is the mean of theirs (what DDP's ranks
    share out), recomputed here from the same seed at the initial weights."""
    from genie4d_core.semantic4d.data import PairSampler, collate
    from genie4d_core.semantic4d.losses import pair_loss
    from genie4d_core.semantic4d.model import PairwiseModel
    from genie4d_core.semantic4d.train import seed_everything

    cfg = preset_config("tiny", "baseline", steps=3, batch=2)
    rows = train(cfg, tmp_path, progress=False).rows
    assert [r["step"] for r in rows] == [1, 2, 3] and all(r["pairs_per_s"] > 0 for r in rows)
    seed_everything(cfg.seed)  # what train() does first: the same initial weights and the same pairs
    model, sampler = PairwiseModel(cfg.model), PairSampler(cfg.data, seed=cfg.seed)
    losses = []
    with torch.no_grad():
        for _ in range(2):
            b = collate([sampler.sample()[1]])
            losses.append(float(pair_loss(model(b["img_i"], b["img_j"]), b, cfg.loss).total))
    assert rows[0]["loss"] == pytest.approx(sum(losses) / 2, rel=1e-5)
    assert abs(losses[0] - losses[1]) > 1e-4  # two different pairs, so the mean is not either one
    with pytest.raises(Exception, match="batch must be >= 1"):
        train(preset_config("tiny", "baseline", steps=1, batch=0), tmp_path / "x", progress=False)


def test_dataloader_workers_give_the_same_run(tmp_path):
    """--workers 2: the pairs rendered in DataLoader processes are the pairs drawn, in order, so the run is the
    same as rendering in the training process; resuming with workers continues it."""
    cfg = preset_config("tiny", "baseline", steps=6, batch=2)
    plain = train(cfg, tmp_path / "plain", progress=False).rows
    half = train(preset_config("tiny", "baseline", steps=3, batch=2), tmp_path / "w", progress=False, workers=2)
    assert [r["loss"] for r in half.rows] == [r["loss"] for r in plain[:3]]
    rows = train(cfg, tmp_path / "w", progress=False, workers=2, resume=half.checkpoint).rows
    assert [r["loss"] for r in rows] == [r["loss"] for r in plain]
    with pytest.raises(Exception, match="workers must be >= 0"):
        train(cfg, tmp_path / "x", progress=False, workers=-1)


def test_slam_variant_trains_on_the_slams_inputs_and_is_refused_by_the_keyframe_runner(tmp_path):
    """--variant slam: pairs carry the SLAM's priors and poses (the VIO + dense BA run on the training sequence),
    the model is conditioned on them, the checkpoint names its variant; the keyframe runner refuses it clearly."""
    from genie4d_core.config.runners import RunnerConfig
    from genie4d_core.errors import ConfigError
    from genie4d_core.semantic4d.data import PairSampler
    from genie4d_core.semantic4d.infer import Semantic4DRunner

    cfg = preset_config("tiny", "slam", steps=2)
    assert cfg.model.slam_prior and cfg.data.slam_prior and cfg.model.use_adapter and cfg.loss.lambda_sem > 0
    p = argparse.ArgumentParser()
    register(p)
    a = p.parse_args(["semantic4d", "--config", "tiny", "--steps", "2", "--quiet", "--variant", "slam",
                      "--slam-cache", str(tmp_path / "cache"), "--out", str(tmp_path / "slam")])
    assert a.func(a) == 0
    assert list((tmp_path / "cache").glob("*.npz"))  # the SLAM inputs of the training sequence, cached
    model, tcfg, _ = load_checkpoint(tmp_path / "slam" / "checkpoint.pt")
    assert model.cfg.slam_prior and variant_of(tcfg) == "slam"
    _, pair = PairSampler(tcfg.data).sample()
    H, W = pair["img_i"].shape[1:]
    assert pair["prior_i"].shape == (2, H, W) and pair["pose_j_i"].shape == (13,)
    with pytest.raises(ConfigError, match="SLAM-conditioned"):
        Semantic4DRunner(RunnerConfig(checkpoint=str(tmp_path / "slam" / "checkpoint.pt")))
    a = p.parse_args(["semantic4d", "--config", "tiny", "--slam-cache", "x", "--out", str(tmp_path / "no")])
    with pytest.raises(ConfigError, match="only for --variant slam"):
        a.func(a)
