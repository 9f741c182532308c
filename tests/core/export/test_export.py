"""ONNX export of the learned models: every graph passes onnx.checker and matches torch in ONNX Runtime on held-out
inputs (max |diff| <= 1e-4, batch 1 and 2); a folder is refused for another model, checkpoint or image size; the
runners with backend onnxruntime give what they give with torch."""
from __future__ import annotations

import json

import numpy as np
import pytest

from genie4d_core.cli import COMMANDS, run
from genie4d_core.errors import ConfigError
from genie4d_core.export.bundle import load_bundle
from genie4d_core.export.command import ExportRequest, export_model

TOL = 1e-4


@pytest.fixture(autouse=True)
def _private_cache(tmp_path, monkeypatch) -> None:
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))


@pytest.fixture(scope="module")
def tiny_checkpoints(tmp_path_factory) -> dict[str, str]:
    """Tiny semantic-4D models: one with the adapter and a pixel head, one baseline (no semantic encoder)."""
    from dataclasses import replace

    from genie4d_core.semantic4d.train import preset_config, train

    root = tmp_path_factory.mktemp("tiny")
    cfg = preset_config("tiny", "adapter_semloss", steps=2)
    cfg = replace(cfg, model=replace(cfg.model, pixel_head_channels=4))
    a = train(cfg, root / "adapter", progress=False).checkpoint
    b = train(preset_config("tiny", "baseline", steps=2), root / "baseline", progress=False).checkpoint
    return {"adapter": str(a), "baseline": str(b)}


def _check(report: dict, names: set[str]) -> None:
    assert set(report["graphs"]) == names
    for name, g in report["graphs"].items():
        assert g["max_abs_diff"] <= TOL, (name, g)
        assert g["input_sets"] == 2 and g["torch_ms"] > 0 and g["onnxruntime_ms"] > 0, (name, g)


@pytest.mark.parametrize("which", ["adapter", "baseline"])
def test_tiny_semantic4d_export(tiny_checkpoints, tmp_path, which) -> None:
    rep = export_model(ExportRequest("semantic4d", str(tmp_path / "x"), checkpoint=tiny_checkpoints[which],
                                     labels="none", repeats=2))
    want = {"frame_tokens", "pair_decoder", "backbone"} | ({"semantic_encoder"} if which == "adapter" else set())
    _check(rep, want)
    m = json.loads((tmp_path / "x" / "manifest.json").read_text())
    assert m["opset"] >= 17 and m["image_hw"] == [48, 64] and m["batch"] == "dynamic"
    assert json.loads((tmp_path / "x" / "parity.json").read_text())["max_abs_diff"] == rep["max_abs_diff"]
    import onnx

    for g in m["graphs"].values():  # every file is a valid model whose batch axis is symbolic
        model = onnx.load(str(tmp_path / "x" / g["file"]))
        onnx.checker.check_model(model)
        assert model.graph.input[0].type.tensor_type.shape.dim[0].dim_param == "batch"


def test_shipped_models_export_through_the_cli(tmp_path, capsys) -> None:
    for model, names in (("semantic4d", {"semantic_encoder", "frame_tokens", "pair_decoder", "backbone",
                                         "label_probe"}),
                         ("refiner", {"refiner_condition", "refiner_denoise"}),
                         ("world-model", {"state_encoder", "latent_action", "predictor", "point_decoder"})):
        out = tmp_path / model
        assert run(COMMANDS, ["export", "--model", model, "--format", "onnx", "--out", str(out),
                              "--repeats", "2"]) == 0
        rep = json.loads((out / "parity.json").read_text())
        _check(rep, names)
        assert "parity: max |diff|" in capsys.readouterr().out


def test_folders_are_refused_for_another_model_checkpoint_or_size(tiny_checkpoints, tmp_path) -> None:
    out = tmp_path / "x"
    export_model(ExportRequest("semantic4d", str(out), checkpoint=tiny_checkpoints["adapter"], labels="none",
                               repeats=1))
    load_bundle(out, "semantic4d", {"semantic4d": tiny_checkpoints["adapter"]}, (48, 64))
    with pytest.raises(ConfigError, match="not of 'world-model'"):
        load_bundle(out, "world-model")
    with pytest.raises(ConfigError, match="another semantic4d checkpoint"):
        load_bundle(out, "semantic4d", {"semantic4d": tiny_checkpoints["baseline"]})
    with pytest.raises(ConfigError, match="exported for 64x48 images"):
        load_bundle(out, "semantic4d", image_hw=(120, 160))
    with pytest.raises(ConfigError, match=r"no manifest\.json"):
        load_bundle(tmp_path, "semantic4d")
    with pytest.raises(ConfigError, match="multiples of the patch size"):
        export_model(ExportRequest("semantic4d", str(tmp_path / "y"), checkpoint=tiny_checkpoints["adapter"],
                                   labels="none", height=50, width=64))
    with pytest.raises(ConfigError, match="--model"):
        export_model(ExportRequest("nope", str(tmp_path / "z")))


