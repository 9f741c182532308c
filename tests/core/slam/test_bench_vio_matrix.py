"""benchmarks/bench_vio_matrix.py: the per-run targets, and one short run end to end (files, tables, figure)."""
from __future__ import annotations

import json
from pathlib import Path

import pytest
from slam_helpers import load_benchmark

ROOT = Path(__file__).resolve().parents[3]


def _bench():
    return load_benchmark("bench_vio_matrix")


def test_targets_per_run():
    b = _bench()
    good = {"slow": False, "preset": "euroc", "ate_rmse_se3_m": 0.03, "sim3_scale": 1.01, "lost_segments": 0,
            "optimiser_failures": 0, "first_metric_pose_s": 1.0, "first_pose_error_m": 0.02}
    assert b.passes(good)
    assert not b.passes({**good, "lost_segments": 1})
    assert not b.passes({**good, "ate_rmse_se3_m": 0.07})
    assert b.passes({**good, "ate_rmse_se3_m": 0.07, "slow": True, "sim3_scale": 1.04})  # the slow-motion bound
    assert not b.passes({**good, "sim3_scale": 1.03})
    assert not b.passes({**good, "preset": "tum-dynamic", "first_metric_pose_s": 3.0})  # hand-held: 2 s
    assert b.passes({**good, "first_metric_pose_s": 3.0})  # euroc: 5 s
    assert not b.passes({**good, "ate_rmse_se3_m": None})  # a run that never tracked
    assert b._seeds("0-2,7") == [0, 1, 2, 7]


def test_one_short_run_end_to_end(tmp_path):
    b = _bench()
    if not (b.TESTDATA / "freiburg1_xyz-groundtruth.txt").exists():
        pytest.skip("evo's test data is fetched by make setup")
    rc = b.main(["--motions", "fr1_xyz", "--presets", "tum-dynamic", "--placement", "raw", "--dev-seeds", "0",
                 "--heldout-seeds", "100", "--max-duration", "5", "--out", str(tmp_path)])
    assert rc == 0
    out = json.loads((tmp_path / "vio_matrix.json").read_text())
    assert [r["split"] for r in out["runs"]] == ["dev", "held-out"]
    assert all(r["duration_s"] == 5.0 and r["lost_segments"] == 0 for r in out["runs"])
    assert {s["split"] for s in out["summary"]} == {"dev", "held-out"}
    md = (tmp_path / "vio_matrix.md").read_text()
    assert "fr1_xyz/tum-dynamic/raw | held-out | 100 |" in md
    assert (tmp_path / "vio_matrix.png").stat().st_size > 5_000
    assert b.main(["--motions", "KITTI_00", "--out", str(tmp_path)]) == 2
