"""Relocalisation and saved maps along EuRoC V1_02 (placed in the street, as the VIO matrix renders it), scored as
``genie4d eval vio --blackout / --save-map / --load-map`` score them:

    .venv/bin/python benchmarks/bench_relocalisation.py --jobs 2 --out benchmarks/results/relocalisation

Three kinds of run per seed:
- ``blackout 3 s``: the camera's images are dropped for 3 s from 20 s (the IMU goes on), 40 s in all. Target: one
  frame at the end, and when the VIO lost track, re-joined within 5 s of the images' return.
- ``blackout 6 s``: the same for 6 s (beyond what the VIO bridges with the IMU): the VIO re-initialises and the new
  segment must re-join the map without guidance (reported, no target of its own).
- ``saved map``: a first run over the first 30 s saves its place map; a second run over 60 s, through the same room
  with other sensor noise (``--sensor-seed`` = seed + 1000), loads it. Target: localised within 10 s, live position
  error (the map's stored alignment to the ground truth, no new alignment) <= 0.1 m at the 95th percentile.

Plus the keyframe database's query time as it grows to 10 000 keyframes (bags of words drawn like real ones).
The settings were chosen on dev seeds 0-2; held-out seeds 100-104 are reported apart. Writes
``relocalisation.json`` and ``relocalisation.md``.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import bench_vio_matrix as matrix

TARGETS = {"rejoin_within_s": 5.0, "frames_at_end": 1, "localised_within_s": 10.0, "localisation_error_p95_m": 0.1,
           "false_loops": 0}
MOTION = "V1_02"
PRESET = "euroc"


@dataclass(frozen=True)
class Job:
    kind: str  # "blackout 3 s" | "blackout 6 s" | "saved map"
    seed: int
    split: str


def _inputs(seed: int, duration_s: float, sensor_seed: int | None = None):
    from genie4d_core.synth.inputs import synthetic_odometry_inputs
    from genie4d_core.synth.recorded import recorded_trajectory

    motion = next(m for m in matrix.MOTIONS if m.name == MOTION)
    traj = recorded_trajectory(matrix.TESTDATA / motion.file, PRESET, camera_of=PRESET)
    return synthetic_odometry_inputs(PRESET, seed, min(duration_s, float(traj.duration_s)), traj, sensor_seed)


def one_job(job: Job) -> dict:
    from genie4d_core.config.loop_closure import LoopClosureConfig
    from genie4d_core.slam.evaluate import evaluate_odometry

    row = {"kind": job.kind, "seed": job.seed, "split": job.split}
    try:
        if job.kind.startswith("blackout"):
            length = float(job.kind.split()[1])
            inp = _inputs(job.seed, 40.0)
            v = evaluate_odometry(lambda: inp.samples, inp.camera, inp.imu_noise, inp.gt, inp.duration_s,
                                  baselines=False, loop_closure=LoopClosureConfig(), blackout_s=(20.0, length))["vio"]
            b = v["blackout"]
            row.update(ate_rmse_se3_m=v["ate_rmse_se3_m"], ate_rmse_se3_m_odometry=v["ate_rmse_se3_m_odometry"],
                       lost_segments=v["lost_segments"], loop_closures=v["loop_closures"],
                       false_loops=v["false_loops"], frames=b["frames"], rejoined=b["rejoined"],
                       rejoined_after_s=b["rejoined_after_s"],
                       error_after_median_m=(b["error_after_m"] or {}).get("median"),
                       error_after_max_m=(b["error_after_m"] or {}).get("max"))
            row["passes"] = bool(b["frames"] == 1 and (v["lost_segments"] == 0 or (
                b["rejoined_after_s"] is not None and b["rejoined_after_s"] <= TARGETS["rejoin_within_s"])))
        else:
            with tempfile.TemporaryDirectory() as tmp:
                first = _inputs(job.seed, 30.0)
                v1 = evaluate_odometry(lambda: first.samples, first.camera, first.imu_noise, first.gt,
                                       first.duration_s, baselines=False, loop_closure=LoopClosureConfig(),
                                       save_map=Path(tmp) / "map")["vio"]
                second = _inputs(job.seed, 60.0, sensor_seed=job.seed + 1000)
                v2 = evaluate_odometry(lambda: second.samples, second.camera, second.imu_noise, second.gt,
                                       second.duration_s, baselines=False, loop_closure=LoopClosureConfig(),
                                       load_map=Path(tmp) / "map")["vio"]
            lo = v2["localisation"]
            err = lo["error_m"] or {}
            row.update(map_ate_rmse_se3_m=v1["ate_rmse_se3_m"], map_keyframes=lo["map_keyframes"],
                       localised=lo["localised"], localised_after_s=lo["localised_after_s"],
                       error_median_m=err.get("median"), error_p95_m=err.get("p95"), error_max_m=err.get("max"),
                       lost_segments=v2["lost_segments"], false_loops=v1["false_loops"] + v2["false_loops"],
                       ate_rmse_se3_m=v2["ate_rmse_se3_m"])
            row["passes"] = bool(lo["localised"] and lo["localised_after_s"] <= TARGETS["localised_within_s"]
                                 and err.get("p95") is not None
                                 and err["p95"] <= TARGETS["localisation_error_p95_m"])
    except Exception as exc:  # a crash is a result, not the end of the benchmark
        row.update(error=f"{type(exc).__name__}: {exc}", passes=False)
    return row


def database_timing(sizes=(100, 1000, 10_000), words: int = 1024, per_image: int = 250, seed: int = 0) -> list[dict]:
    """Query time of the inverted file (top 3) as it grows: bags of ``per_image`` words drawn with a Zipf-like
    frequency (a few common words, many rare ones), as real images give."""
    from genie4d_core.slam.loop.database import PlaceDatabase

    rng = np.random.default_rng(seed)
    p = 1.0 / np.arange(1, words + 1) ** 0.8
    p /= p.sum()

    def bag():
        w = np.unique(rng.choice(words, per_image, p=p))
        x = rng.random(len(w))
        return w.astype(np.int64), x / x.sum()

    db, out, n = PlaceDatabase(words), [], 0
    for size in sizes:
        while n < size:
            db.add(n, bag())
            n += 1
        queries = [bag() for _ in range(50)]
        t0 = time.perf_counter()
        for q in queries:
            db.query(q, max_key=n - 1, top=3)
        out.append({"keyframes": size, "query_ms": 1e3 * (time.perf_counter() - t0) / len(queries)})
    return out


def summarise(rows: list[dict]) -> list[dict]:
    out = []
    for kind in dict.fromkeys(r["kind"] for r in rows):
        for split in ("dev", "held-out"):
            rs = [r for r in rows if r["kind"] == kind and r["split"] == split]
            if not rs:
                continue
            s = {"kind": kind, "split": split, "runs": len(rs), "passing": sum(bool(r.get("passes")) for r in rs),
                 "false_loops": int(sum(r.get("false_loops") or 0 for r in rs))}
            for key in ("rejoined_after_s", "error_after_median_m", "localised_after_s", "error_p95_m",
                        "ate_rmse_se3_m", "ate_rmse_se3_m_odometry"):
                vals = [r[key] for r in rs if r.get(key) is not None]
                if any(key in r for r in rs):
                    s[f"{key}_median"] = float(np.median(vals)) if vals else None
                    s[f"{key}_max"] = float(np.max(vals)) if vals else None
            if any("lost_segments" in r for r in rs):
                s["runs_that_lost_track"] = sum(bool(r.get("lost_segments")) for r in rs)
            out.append(s)
    return out


def markdown(rows: list[dict], summary: list[dict], db: list[dict], meta: dict) -> str:
    f = matrix._f
    lines = ["# Relocalisation and saved maps", "",
             f"`{meta['command']}` on {meta['machine']} ({meta['wall_s']:.0f} s). Motion: EuRoC V1_02 in the euroc "
             "preset's street. Settings chosen on dev seeds; held-out seeds reported apart.", "",
             "| run | split | passing | lost track | re-joined after [s] (median / max) | live error after [m] "
             "(median / max) | localised after [s] (median / max) | live error p95 [m] (median / max) | ATE [m] "
             "(optimised / odometry, median) | false loops |", "|---|---|---|---|---|---|---|---|---|---|"]
    for s in summary:
        lines.append(
            f"| {s['kind']} | {s['split']} | {s['passing']}/{s['runs']} | {s.get('runs_that_lost_track', '-')} | "
            f"{f(s.get('rejoined_after_s_median'), '.1f')} / {f(s.get('rejoined_after_s_max'), '.1f')} | "
            f"{f(s.get('error_after_median_m_median'))} / {f(s.get('error_after_median_m_max'))} | "
            f"{f(s.get('localised_after_s_median'), '.1f')} / {f(s.get('localised_after_s_max'), '.1f')} | "
            f"{f(s.get('error_p95_m_median'))} / {f(s.get('error_p95_m_max'))} | "
            f"{f(s.get('ate_rmse_se3_m_median'))} / {f(s.get('ate_rmse_se3_m_odometry_median'))} | "
            f"{s['false_loops']} |")
    lines += ["", "Targets: " + ", ".join(f"{k} {v}" for k, v in TARGETS.items()) + ". A blackout run passes with one "
              "frame at the end and, when the VIO lost track, a re-join within 5 s; a saved-map run passes when it "
              "localises within 10 s with a live error p95 <= 0.1 m.", "",
              "Keyframe database (top-3 query over the inverted file):", "", "| keyframes | query [ms] |", "|---|---|"]
    lines += [f"| {d['keyframes']} | {d['query_ms']:.2f} |" for d in db]
    lines += ["", "Every run:", "", "| run | seed | split | passes | lost | re-joined after [s] | localised after [s] "
              "| live error [m] | ATE [m] |", "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        err = r.get("error_after_median_m", r.get("error_p95_m"))
        lines.append(f"| {r['kind']} | {r['seed']} | {r['split']} | {'yes' if r.get('passes') else 'no'} | "
                     f"{r.get('lost_segments', '-')} | {f(r.get('rejoined_after_s'), '.1f')} | "
                     f"{f(r.get('localised_after_s'), '.1f')} | {f(err)} | {f(r.get('ate_rmse_se3_m'))} |"
                     + (f" {r['error']}" if "error" in r else ""))
    return "\n".join(lines) + "\n"


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dev-seeds", default="0-2")
    ap.add_argument("--heldout-seeds", default="100-104")
    ap.add_argument("--kinds", default="blackout 3 s,blackout 6 s,saved map")
    ap.add_argument("--jobs", type=int, default=1)
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/relocalisation"))
    args = ap.parse_args(argv)
    if not (matrix.TESTDATA / matrix.MOTIONS[0].file).exists():
        print(f"bench_relocalisation: {matrix.TESTDATA} is missing; run `make setup`", file=sys.stderr)
        return 2
    kinds = [k.strip() for k in args.kinds.split(",") if k.strip()]
    for k in kinds:
        if k not in ("blackout 3 s", "blackout 6 s", "saved map"):
            print(f"bench_relocalisation: unknown kind {k!r}", file=sys.stderr)
            return 2
    jobs = [Job(k, s, split) for split, seeds in (("dev", matrix._seeds(args.dev_seeds)),
                                                  ("held-out", matrix._seeds(args.heldout_seeds)))
            for s in seeds for k in kinds]
    args.out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    rows = []
    for i, row in enumerate(matrix.run_all(one_job, jobs, args.jobs), 1):
        rows.append(row)
        print(f"[{i}/{len(jobs)} {time.perf_counter() - t0:6.0f} s] {row['kind']} seed {row['seed']} "
              f"({row['split']}): {'pass' if row.get('passes') else 'FAIL'} "
              + json.dumps({k: v for k, v in row.items() if k not in ("kind", "seed", "split", "passes")},
                           default=lambda x: round(x, 3) if isinstance(x, float) else str(x)), flush=True)
    db = database_timing()
    summary = summarise(rows)
    meta = {"command": "benchmarks/bench_relocalisation.py " + " ".join(argv if argv is not None else sys.argv[1:]),
            "machine": f"{platform.machine()}, {os.cpu_count()} cores", "jobs": args.jobs,
            "wall_s": time.perf_counter() - t0}
    (args.out / "relocalisation.json").write_text(json.dumps(
        {**meta, "targets": TARGETS, "summary": summary, "database": db, "runs": rows}, indent=2, default=str))
    (args.out / "relocalisation.md").write_text(markdown(rows, summary, db, meta))
    print(f"database query at {db[-1]['keyframes']} keyframes: {db[-1]['query_ms']:.2f} ms; wrote "
          f"{args.out / 'relocalisation.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
