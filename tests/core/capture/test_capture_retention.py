"""Retention deletes old and over-budget recordings, oldest first, and nothing else."""
from __future__ import annotations

import os

import pytest

from genie4d_core.capture.config import RetentionPolicy
from genie4d_core.capture.retention import apply_retention
from genie4d_core.errors import ConfigError

NOW = 1_800_000_000.0


def make(tmp_path, name: str, size: int, age_s: float):
    p = tmp_path / name
    p.write_bytes(b"x" * size)
    os.utime(p, (NOW - age_s, NOW - age_s))
    return p


def test_age_and_size_limits_oldest_first(tmp_path) -> None:
    old = make(tmp_path, "capture_a_s1.mcap", 100, 10_000)
    mid1 = make(tmp_path, "capture_b_s2.mcap", 400, 500)
    mid2 = make(tmp_path, "capture_c_s3.mcap", 400, 300)
    new = make(tmp_path, "capture_d_s4.mcap", 400, 10)
    other = make(tmp_path, "notes.mcap", 10_000, 99_999)  # not ours: never touched
    other2 = make(tmp_path, "capture_old.txt", 10, 99_999)
    (tmp_path / "capture_dir.mcap").mkdir()
    res = apply_retention(tmp_path, RetentionPolicy(max_age_s=3600, max_total_bytes=900), now=NOW)
    assert res.deleted == [old, mid1]  # too old, then the oldest until 800 <= 900
    assert sorted(res.kept) == [mid2, new] and res.total_bytes_after == 800
    assert other.exists() and other2.exists() and (tmp_path / "capture_dir.mcap").is_dir()


def test_protected_and_unlimited(tmp_path) -> None:
    a = make(tmp_path, "capture_a.mcap", 500, 10_000)
    b = make(tmp_path, "capture_b.mcap", 500, 10)
    res = apply_retention(tmp_path, RetentionPolicy(max_age_s=60, max_total_bytes=100), now=NOW, protect={a})
    assert res.deleted == [b] and a.exists()  # the open recording survives even though it breaks both limits
    assert apply_retention(tmp_path, RetentionPolicy(None, None), now=NOW).deleted == []
    assert apply_retention(tmp_path / "missing", RetentionPolicy(), now=NOW).deleted == []


def test_exact_budget_keeps_everything(tmp_path) -> None:
    make(tmp_path, "capture_a.mcap", 300, 20)
    make(tmp_path, "capture_b.mcap", 300, 10)
    assert apply_retention(tmp_path, RetentionPolicy(max_age_s=None, max_total_bytes=600), now=NOW).deleted == []


def test_policy_validation() -> None:
    with pytest.raises(ConfigError, match="max_age_s"):
        RetentionPolicy(max_age_s=0)
    with pytest.raises(ConfigError, match="max_total_bytes"):
        RetentionPolicy(max_total_bytes=-1)
