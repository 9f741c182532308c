"""Loop closure along the recorded motions that revisit places (EuRoC V1_02 crosses one room again and again, TUM
fr2_desk circles one desk), replayed as the VIO matrix replays them (``bench_vio_matrix.py``: same rendering, same
seeds; fr2_desk over the whole file, :data:`DURATION_S`), with ``genie4d eval vio --loop-closure``'s scoring:

    .venv/bin/python benchmarks/bench_loop_closure.py --jobs 2 --out benchmarks/results/loop_closure

Per run: the odometry's ATE SE(3), the optimised trajectory's, their ratio, loops accepted, false loops (relative
pose off the ground truth's by > 0.3 m or 5 deg) and the loop closure's time per keyframe. Targets: optimised ATE <=
0.6 x the odometry's (median over the held-out seeds of each configuration), 0 false loops anywhere. The settings
(``genie4d_core.config.loop_closure``) were chosen on dev seeds 0-4 of V1_02/euroc/raw; held-out seeds 100-109 are
reported apart. Writes ``loop_closure.json`` (every run, summaries, targets) and ``loop_closure.md``.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import bench_vio_matrix as matrix

TARGETS = {"ate_ratio_median": 0.6, "false_loops": 0}
MOTIONS = {"V1_02": ("euroc",), "fr2_desk": ("tum-dynamic", "phone"), "circuit": ("euroc",)}
"""``circuit``: the synthetic 5-minute run of three laps around the street (``--motions circuit --placement raw``;
not in the default list: about 5 minutes of rendering per run)."""
DEFAULT_MOTIONS = ("V1_02", "fr2_desk")
DURATION_S = {"fr2_desk": float("inf")}
"""Motions replayed longer than in the VIO matrix: fr2_desk's first 60 s never come back within 0.5 m and 20 deg of
a pose held 10 s before; the whole file (99 s) returns to its start after about 85 s."""


def summarise(rows: list[dict]) -> list[dict]:
    groups: dict[tuple[str, str], list[dict]] = {}
    for r in rows:
        groups.setdefault((matrix.config_key(r), r["split"]), []).append(r)
    out = []
    for (key, split), rs in sorted(groups.items()):
        ok = [r for r in rs if r.get("ate_rmse_se3_m") and r.get("ate_rmse_se3_m_odometry")]
        ratio = [r["ate_rmse_se3_m"] / r["ate_rmse_se3_m_odometry"] for r in ok]
        out.append({"configuration": key, "split": split, "runs": len(rs),
                    "odometry_ate_median_m":
                        float(np.median([r["ate_rmse_se3_m_odometry"] for r in ok])) if ok else None,
                    "optimised_ate_median_m": float(np.median([r["ate_rmse_se3_m"] for r in ok])) if ok else None,
                    "ate_ratio_median": float(np.median(ratio)) if ratio else None,
                    "loops": int(sum(r.get("loop_closures") or 0 for r in rs)),
                    "runs_with_loops": int(sum(bool(r.get("loop_closures")) for r in rs)),
                    "false_loops": int(sum(r.get("false_loops") or 0 for r in rs)),
                    "loop_ms_per_keyframe_median": float(np.median([r["loop_ms_per_keyframe"] for r in rs
                                                                   if r.get("loop_ms_per_keyframe")]))
                    if any(r.get("loop_ms_per_keyframe") for r in rs) else None})
    return out


def markdown(rows: list[dict], summary: list[dict], meta: dict) -> str:
    f = matrix._f
    lines = [f"# Loop closure along recorded motions\n\n`{meta['command']}` on {meta['machine']}, {meta['jobs']} "
             f"run(s) at a time. Targets: optimised ATE <= {TARGETS['ate_ratio_median']} x the odometry's (median "
             "of the held-out seeds), 0 false loops.\n",
             "| configuration | split | runs | odometry ATE median [m] | optimised ATE median [m] | ratio median | "
             "loops | runs with loops | false loops | ms per keyframe |", "|---|---|---|---|---|---|---|---|---|---|"]
    for s in summary:
        lines.append(f"| {s['configuration']} | {s['split']} | {s['runs']} | {f(s['odometry_ate_median_m'], '.4f')} | "
                     f"{f(s['optimised_ate_median_m'], '.4f')} | {f(s['ate_ratio_median'], '.2f')} | {s['loops']} | "
                     f"{s['runs_with_loops']} | {s['false_loops']} | {f(s['loop_ms_per_keyframe_median'], '.0f')} |")
    lines += ["\n## Per run\n", "| configuration | split | seed | replayed [s] | odometry ATE [m] | "
              "optimised ATE [m] | loops | false loops | lost |", "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {matrix.config_key(r)} | {r['split']} | {r['seed']} | {f(r.get('duration_s'), '.0f')} | "
                     f"{f(r.get('ate_rmse_se3_m_odometry'), '.4f')} | {f(r.get('ate_rmse_se3_m'), '.4f')} | "
                     f"{r.get('loop_closures', '-')} | {r.get('false_loops', '-')} | {r.get('lost_segments', '-')} |"
                     + (f" {r['error']}" if "error" in r else ""))
    return "\n".join(lines) + "\n"


def plan(motions: Sequence[str], placements: Sequence[bool], dev: Sequence[int], heldout: Sequence[int],
         max_duration_s: float | None = None) -> list[matrix.Run]:
    """The runs: the VIO matrix's for each motion and its presets, with loop closure, at :data:`DURATION_S`."""
    runs = []
    for motion in motions:
        runs += matrix.plan([motion], list(MOTIONS.get(motion, ())), placements, dev, heldout, max_duration_s)
    return [replace(r, loop_closure=True, duration_s=DURATION_S.get(r.motion)) for r in runs]


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dev-seeds", default="0-4")
    ap.add_argument("--heldout-seeds", default="100-109")
    ap.add_argument("--placement", choices=("both", "raw", "placed"), default="both")
    ap.add_argument("--motions", default=",".join(DEFAULT_MOTIONS))
    ap.add_argument("--jobs", type=int, default=1)
    ap.add_argument("--max-duration", type=float, help="cap every run at this many seconds (smoke tests)")
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/loop_closure"))
    args = ap.parse_args(argv)
    if not (matrix.TESTDATA / matrix.MOTIONS[0].file).exists():
        print(f"bench_loop_closure: {matrix.TESTDATA} is missing; run `make setup`", file=sys.stderr)
        return 2
    placements = {"both": (False, True), "raw": (False,), "placed": (True,)}[args.placement]
    runs = plan(args.motions.split(","), placements, matrix._seeds(args.dev_seeds), matrix._seeds(args.heldout_seeds),
                args.max_duration)
    if not runs:
        print(f"bench_loop_closure: nothing to run (motions: {list(MOTIONS)})", file=sys.stderr)
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    rows = []
    for i, row in enumerate(matrix.run_all(matrix.one_run, runs, args.jobs), 1):
        rows.append(row)
        print(f"[{i}/{len(runs)} {time.perf_counter() - t0:6.0f} s] {matrix.config_key(row)} seed {row['seed']:>3} "
              f"({row['split']}): odometry {matrix._f(row.get('ate_rmse_se3_m_odometry'), '.4f')} m -> "
              f"{matrix._f(row.get('ate_rmse_se3_m'), '.4f')} m, loops {row.get('loop_closures')}, "
              f"false {row.get('false_loops')}" + (f"  {row['error']}" if "error" in row else ""), flush=True)
    summary = summarise(rows)
    meta = {"command": "benchmarks/bench_loop_closure.py " + " ".join(argv if argv is not None else sys.argv[1:]),
            "machine": f"{platform.machine()}, {os.cpu_count()} cores", "jobs": args.jobs,
            "wall_s": time.perf_counter() - t0}
    held = [s for s in summary if s["split"] == "held-out"]
    overall = {"false_loops": int(sum(r.get("false_loops") or 0 for r in rows)),
               "held_out_ratio_median_max": max((s["ate_ratio_median"] for s in held
                                                 if s["ate_ratio_median"] is not None), default=None)}
    (args.out / "loop_closure.json").write_text(json.dumps({**meta, "targets": TARGETS, "overall": overall,
                                                            "summary": summary, "runs": rows}, indent=2, default=str))
    (args.out / "loop_closure.md").write_text(markdown(rows, summary, meta))
    print(f"false loops {overall['false_loops']}; worst held-out configuration ratio "
          f"{matrix._f(overall['held_out_ratio_median_max'], '.2f')}; wrote {args.out / 'loop_closure.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
