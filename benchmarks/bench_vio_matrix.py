"""VIO along real recorded motions: every motion-capture trajectory available offline (evo's test data) x the sensor
presets that fit it x with and without ``--place-in-scene`` x many seeds, scored as ``genie4d eval vio`` scores.

    .venv/bin/python benchmarks/bench_vio_matrix.py --jobs 2 --out benchmarks/results/vio_matrix

Settings are chosen on the development seeds (0-9 by default); the held-out seeds (100-109) are reported apart.
Per run: ATE SE(3)/Sim(3), Sim(3) scale, lost segments, optimiser failures, time from the first image to the first
metric pose, the first pose's error after alignment, the largest pose jump and the real-time factor (sequence length
over the VIO's own wall time, rendering excluded). Writes ``vio_matrix.json`` (every run, the summaries, the
targets), ``vio_matrix.md`` (the tables) and ``vio_matrix.png`` (ATE per configuration and split).

Motions: EuRoC V1_02 (a MAV in a room, the full body state at 200 Hz), TUM fr1_xyz (hand-held, 30 s) and TUM fr2_desk
(slow hand-held circling of a desk; its ground truth has 1.9, 2.2 and 12 s gaps between 25 and 44 s, which the
recorded-motion spline bridges smoothly). KITTI 00 and the georeferenced file are not replayed: a car covers ~500 m in
60 s, beyond the synthetic street, and the georeferenced track has no orientation a camera could follow.
With ``--jobs 2`` two runs share the two cores, one each (spawned workers, OpenCV and BLAS limited to one thread
each); ``--jobs 1`` runs in this process with the libraries' own threading.
"""
from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import platform
import sys
import time
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
TESTDATA = ROOT / "build" / "evo_testdata"


@dataclass(frozen=True)
class Motion:
    name: str
    file: str
    presets: tuple[str, ...]
    duration_s: float
    slow: bool = False
    """Slow, low-excitation motion (fr2_desk-like): the looser target applies."""


MOTIONS = (
    Motion("V1_02", "V102_groundtruth.csv", ("euroc",), 60.0),
    Motion("fr1_xyz", "freiburg1_xyz-groundtruth.txt", ("tum-dynamic", "phone"), 30.0),
    Motion("fr2_desk", "fr2_desk_groundtruth.txt", ("tum-dynamic", "phone"), 60.0, slow=True),
)
EXTRA_MOTIONS = (Motion("circuit", "circuit", ("euroc",), 300.0),)
"""Replayed only when named (``--motions circuit``): the synthetic 5-minute circuit of three laps around the street
(``genie4d_core.synth.circuit``; already in the street, so raw only)."""
DEV_SEEDS = tuple(range(10))
HELDOUT_SEEDS = tuple(range(100, 110))
TARGETS = {"lost_segments": 0, "optimiser_failures": 0, "ate_rmse_se3_m_max": 0.05, "ate_rmse_se3_m_median": 0.02,
           "sim3_scale_error": 0.02, "slow_ate_rmse_se3_m_max": 0.10, "slow_sim3_scale_error": 0.05,
           "first_metric_pose_s_handheld": 2.0, "first_metric_pose_s_euroc": 5.0, "first_pose_error_m": 0.05,
           "realtime_factor_euroc_median": 6.0}


@dataclass(frozen=True)
class Run:
    motion: str
    preset: str
    placed: bool
    seed: int
    split: str
    max_duration_s: float | None = None
    loop_closure: bool = False
    """Also close loops (``benchmarks/bench_loop_closure.py``): the row gets the loop-closure figures."""
    duration_s: float | None = None
    """Replay this long instead of the motion's matrix length (capped at the file's length)."""



def config_key(row: dict) -> str:
    """The configuration a run (or its result row) belongs to: ``motion/preset/raw|placed``."""
    return f"{row['motion']}/{row['preset']}/{'placed' if row['placed'] else 'raw'}"


