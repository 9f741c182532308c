"""Refiner training on a tiny frozen backbone: a few steps reduce the loss, checkpoint + export + resume, the
``genie4d train refiner`` command, and the evaluation's refiner rows / K curve / --no-refiner path."""
import argparse
import json
import shutil

import pytest
import torch

from genie4d_core.errors import ConfigError
from genie4d_core.semantic4d.refiner import backbone_fingerprint, load_refiner
from genie4d_core.semantic4d.refiner_train import export_refiner, preset_refiner_config, train_refiner
from genie4d_core.semantic4d.train import load_checkpoint, preset_config, train


@pytest.fixture(scope="module")
def tiny_backbone(tmp_path_factory):
    d = tmp_path_factory.mktemp("backbone")
    return train(preset_config("tiny", "adapter_semloss", steps=2), d, progress=False).checkpoint


@pytest.fixture(scope="module")
def tiny_refiner(tiny_backbone, tmp_path_factory):
    d = tmp_path_factory.mktemp("refiner")
    res = train_refiner(preset_refiner_config("tiny", steps=24, ckpt_every=12), d, backbone=tiny_backbone,
                        export=d / "refiner.pt", progress=False)
    return res, d


def test_few_training_steps_reduce_the_loss_and_checkpoint(tiny_refiner, tiny_backbone):
    res, d = tiny_refiner
    losses = [r["loss"] for r in res.rows]
    assert len(losses) == 24
    assert sum(losses[-4:]) / 4 < 0.8 * sum(losses[:4]) / 4, losses
    blob = torch.load(res.checkpoint, weights_only=False)
    assert blob["kind"] == "refiner" and blob["step"] == 24 and blob["git"] and "optimizer" in blob
    assert blob["config"]["residual_std"] > 0 and blob["config"]["token_dim"] == 32
    model, _, _ = load_checkpoint(tiny_backbone)
    assert blob["backbone_fingerprint"] == backbone_fingerprint(model)
    assert (d / "cache.pt").is_file()
    assert (d / "metrics.csv").read_text().startswith("step,loss,lr,grad_norm,wall_s")
    assert json.loads((d / "metrics.json").read_text())["rows"][-1]["step"] == 24
    r = load_refiner(res.exported)
    assert r is not None and r.backbone_fingerprint == blob["backbone_fingerprint"]
    assert "optimizer" not in torch.load(res.exported, weights_only=False)
    assert res.exported.stat().st_size < res.checkpoint.stat().st_size
    assert r.cfg.heads == "both"
    recon = load_refiner(export_refiner(res.checkpoint, d / "recon.pt", heads="recon"))
    assert recon.cfg.heads == "recon" and recon.backbone_fingerprint == r.backbone_fingerprint
    with pytest.raises(ConfigError, match="can be changed at export"):
        export_refiner(res.checkpoint, d / "bad.pt", ch0=8)


def test_resume_matches_a_straight_run(tiny_refiner, tiny_backbone, tmp_path):
    _, d = tiny_refiner
    cfg = preset_refiner_config("tiny", steps=6, ckpt_every=3)
    for name in ("a", "b"):
        (tmp_path / name).mkdir()
        shutil.copy(d / "cache.pt", tmp_path / name / "cache.pt")  # same backbone/data/pairs: reused

    def keep_step3(step, _):  # the step-3 checkpoint, before step 6 overwrites it
        if step == 4:
            shutil.copy(tmp_path / "a" / "checkpoint.pt", tmp_path / "step3.pt")

    a = train_refiner(cfg, tmp_path / "a", backbone=tiny_backbone, progress=False, on_step=keep_step3)
    b = train_refiner(cfg, tmp_path / "b", backbone=tiny_backbone, resume=tmp_path / "step3.pt", progress=False)
    assert [r["step"] for r in b.rows] == [4, 5, 6]
    assert [r["loss"] for r in b.rows] == pytest.approx([r["loss"] for r in a.rows[3:]], rel=1e-5)
    sa = torch.load(a.checkpoint, weights_only=False)["model"]
    sb = torch.load(b.checkpoint, weights_only=False)["model"]
    for k in sa:
        torch.testing.assert_close(sa[k], sb[k], rtol=1e-5, atol=1e-6)
    with pytest.raises(ConfigError, match="no such checkpoint"):
        train_refiner(cfg, tmp_path / "b", backbone=tiny_backbone, resume=tmp_path / "missing.pt", progress=False)


