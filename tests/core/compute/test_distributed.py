"""Data-parallel training under torchrun (gloo, 2 processes on this CPU): the same loss curve as one process at
the same global batch, checkpoints of the same structure, resumable; sharding and the single-process helpers; the
loops that train in one process refuse a torchrun job."""
from __future__ import annotations

import json
import subprocess
import sys

import pytest
import torch

from genie4d_core.cli.train import strip_nproc
from genie4d_core.compute.distributed import DistContext, mean_over_ranks, refuse_distributed, shard, torchrun_command
from genie4d_core.errors import ConfigError


def test_shard_splits_a_global_batch_into_disjoint_parts() -> None:
    items = list(range(6))
    parts = [shard(items, DistContext(rank=r, world_size=3)) for r in range(3)]
    assert parts == [[0, 3], [1, 4], [2, 5]]
    assert sorted(x for p in parts for x in p) == items
    with pytest.raises(ConfigError, match="multiple of the process count"):
        shard(list(range(5)), DistContext(rank=0, world_size=2))
    assert mean_over_ranks({"b": 2.0, "a": 1.0}, DistContext()) == {"b": 2.0, "a": 1.0}


def test_commands_and_refusal(monkeypatch) -> None:
    cmd = torchrun_command(2, "genie4d_core.cli", ["train", "semantic4d"])
    assert cmd[:3] == [sys.executable, "-m", "torch.distributed.run"] and "--nproc_per_node=2" in cmd
    assert cmd[-3:] == ["genie4d_core.cli", "train", "semantic4d"]
    with pytest.raises(ConfigError):
        torchrun_command(0, "x", [])
    assert strip_nproc(["train", "semantic4d", "--nproc", "2", "--steps", "3", "--nproc=4"]) == [
        "train", "semantic4d", "--steps", "3"]
    refuse_distributed("x", "y")  # one process: fine
    monkeypatch.setenv("WORLD_SIZE", "2")
    with pytest.raises(ConfigError, match="trains in one process"):
        refuse_distributed("world-model training", "its BatchNorm statistics are over the whole batch")


def _train(out, steps: int, nproc: int, resume: str | None = None) -> list[dict]:
    cmd = [sys.executable, "-m", "genie4d_core.cli", "train", "semantic4d", "--config", "tiny", "--steps", str(steps),
           "--batch", "2", "--out", str(out), "--quiet", "--nproc", str(nproc)]
    if resume:
        cmd += ["--resume", resume]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=240)
    assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-3000:]
    return json.loads((out / "metrics.json").read_text())["rows"]


def test_two_gloo_processes_train_as_one_at_the_same_global_batch(tmp_path) -> None:
    one = _train(tmp_path / "one", 50, 1)
    two = _train(tmp_path / "two", 40, 2)
    two = _train(tmp_path / "two", 50, 2, resume=str(tmp_path / "two" / "checkpoint.pt"))  # resumed at step 40
    assert [r["step"] for r in one] == [r["step"] for r in two] == list(range(1, 51))
    for a, b in zip(one, two, strict=True):  # tiny config: log_every 1
        assert abs(a["loss"] - b["loss"]) <= 0.01 * abs(a["loss"]), (a, b)
    assert abs(one[-1]["loss"] - two[-1]["loss"]) <= 1e-3 * abs(one[-1]["loss"])
    c1 = torch.load(tmp_path / "one" / "checkpoint.pt", weights_only=False)
    c2 = torch.load(tmp_path / "two" / "checkpoint.pt", weights_only=False)
    assert set(c1) == set(c2) and c1["step"] == c2["step"] == 50
    assert {k: v.shape for k, v in c1["model"].items()} == {k: v.shape for k, v in c2["model"].items()}
    assert c1["config"] == c2["config"]
    diff = max(float((c1["model"][k] - c2["model"][k]).abs().max()) for k in c1["model"])
    assert diff < 1e-3, diff


def test_a_batch_that_does_not_split_is_refused(tmp_path) -> None:
    cmd = [sys.executable, "-m", "genie4d_core.cli", "train", "semantic4d", "--config", "tiny", "--steps", "2",
           "--batch", "3", "--out", str(tmp_path / "x"), "--quiet", "--nproc", "2"]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=240)
    assert p.returncode != 0 and "does not split over 2 processes" in p.stdout + p.stderr