def one_run(run: Run) -> dict:
    """Render one sequence along the motion and score the VIO on it."""
    from genie4d_core.slam.evaluate import evaluate_odometry
    from genie4d_core.synth.inputs import synthetic_odometry_inputs
    from genie4d_core.synth.recorded import named_or_recorded_trajectory

    motion = next(m for m in MOTIONS + EXTRA_MOTIONS if m.name == run.motion)
    t0 = time.perf_counter()
    path = motion.file if motion in EXTRA_MOTIONS else TESTDATA / motion.file
    traj = named_or_recorded_trajectory(path, run.preset, run.placed)
    duration = min(run.duration_s or motion.duration_s, float(traj.duration_s), run.max_duration_s or np.inf)
    inp = synthetic_odometry_inputs(run.preset, run.seed, duration, traj)
    render_s = time.perf_counter() - t0
    try:
        from genie4d_core.config.loop_closure import LoopClosureConfig

        res = evaluate_odometry(lambda: inp.samples, inp.camera, inp.imu_noise, inp.gt, inp.duration_s,
                                baselines=False, loop_closure=LoopClosureConfig() if run.loop_closure else None)
        v = res["vio"]
    except Exception as exc:  # a crash is a result of the matrix, not the end of it
        v = {"error": f"{type(exc).__name__}: {exc}"}
    keys = ("ate_rmse_se3_m", "ate_rmse_sim3_m", "sim3_scale", "lost_segments", "optimiser_failures",
            "smoother_restarts",
            "first_metric_pose_s", "first_pose_error_m", "max_jump_m", "realtime_factor", "frames", "tracked_frames",
            "keyframes", "error", "ate_rmse_se3_m_odometry", "ate_rmse_sim3_m_odometry", "loop_closures",
            "false_loops", "loop_ms_per_keyframe")
    row = {"motion": run.motion, "preset": run.preset, "placed": run.placed, "seed": run.seed, "split": run.split,
           "slow": motion.slow, "duration_s": duration, "render_s": render_s,
           **{k: v.get(k) for k in keys if k in v}}
    row["segments"] = [{k: s.get(k) for k in ("init", "end_reason")} for s in v.get("segments", [])]
    row["passes"] = passes(row)
    return row


def run_all(fn, items: Sequence, jobs: int):
    """``fn`` over ``items`` in order: in this process with ``jobs`` 1, else in ``jobs`` spawned workers of one
    thread each (a fork of a process that already runs OpenMP or BLAS threads can hang in the child)."""
    if jobs <= 1:
        yield from map(fn, items)
        return
    with ProcessPoolExecutor(max_workers=jobs, mp_context=multiprocessing.get_context("spawn"),
                             initializer=_worker_init) as pool:
        yield from pool.map(fn, items)


