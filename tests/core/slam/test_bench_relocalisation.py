"""benchmarks/bench_relocalisation.py: the database timing, the summary and table on hand-made rows, and the CLI's
refusals (the runs themselves take minutes: `genie4d eval vio --blackout/--save-map/--load-map` is tested in
test_slam_eval_cli.py through the same evaluate_odometry)."""
from __future__ import annotations

from pathlib import Path

from slam_helpers import load_benchmark

ROOT = Path(__file__).resolve().parents[3]


def _bench():
    return load_benchmark("bench_relocalisation")


def test_database_timing_summary_and_table(tmp_path):
    b = _bench()
    db = b.database_timing(sizes=(10, 200), per_image=50)
    assert [d["keyframes"] for d in db] == [10, 200] and all(d["query_ms"] > 0 for d in db)
    rows = [{"kind": "blackout 3 s", "seed": 0, "split": "dev", "passes": True, "lost_segments": 0, "frames": 1,
             "rejoined_after_s": None, "error_after_median_m": 0.05, "false_loops": 0, "ate_rmse_se3_m": 0.03,
             "ate_rmse_se3_m_odometry": 0.04},
            {"kind": "saved map", "seed": 100, "split": "held-out", "passes": False, "localised": True,
             "localised_after_s": 12.0, "error_p95_m": 0.2, "false_loops": 0, "lost_segments": 0}]
    summary = b.summarise(rows)
    assert [(s["kind"], s["split"], s["passing"]) for s in summary] == [("blackout 3 s", "dev", 1),
                                                                        ("saved map", "held-out", 0)]
    assert summary[1]["localised_after_s_median"] == 12.0 and summary[0]["runs_that_lost_track"] == 0
    md = b.markdown(rows, summary, db, {"command": "x", "machine": "m", "wall_s": 1.0})
    assert "| saved map | held-out | 0/1 |" in md and "| 200 |" in md
    assert b.main(["--kinds", "teleport", "--out", str(tmp_path)]) == 2