def test_train_refiner_command(tiny_refiner, tiny_backbone, tmp_path, capsys):
    from genie4d_core.cli.train import register

    _, d = tiny_refiner
    (tmp_path / "cli").mkdir()
    shutil.copy(d / "cache.pt", tmp_path / "cli" / "cache.pt")
    p = argparse.ArgumentParser()
    register(p)
    a = p.parse_args(["refiner", "--out", str(tmp_path / "cli"), "--config", "tiny", "--steps", "2", "--lr", "1e-3",
                      "--backbone", str(tiny_backbone), "--seed", "0", "--quiet", "--heads", "recon"])
    assert a.steps == 2 and a.lr == 1e-3 and a.quiet and a.resume is None and a.heads == "recon"
    assert a.func(a) == 0
    assert "checkpoint:" in capsys.readouterr().out and (tmp_path / "cli" / "checkpoint.pt").is_file()
    assert torch.load(tmp_path / "cli" / "checkpoint.pt", weights_only=False)["config"]["heads"] == "recon"
    from genie4d_core.semantic4d.refiner import REFINE_HEADS

    heads = next(act for act in p._subparsers._group_actions[0].choices["refiner"]._actions if act.dest == "heads")
    assert tuple(heads.choices) == REFINE_HEADS  # the CLI's copy of the library's values


def test_train_refiner_data_seeds_option(tiny_backbone, tmp_path):
    import pytest
    import torch

    from genie4d_core.cli.train import parse_seeds, register
    from genie4d_core.errors import ConfigError

    assert parse_seeds("8-11") == (8, 9, 10, 11) and parse_seeds("3,1-2,3") == (1, 2, 3)
    for bad, msg in (("x", "expected seeds"), ("5-2", "expected seeds"), ("", "expected seeds"), ("8-", "expected"),
                     ("998-1000", "held-out")):
        with pytest.raises(ConfigError, match=msg):
            parse_seeds(bad)
    p = argparse.ArgumentParser()
    register(p)
    a = p.parse_args(["refiner", "--out", str(tmp_path / "s"), "--config", "tiny", "--steps", "1",
                      "--backbone", str(tiny_backbone), "--data-seeds", "1", "--quiet"])
    assert a.func(a) == 0
    blob = torch.load(tmp_path / "s" / "checkpoint.pt", map_location="cpu", weights_only=False)
    assert list(blob["train_config"]["data"]["seeds"]) == [1] and list(blob["cache"]["data"]["seeds"]) == [1]