def _worker_init() -> None:
    """One thread per worker: ``--jobs N`` runs share N cores, one each."""
    import cv2

    cv2.setNumThreads(1)
    os.environ.update(OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1")


def passes(row: dict) -> bool:
    """The per-run targets: no lost segment, no optimiser failure, ATE and scale within the motion's bounds, the first
    metric pose early and close to the truth."""
    if row.get("ate_rmse_se3_m") is None or row.get("first_metric_pose_s") is None:
        return False
    slow = row["slow"]
    ate_max = TARGETS["slow_ate_rmse_se3_m_max"] if slow else TARGETS["ate_rmse_se3_m_max"]
    scale_err = TARGETS["slow_sim3_scale_error"] if slow else TARGETS["sim3_scale_error"]
    first_max = TARGETS["first_metric_pose_s_euroc"] if row["preset"] == "euroc" else \
        TARGETS["first_metric_pose_s_handheld"]
    return bool(row["lost_segments"] == 0 and row.get("optimiser_failures", 0) == 0
                and row["ate_rmse_se3_m"] <= ate_max and abs(row["sim3_scale"] - 1.0) <= scale_err
                and row["first_metric_pose_s"] <= first_max and row["first_pose_error_m"] <= TARGETS[
                    "first_pose_error_m"])


def _stat(vals: Sequence[float | None], fn) -> float | None:
    v = [x for x in vals if x is not None]
    return float(fn(v)) if v else None


def summarise(rows: list[dict]) -> list[dict]:
    """One summary row per (configuration, split)."""
    out = []
    groups: dict[tuple[str, str], list[dict]] = {}
    for r in rows:
        groups.setdefault((config_key(r), r["split"]), []).append(r)
    for (key, split), rs in sorted(groups.items()):
        ate_v = [r.get("ate_rmse_se3_m") for r in rs]
        out.append({
            "configuration": key, "split": split, "runs": len(rs), "passing": sum(r["passes"] for r in rs),
            "lost_segments": sum(r.get("lost_segments") or 0 for r in rs),
            "optimiser_failures": sum(r.get("optimiser_failures") or 0 for r in rs),
            "errors": sum("error" in r for r in rs),
            "ate_se3_median_m": _stat(ate_v, np.median), "ate_se3_max_m": _stat(ate_v, np.max),
            "scale_error_max": _stat([abs(r["sim3_scale"] - 1) if r.get("sim3_scale") else None for r in rs], np.max),
            "first_metric_pose_s_max": _stat([r.get("first_metric_pose_s") for r in rs], np.max),
            "first_pose_error_m_max": _stat([r.get("first_pose_error_m") for r in rs], np.max),
            "max_jump_m_max": _stat([r.get("max_jump_m") for r in rs], np.max),
            "realtime_factor_median": _stat([r.get("realtime_factor") for r in rs], np.median),
        })
    return out


def _f(x, spec=".3f") -> str:
    return "-" if x is None else format(x, spec)


def markdown(rows: list[dict], summary: list[dict], meta: dict) -> str:
    lines = [f"# VIO along recorded motions\n\n`{meta['command']}` on {meta['machine']}, {meta['jobs']} run(s) at a "
             f"time. Settings were chosen on the `dev` seeds; `held-out` seeds were not looked at before.\n",
             "## Per configuration\n",
             "| configuration | split | runs | passing | lost | optimiser failures | ATE SE(3) median [m] | max [m] | "
             "max scale error | first pose max [s] | first pose error max [m] | largest jump [m] | realtime x |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for s in summary:
        lines.append(f"| {s['configuration']} | {s['split']} | {s['runs']} | {s['passing']} | {s['lost_segments']} | "
                     f"{s['optimiser_failures']} | {_f(s['ate_se3_median_m'])} | {_f(s['ate_se3_max_m'])} | "
                     f"{_f(s['scale_error_max'])} | {_f(s['first_metric_pose_s_max'], '.2f')} | "
                     f"{_f(s['first_pose_error_m_max'])} | {_f(s['max_jump_m_max'])} | "
                     f"{_f(s['realtime_factor_median'], '.1f')} |")
    lines += ["\n## Per run\n", "| configuration | split | seed | ATE SE(3) [m] | Sim(3) [m] | scale | lost | "
              "optimiser failures | first pose [s] | first pose error [m] | largest jump [m] | realtime x | passes |",
              "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        key = config_key(r)
        lines.append(f"| {key} | {r['split']} | {r['seed']} | {_f(r.get('ate_rmse_se3_m'), '.4f')} | "
                     f"{_f(r.get('ate_rmse_sim3_m'), '.4f')} | {_f(r.get('sim3_scale'), '.4f')} | "
                     f"{r.get('lost_segments', '-')} | {r.get('optimiser_failures', '-')} | "
                     f"{_f(r.get('first_metric_pose_s'), '.2f')} | {_f(r.get('first_pose_error_m'), '.4f')} | "
                     f"{_f(r.get('max_jump_m'), '.4f')} | {_f(r.get('realtime_factor'), '.1f')} | "
                     f"{'yes' if r['passes'] else 'no: ' + r.get('error', 'see targets')} |")
    return "\n".join(lines) + "\n"


def figure(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = sorted({config_key(r) for r in rows})
    fig, ax = plt.subplots(figsize=(max(6.0, 1.2 * len(keys)), 4.5))
    for j, split in enumerate(("dev", "held-out")):
        for i, k in enumerate(keys):
            v = [r["ate_rmse_se3_m"] for r in rows if r["split"] == split and r.get("ate_rmse_se3_m") is not None
                 and config_key(r) == k]
            x = np.full(len(v), i + (j - 0.5) * 0.3)
            ax.scatter(x, v, s=14, color=("tab:blue", "tab:orange")[j], label=split if i == 0 else None)
    ax.axhline(TARGETS["ate_rmse_se3_m_max"], color="k", lw=0.8, ls="--", label="target 0.05 m")
    ax.set_yscale("log")
    ax.set_xticks(range(len(keys)), keys, rotation=30, ha="right", fontsize=8)
    ax.set_ylabel("ATE SE(3) RMSE [m]")
    ax.set_title("VIO along recorded motions (one dot per seed)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plan(motions: Sequence[str], presets: Sequence[str] | None, placements: Sequence[bool], dev: Sequence[int],
         heldout: Sequence[int], max_duration_s: float | None = None) -> list[Run]:
    runs = []
    for m in MOTIONS + EXTRA_MOTIONS:
        if m.name not in motions:
            continue
        for preset in m.presets:
            if presets and preset not in presets:
                continue
            for placed in placements:
                runs += [Run(m.name, preset, placed, s, "dev", max_duration_s) for s in dev]
                runs += [Run(m.name, preset, placed, s, "held-out", max_duration_s) for s in heldout]
    return runs


def _seeds(text: str) -> list[int]:
    out: list[int] = []
    for part in filter(None, text.split(",")):
        a, _, b = part.partition("-")
        out += list(range(int(a), int(b) + 1)) if b else [int(a)]
    return out


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--motions", default=",".join(m.name for m in MOTIONS))
    ap.add_argument("--presets", default="", help="only these presets (default: every preset that fits a motion)")
    ap.add_argument("--placement", choices=("both", "raw", "placed"), default="both")
    ap.add_argument("--dev-seeds", default="0-9", help="development seeds, e.g. 0-9 or 0,3,5 ('' for none)")
    ap.add_argument("--heldout-seeds", default="100-109", help="held-out seeds ('' for none)")
    ap.add_argument("--jobs", type=int, default=1)
    ap.add_argument("--max-duration", type=float, help="cap every run at this many seconds (smoke tests)")
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/vio_matrix"))
    args = ap.parse_args(argv)
    if not (TESTDATA / MOTIONS[0].file).exists():
        print(f"bench_vio_matrix: {TESTDATA} is missing; run `make setup` (it fetches evo's test data)",
              file=sys.stderr)
        return 2
    placements = {"both": (False, True), "raw": (False,), "placed": (True,)}[args.placement]
    runs = plan(args.motions.split(","), [p for p in args.presets.split(",") if p], placements,
                _seeds(args.dev_seeds), _seeds(args.heldout_seeds), args.max_duration)
    unknown = set(args.motions.split(",")) - {m.name for m in MOTIONS + EXTRA_MOTIONS}
    if unknown or not runs:
        print(f"bench_vio_matrix: nothing to run (unknown motions: {sorted(unknown)}; known: "
              f"{[m.name for m in MOTIONS]})", file=sys.stderr)
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    rows: list[dict] = []
    t0 = time.perf_counter()
    for i, row in enumerate(run_all(one_run, runs, args.jobs), 1):
        rows.append(row)
        print(f"[{i}/{len(runs)} {time.perf_counter() - t0:6.0f} s] "
              f"{config_key(row)} "
              f"seed {row['seed']:>3} ({row['split']}): ATE se3 {_f(row.get('ate_rmse_se3_m'), '.4f')} m, "
              f"scale {_f(row.get('sim3_scale'), '.4f')}, lost {row.get('lost_segments', '-')}, "
              f"first pose {_f(row.get('first_metric_pose_s'), '.2f')} s, "
              f"rt x{_f(row.get('realtime_factor'), '.1f')}{'' if row['passes'] else '  FAILS'}"
              f"{'  ' + row['error'] if 'error' in row else ''}", flush=True)
    summary = summarise(rows)
    euroc_rt = [r["realtime_factor"] for r in rows if r["preset"] == "euroc" and r.get("realtime_factor")]
    meta = {"command": "benchmarks/bench_vio_matrix.py " + " ".join(argv if argv is not None else sys.argv[1:]),
            "machine": f"{platform.machine()}, {os.cpu_count()} cores", "jobs": args.jobs,
            "wall_s": time.perf_counter() - t0}
    overall = {split: {"runs": sum(1 for r in rows if r["split"] == split),
                       "passing": sum(r["passes"] for r in rows if r["split"] == split),
                       "lost_segments": sum(r.get("lost_segments") or 0 for r in rows if r["split"] == split),
                       "optimiser_failures": sum(r.get("optimiser_failures") or 0 for r in rows
                                                 if r["split"] == split),
                       "ate_se3_median_m": _stat([r.get("ate_rmse_se3_m") for r in rows if r["split"] == split
                                                  and not r["slow"]], np.median)}
               for split in ("dev", "held-out")}
    out = {**meta, "targets": TARGETS, "overall": overall,
           "realtime_factor_euroc_median": float(np.median(euroc_rt)) if euroc_rt else None,
           "summary": summary, "runs": rows}
    (args.out / "vio_matrix.json").write_text(json.dumps(out, indent=2, default=str))
    (args.out / "vio_matrix.md").write_text(markdown(rows, summary, meta))
    figure(rows, args.out / "vio_matrix.png")
    for split, o in overall.items():
        print(f"{split}: {o['passing']}/{o['runs']} runs pass, {o['lost_segments']} lost segments, "
              f"{o['optimiser_failures']} optimiser failures, median ATE (not slow) "
              f"{_f(o['ate_se3_median_m'], '.4f')} m")
    print(f"wrote {args.out / 'vio_matrix.json'}, vio_matrix.md and vio_matrix.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
