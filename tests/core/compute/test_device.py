"""Device selection: cpu / auto / cuda names, a clear refusal of CUDA without a GPU, autocast on the CPU, and the
CUDA path of the training loops and runners (the same functions as on the CPU), skipped where no GPU is visible."""
from __future__ import annotations

import pytest
import torch

from genie4d_core.compute.device import autocast, resolve_device, to_device
from genie4d_core.errors import ConfigError

needs_gpu = pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA GPU visible")


def test_names() -> None:
    assert resolve_device("cpu") == torch.device("cpu")
    assert resolve_device(" CPU ") == torch.device("cpu")
    assert resolve_device("auto").type == ("cuda" if torch.cuda.is_available() else "cpu")
    for bad in ("gpu", "cpu:1", "", "tpu"):
        with pytest.raises(ConfigError, match="device"):
            resolve_device(bad)


@pytest.mark.skipif(torch.cuda.is_available(), reason="a GPU is visible")
def test_cuda_without_a_gpu_is_refused_with_the_way_out() -> None:
    for name in ("cuda", "cuda:0"):
        with pytest.raises(ConfigError, match=r"no CUDA GPU.*--device cpu or auto"):
            resolve_device(name)


def test_autocast_and_to_device_on_the_cpu() -> None:
    lin = torch.nn.Linear(4, 4)
    with autocast(torch.device("cpu"), True):
        assert lin(torch.ones(2, 4)).dtype == torch.bfloat16
    with autocast(torch.device("cpu"), False):
        assert lin(torch.ones(2, 4)).dtype == torch.float32
    d = to_device({"a": torch.ones(1), "b": 3}, torch.device("cpu"))
    assert d["b"] == 3 and d["a"].device.type == "cpu"


@needs_gpu
def test_training_and_inference_on_cuda(tmp_path) -> None:
    from genie4d_core.semantic4d.train import preset_config, train
    from genie4d_core.worldmodel.rollout import WorldModelRunner
    from genie4d_core.worldmodel.train import preset_config as wm_preset
    from genie4d_core.worldmodel.train import train as wm_train

    res = train(preset_config("tiny", "adapter_semloss", steps=3), tmp_path / "s4d", progress=False, device="cuda")
    assert res.rows and all(torch.isfinite(torch.tensor(r["loss"])) for r in res.rows)
    wm = wm_train(wm_preset("tiny", steps=3), tmp_path / "wm", progress=False, device="cuda")
    runner = WorldModelRunner.from_checkpoint(wm.checkpoint, device="cuda")
    assert runner.device.type == "cuda"
