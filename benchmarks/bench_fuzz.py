"""Full fuzzing run (hypothesis): 10 000+ cases over the capture protocol (the strict parser and a live capture
server) and 10 000+ over our readers (mutated MCAP, ROS 1 bag and EuRoC ASL folders) and our sensor_msgs
conversions (Image, PointCloud2, CameraInfo, Imu). The targets are those of ``tests/faults/fuzz_targets.py``; the
default test suite runs a few hundred cases of each, this script the full counts.

Per target it counts cases, ok, clear errors (documented exceptions), crashes (anything else; target 0) and hangs
(a case over ``--hang-s``; target 0), the time, the slowest case and the first failing inputs. Prints a table and
saves JSON to ``out/bench_fuzz/fuzz.json``. Usage: ``python benchmarks/bench_fuzz.py [--scale 1.0] [--seed 0]``
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import time
from dataclasses import asdict
from datetime import datetime, timezone
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
os.environ.setdefault("OPENCV_LOG_LEVEL", "ERROR")  # the ASL reader's imread of a mangled file name warns
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "tests" / "faults"))

import fuzz_targets  # noqa: E402

# cases per target at --scale 1: protocol 12 000, readers 14 000
CASES = {"protocol_parser": 10_000, "live_capture_server": 2_000, "decode_image": 3_000, "ros_image_msg": 2_000,
         "ros_pointcloud2": 3_000, "ros_camera_info": 1_500, "ros_imu_msg": 1_500, "mutated_bags": 3_000}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scale", type=float, default=1.0, help="multiply every target's case count")
    ap.add_argument("--seed", type=int, default=0, help="derandomised run (same cases each time); -1 = random")
    ap.add_argument("--hang-s", type=float, default=5.0, help="a case running longer than this is a hang [s]")
    ap.add_argument("--only", help="comma-separated target names")
    ap.add_argument("--out", default=str(REPO / "out" / "bench_fuzz"))
    args = ap.parse_args()
    logging.basicConfig(level=logging.ERROR)  # readers log every counted drop at WARNING: thousands here
    for name in ("genie4d", "genie4d.capture", "websockets"):
        logging.getLogger(name).setLevel(logging.ERROR)
    wanted = set(args.only.split(",")) if args.only else None
    results = []
    t0 = time.perf_counter()
    for target in fuzz_targets.targets():
        if wanted and target.name not in wanted:
            continue
        n = max(1, round(CASES[target.name] * args.scale))
        r = fuzz_targets.run_target(target, n, hang_s=args.hang_s, seed=None if args.seed < 0 else args.seed)
        results.append(r)
        print(f"{r.group:9s} {r.name:20s} cases {r.cases:6d}  ok {r.ok:6d}  clear errors {r.clear_errors:6d}  "
              f"crashes {r.crashes:4d}  hangs {r.hangs:3d}  {r.time_s:7.1f} s  slowest {r.slowest_case_s:.3f} s",
              flush=True)
        for ex in r.examples[:3]:
            print(f"    {ex['type']}: {ex['message'][:160]}  <- {ex['input'][:120]}", flush=True)
    groups = {}
    for g in sorted({r.group for r in results}):
        rs = [r for r in results if r.group == g]
        groups[g] = {k: sum(getattr(r, k) for r in rs) for k in ("cases", "ok", "clear_errors", "crashes", "hangs")}
        groups[g]["time_s"] = round(sum(r.time_s for r in rs), 1)
    result = {"started_utc": datetime.now(timezone.utc).isoformat(timespec="seconds"),
              "command": " ".join(["python benchmarks/bench_fuzz.py", *sys.argv[1:]]),
              "engine": "hypothesis (generation phase only, no shrinking, no example database)",
              "seed": args.seed, "hang_s": args.hang_s, "wall_s": round(time.perf_counter() - t0, 1),
              "machine": f"{os.cpu_count()}-core CPU, shared with other jobs",
              "groups": groups, "targets": [asdict(r) for r in results]}
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "fuzz.json").write_text(json.dumps(result, indent=2))
    for g, v in groups.items():
        print(f"{g}: {v['cases']} cases, {v['crashes']} crashes, {v['hangs']} hangs, {v['time_s']} s")
    print(f"saved {out / 'fuzz.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