def _keyframes(n: int):
    from genie4d_core.semantic4d.infer import synthetic_keyframes

    return synthetic_keyframes(n, seed=1001, stride=4)


def test_semantic4d_runner_onnxruntime_matches_torch(tmp_path) -> None:
    from genie4d_core.config.runners import RunnerConfig
    from genie4d_core.semantic4d.infer import Semantic4DRunner

    kfs = _keyframes(4)
    outs = {}
    for backend in ("torch", "onnxruntime"):
        runner = Semantic4DRunner(RunnerConfig(backend=backend, reanchor_every=3))
        assert runner.refiner is not None  # the shipped refiner runs, through its own graphs in onnxruntime
        outs[backend] = [runner.process(kf) for kf in kfs]
    for a, b in zip(outs["torch"], outs["onnxruntime"], strict=True):
        assert len(a) == len(b) > 0
        assert np.abs(a.xyz_odom_m - b.xyz_odom_m).max() < 1e-3
        assert (a.track_id == b.track_id).all() and (a.label == b.label).mean() > 0.99
        assert np.abs(a.confidence - b.confidence).max() < 1e-3
    # a folder from genie4d export runs too; one without the refiner's graphs is refused while the refiner runs
    assert run(COMMANDS, ["export", "--model", "semantic4d", "--out", str(tmp_path / "s4d"), "--repeats", "1"]) == 0
    with pytest.raises(ConfigError, match="holds no export of it"):
        Semantic4DRunner(RunnerConfig(backend="onnxruntime", onnx_dir=str(tmp_path / "s4d"))).process(kfs[0])
    assert run(COMMANDS, ["export", "--model", "semantic4d", "--out", str(tmp_path / "nolabels"), "--labels", "none",
                          "--repeats", "1"]) == 0
    with pytest.raises(ConfigError, match="exported without a labels checkpoint"):
        Semantic4DRunner(RunnerConfig(backend="onnxruntime", onnx_dir=str(tmp_path / "nolabels"),
                                      refiner="none")).process(kfs[0])
    plain = Semantic4DRunner(RunnerConfig(backend="onnxruntime", onnx_dir=str(tmp_path / "s4d"), refiner="none"))
    ref = Semantic4DRunner(RunnerConfig(refiner="none"))
    a, b = ref.process(kfs[0]), plain.process(kfs[0])
    assert np.abs(a.xyz_odom_m - b.xyz_odom_m).max() < 1e-3


def test_runner_settings_are_checked() -> None:
    from genie4d_core.config.runners import RunnerConfig

    with pytest.raises(ConfigError, match="runs on the CPU"):
        RunnerConfig(backend="onnxruntime", device="cuda").validate()
    with pytest.raises(ConfigError, match="onnx_dir is read by backend onnxruntime only"):
        RunnerConfig(onnx_dir="/tmp/x").validate()
    with pytest.raises(ConfigError, match="backend"):
        RunnerConfig(backend="tensorrt").validate()


def test_world_model_runner_onnxruntime_matches_torch(tmp_path) -> None:
    from genie4d_core.worldmodel.data import DataConfig, build_dataset
    from genie4d_core.worldmodel.rollout import WorldModelRunner

    trajs = build_dataset(DataConfig(seeds=(1001,), duration_s=4.0, n_points=64))
    runners = {b: WorldModelRunner.from_checkpoint(None, backend=b) for b in ("torch", "onnxruntime")}
    acts, rolls = {}, {}
    for b, r in runners.items():
        acts[b] = []
        for k in range(6):
            cloud = _cloud(trajs, k)
            acts[b] += [(a.object_id, a.action) for a in r.observe(cloud, 0.2 * k)]
        rolls[b] = r.rollout(3, 4)
    assert acts["torch"] == acts["onnxruntime"] and acts["torch"]
    assert len(rolls["torch"]) == len(rolls["onnxruntime"]) == 4
    for x, y in zip(rolls["torch"], rolls["onnxruntime"], strict=True):
        for f in ("x", "y", "z"):
            assert np.abs(x[f] - y[f]).max() < 1e-3
    with pytest.raises(ConfigError, match="runs on the CPU"):
        WorldModelRunner.from_checkpoint(None, backend="onnxruntime", device="cuda")
    with pytest.raises(ConfigError, match="torch or onnxruntime"):
        WorldModelRunner.from_checkpoint(None, backend="x")


def _cloud(trajs, k: int) -> np.ndarray:
    fields = [("x", np.float32), ("y", np.float32), ("z", np.float32), ("label", np.uint32), ("track_id", np.uint32)]
    parts = []
    for o in trajs:
        a = np.zeros(o.points_m.shape[1], fields)
        a["x"], a["y"], a["z"] = o.points_m[k].T
        a["label"], a["track_id"] = o.class_id, o.instance_id
        parts.append(a)
    return np.concatenate(parts)