def test_evaluation_full_row_curve_and_no_refiner(tiny_refiner, tiny_backbone, tmp_path):
    from genie4d_core.benchmark import semantic4d as stages
    from genie4d_core.benchmark.suite import SuiteContext
    from genie4d_core.semantic4d import evaluate as ev
    from genie4d_core.semantic4d import figures

    res, _ = tiny_refiner
    cfg = ev.EvalConfig(seeds=(1000,), duration_s=1.0, resolution_scale=0.1, clip_len=4, clips=((0, 2),),
                        query_step=8)
    ck = {"adapter_semloss": tiny_backbone}
    out = ev.evaluate_semantic4d(ck, cfg, with_classical=False, refiner=res.exported)
    assert set(out["variants"]) == {"adapter_semloss", "full"}
    info = out["refiner"]
    assert info["used"] and [p["K"] for p in info["curve"]] == [1, 2, 5, 10]
    assert all(p["refiner_ms_per_frame"] > 0 and p["chamfer_cm"] > 0 for p in info["curve"])
    five = next(p for p in info["curve"] if p["K"] == 5)
    assert out["variants"]["full"]["chamfer_cm"] == five["chamfer_cm"]
    assert info["chamfer_cm"]["w/o Diffusion"] == out["variants"]["adapter_semloss"]["chamfer_cm"]
    assert out["runtime"]["full"]["ms_per_frame"] > out["runtime"]["full"]["refiner_ms_per_frame"] > 0
    json.dumps(out)
    assert figures.refiner_curve_figure(out, tmp_path / "k.png").stat().st_size > 1000
    ctx = SuiteContext(out_dir=tmp_path / "suite")
    ctx.cache["semantic4d_eval"] = out
    t = stages.evaluate_refiner(ctx)
    assert t.status == "ok" and len(t.rows) == 5 and (tmp_path / "suite" / t.figures[0]).is_file()
    labels = [r[0] for r in stages.evaluate_ablation(ctx).rows]
    assert labels[-1] == "+ Diffusion refine (Full)"
    assert [r[0] for r in stages.evaluate_reconstruction(ctx).rows] == [
        "w/o Diffusion (+ semantic-consistency loss)", "Full (+ Diffusion refine)"]

    off = ev.evaluate_semantic4d(ck, cfg, with_classical=False, no_refiner=True)
    assert set(off["variants"]) == {"adapter_semloss"} and not off["refiner"]["used"]
    assert off["variants"]["adapter_semloss"]["chamfer_cm"] == pytest.approx(
        out["variants"]["adapter_semloss"]["chamfer_cm"])

    runner = ev.ModelRunner.from_checkpoint(tiny_backbone, refiner=res.exported)
    assert runner.refiner is not None
    assert ev.ModelRunner.from_checkpoint(tiny_backbone, refiner=res.exported, no_refiner=True).refiner is None


def test_a_refiner_of_another_backbone_is_refused(tiny_refiner, tmp_path):
    from genie4d_core.semantic4d import evaluate as ev

    res, _ = tiny_refiner
    other = train(preset_config("tiny", "adapter_semloss", steps=1, seed=5), tmp_path / "other",
                  progress=False).checkpoint
    model, _, _ = load_checkpoint(other)
    with pytest.raises(ConfigError, match="different backbone"):
        ev.resolve_refiner(model, res.exported)


def test_pooled_refiner_trains_from_the_command(tiny_refiner, tiny_backbone, tmp_path):
    from genie4d_core.cli.train import register

    _, d = tiny_refiner
    (tmp_path / "p").mkdir()
    shutil.copy(d / "cache.pt", tmp_path / "p" / "cache.pt")
    p = argparse.ArgumentParser()
    register(p)
    a = p.parse_args(["refiner", "--out", str(tmp_path / "p"), "--config", "tiny", "--steps", "24",
                      "--backbone", str(tiny_backbone), "--residual-pool", "4", "--ch0", "8", "--ch1", "16",
                      "--quiet"])
    assert a.func(a) == 0
    blob = torch.load(tmp_path / "p" / "checkpoint.pt", map_location="cpu", weights_only=False)
    assert (blob["config"]["residual_pool"], blob["config"]["ch0"], blob["config"]["ch1"]) == (4, 8, 16)
    losses = [r["loss"] for r in json.loads((tmp_path / "p" / "metrics.json").read_text())["rows"]]
    assert sum(losses[-4:]) / 4 < 0.8 * sum(losses[:4]) / 4, losses
    ref = load_refiner(tmp_path / "p" / "checkpoint.pt")
    assert ref.net.state_shape(1, 48, 64) == (1, 6, 12, 16)
    bad = p.parse_args(["refiner", "--out", str(tmp_path / "q"), "--config", "tiny", "--steps", "1",
                        "--backbone", str(tiny_backbone), "--residual-pool", "3", "--quiet"])
    with pytest.raises(ConfigError, match="residual_pool"):
        bad.func(bad)
    bad = p.parse_args(["refiner", "--out", str(tmp_path / "w"), "--config", "tiny", "--steps", "1",
                        "--backbone", str(tiny_backbone), "--ch0", "0", "--quiet"])
    with pytest.raises(ConfigError, match="positive multiples"):
        bad.func(bad)
    assert not (tmp_path / "q" / "cache.pt").exists() and not (tmp_path / "w" / "cache.pt").exists()  # refused first
