"""benchmarks/bench_loop_closure.py: one short run per split end to end (rows with both ATEs, summary, table)."""
from __future__ import annotations

import json
from pathlib import Path

import pytest
from slam_helpers import load_benchmark

ROOT = Path(__file__).resolve().parents[3]


def _bench():
    return load_benchmark("bench_loop_closure")


def test_one_short_run_per_split(tmp_path):
    b = _bench()
    if not (b.matrix.TESTDATA / "V102_groundtruth.csv").exists():
        pytest.skip("evo's test data is fetched by make setup")
    rc = b.main(["--motions", "V1_02", "--placement", "raw", "--dev-seeds", "0", "--heldout-seeds", "100",
                 "--max-duration", "12", "--out", str(tmp_path)])
    assert rc == 0
    out = json.loads((tmp_path / "loop_closure.json").read_text())
    assert [r["split"] for r in out["runs"]] == ["dev", "held-out"]
    for r in out["runs"]:
        assert r["ate_rmse_se3_m_odometry"] is not None and r["ate_rmse_se3_m"] is not None
        assert r["false_loops"] == 0 and r["loop_ms_per_keyframe"] > 0
    assert {s["split"] for s in out["summary"]} == {"dev", "held-out"} and out["overall"]["false_loops"] == 0
    assert "V1_02/euroc/raw | held-out | 100 |" in (tmp_path / "loop_closure.md").read_text()
    assert b.main(["--motions", "KITTI_00", "--out", str(tmp_path)]) == 2


def test_plan_replays_fr2_desk_whole_and_v1_02_as_the_matrix_does():
    b = _bench()
    runs = b.plan(["V1_02", "fr2_desk"], (False,), [0], [100])
    assert all(r.loop_closure for r in runs)
    assert {(r.motion, r.preset, r.split) for r in runs} == {
        ("V1_02", "euroc", "dev"), ("V1_02", "euroc", "held-out"), ("fr2_desk", "tum-dynamic", "dev"),
        ("fr2_desk", "tum-dynamic", "held-out"), ("fr2_desk", "phone", "dev"), ("fr2_desk", "phone", "held-out")}
    assert {r.duration_s for r in runs if r.motion == "V1_02"} == {None}
    assert {r.duration_s for r in runs if r.motion == "fr2_desk"} == {float("inf")}
