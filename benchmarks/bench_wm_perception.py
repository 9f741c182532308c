"""The world model on the semantic-4D runner's output vs on ground-truth object points (held-out synthetic worlds).

Renders each held-out tum-dynamic sequence, runs the shipped semantic-4D runner on a frame every world-model step
(ground-truth camera poses and depth stand in for the VIO and an RGB-D camera), feeds the labelled surface of each
keyframe to the shipped world model exactly as the ``world_model`` node does, and scores the inferred codes against
the true actions of the associated objects (``genie4d_core.worldmodel.perception_eval``).

    .venv/bin/python benchmarks/bench_wm_perception.py [--seeds 1000 1001 1002 1003] [--duration-s 60]
        [--max-points 76800] [--no-depth] [--out benchmarks/results/world_model_perception]
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[1000, 1001, 1002, 1003])
    ap.add_argument("--duration-s", type=float, default=60.0)
    ap.add_argument("--max-points", type=int, default=76800,
                    help="points the semantic-4D runner samples per reference (76800: every pixel of 4 slices)")
    ap.add_argument("--no-depth", action="store_true", help="no ground-truth depth: the runner's VIO-baseline scale")
    ap.add_argument("--checkpoint", help="world-model checkpoint (default: the shipped one)")
    ap.add_argument("--out", default="benchmarks/results/world_model_perception")
    a = ap.parse_args()
    from genie4d_core.worldmodel.perception_eval import PerceptionEvalConfig, evaluate_on_perception, summary_line

    cfg = PerceptionEvalConfig(seeds=tuple(a.seeds), duration_s=a.duration_s, max_points=a.max_points,
                               use_depth=not a.no_depth)
    t0 = time.perf_counter()
    res = evaluate_on_perception(a.checkpoint, cfg, progress=True)
    res["wall_s"] = time.perf_counter() - t0
    for name in ("ground_truth_points", "perception"):
        print(summary_line(name, res[name]))
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "bench_wm_perception.json").write_text(json.dumps(res, indent=1))
    print(f"wrote {out / 'bench_wm_perception.json'} ({res['wall_s']:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
