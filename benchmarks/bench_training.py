"""Training beyond one process and exported models, measured on this machine.

    .venv/bin/python benchmarks/bench_training.py --out benchmarks/results/training

1. **Data-parallel throughput**: ``genie4d train semantic4d --config default`` at global batches of 2 and 8
   pairs, as one process with one thread and as ``--nproc 2`` (two gloo processes, one thread each), from the same
   seed: pairs/s over the steps after ``--warmup`` (the frame renders of the first steps are cached later), and the
   largest relative difference of the two loss curves (they train the same steps), to step 50 and over all.
2. **ONNX Runtime against torch**: ``genie4d export`` of the three shipped models: per graph the max / mean
   |difference| on held-out inputs and the latency of both at batch 1 (one thread each).
3. **The semantic-4D runner** with backend torch and onnxruntime: median milliseconds per keyframe.
4. **The one-GPU recipe on this CPU** (``--config large``): seconds per step at its batch of 8, and what the
   recipe's steps would take here; no GPU figure is given, none was measured.

Writes ``training.json`` and ``training.md``. Targets (the issue's): throughput >= 1.5x, parity <= 1e-4, ONNX
Runtime latency <= torch's for the semantic-4D backbone at batch 1.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
TARGETS = {"ddp_speedup": 1.5, "max_abs_diff": 1e-4, "backbone_ort_over_torch": 1.0}


def train_run(out: Path, nproc: int, steps: int, config: str = "default", batch: int = 2,
              extra: tuple[str, ...] = ()) -> tuple[list[dict], float]:
    """(metric rows, wall time [s]) of one training command."""
    cmd = [sys.executable, "-m", "genie4d_core.cli", "train", "semantic4d", "--config", config, "--steps",
           str(steps), "--batch", str(batch), "--out", str(out), "--quiet", "--nproc", str(nproc), *extra]
    t0 = time.perf_counter()
    p = subprocess.run(cmd, capture_output=True, text=True, env={**os.environ, "OMP_NUM_THREADS": "1"})
    wall = time.perf_counter() - t0
    if p.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed:\n{p.stdout[-3000:]}\n{p.stderr[-3000:]}")
    return json.loads((out / "metrics.json").read_text())["rows"], wall


def steady_rate(rows: list[dict], warmup: int, batch: int) -> float:
    """Pairs/s between the first logged step >= warmup and the last step."""
    a = next(r for r in rows if r["step"] >= warmup)
    b = rows[-1]
    return (b["step"] - a["step"]) * batch / max(b["wall_s"] - a["wall_s"], 1e-9)


def throughput(tmp: Path, steps: int, warmup: int, batch: int) -> dict:
    one, wall1 = train_run(tmp / f"one{batch}", 1, steps, batch=batch)
    two, wall2 = train_run(tmp / f"two{batch}", 2, steps, batch=batch)
    r1, r2 = steady_rate(one, warmup, batch), steady_rate(two, warmup, batch)
    by = {r["step"]: r["loss"] for r in one}
    rels = {r["step"]: abs(r["loss"] - by[r["step"]]) / abs(by[r["step"]]) for r in two if r["step"] in by}
    rel = max(rels.values())
    rel50 = max(v for k, v in rels.items() if k <= 50)
    return {"steps": steps, "warmup_steps": warmup, "global_batch": batch,
            "pairs_per_s_1proc_1thread": round(r1, 3),
            "pairs_per_s_2proc_gloo": round(r2, 3), "speedup": round(r2 / r1, 3), "wall_s_1proc": round(wall1, 1),
            "wall_s_2proc": round(wall2, 1), "loss_max_rel_diff": rel, "loss_max_rel_diff_to_step_50": rel50}


def exports(tmp: Path, repeats: int) -> dict:
    from genie4d_core.export.command import ExportRequest, export_model

    return {m: export_model(ExportRequest(m, str(tmp / m), repeats=repeats))
            for m in ("semantic4d", "refiner", "world-model")}


def runner_latency(n: int) -> dict:
    """Per-keyframe latency of Semantic4DRunner (the semantic4d node's library, shipped checkpoints, refiner on)
    with backend torch and onnxruntime on the same held-out keyframes: median ``infer_ms`` after the first."""
    import numpy as np

    from genie4d_core.config.runners import RunnerConfig
    from genie4d_core.semantic4d.infer import Semantic4DRunner, synthetic_keyframes

    kfs = synthetic_keyframes(n, seed=1001, stride=3)
    out = {}
    for backend in ("torch", "onnxruntime"):
        runner = Semantic4DRunner(RunnerConfig(backend=backend))
        ms = [runner.process(kf).infer_ms for kf in kfs]
        out[f"{backend}_ms"] = round(float(np.median(ms[1:])), 2)
    out["keyframes"] = n
    return out


def large_recipe(tmp: Path, steps: int) -> dict:
    from genie4d_core.semantic4d.train import preset_config

    cfg = preset_config("large")
    rows, _wall = train_run(tmp / "large", 1, steps, config="large", batch=cfg.batch, extra=("--data-seeds", "0-7"))
    per_step = rows[-1]["wall_s"] / rows[-1]["step"]
    return {"config": "large", "image": "320x240", "width": cfg.model.dim, "depth": [cfg.model.enc_depth,
            cfg.model.dec_depth], "scenes": len(cfg.data.seeds), "batch": cfg.batch, "recipe_steps": cfg.steps,
            "steps_measured": steps, "s_per_step_cpu_1thread": round(per_step, 2),
            "recipe_hours_cpu_1thread": round(per_step * cfg.steps / 3600, 1),
            "note": "Measured on this CPU with 8 of the 128 scenes (the renders of the first steps included); "
                    "no GPU was available, so no GPU time is claimed"}


def markdown(res: dict) -> str:
    lines = ["# Training beyond one process, exported models", "",
             f"`benchmarks/bench_training.py` on {res['machine']}.", "",
             "## Data-parallel training (semantic-4D, `--config default`)", "",
             "Pairs/s over the steps after the warm-up; one process with one thread against two gloo processes "
             "with one thread each, from the same seed.", "",
             "| global batch | steps | 1 process [pairs/s] | 2 processes [pairs/s] | speed-up | loss curves, max "
             "relative difference to step 50 / over all steps |", "|---|---|---|---|---|---|"]
    for t in res["throughput"]:
        lines.append(f"| {t['global_batch']} | {t['steps']} (warm-up {t['warmup_steps']}) | "
                     f"{t['pairs_per_s_1proc_1thread']} | {t['pairs_per_s_2proc_gloo']} | **{t['speedup']}x** | "
                     f"{t['loss_max_rel_diff_to_step_50']:.1e} / {t['loss_max_rel_diff']:.1e} |")
    lines += ["", f"Target: >= {TARGETS['ddp_speedup']}x. The two runs take the same steps; they differ only in the "
              "order of floating-point sums (per-rank gradient accumulation), which training amplifies over the "
              "steps.", "",
             "## ONNX Runtime against torch (held-out inputs, batch 1 latency, one thread each)", "",
             "| model | graph | max abs diff | mean abs diff | torch [ms] | ONNX Runtime [ms] |",
             "|---|---|---|---|---|---|"]
    for m, rep in res["exports"].items():
        for g, row in rep["graphs"].items():
            lines.append(f"| {m} | {g} | {row['max_abs_diff']:.1e} | {row['mean_abs_diff']:.1e} | "
                         f"{row['torch_ms']:.2f} | {row['onnxruntime_ms']:.2f} |")
    bb = res["exports"]["semantic4d"]["graphs"]["backbone"]
    lines += ["", f"Semantic-4D backbone at batch 1: ONNX Runtime {bb['onnxruntime_ms']:.2f} ms, torch "
              f"{bb['torch_ms']:.2f} ms.", ""]
    if "runner" in res:
        r = res["runner"]
        lines += [f"The semantic-4D runner (the `semantic4d` node's library; backbone pieces, label probe and the "
                  f"K = 5 refiner), median per keyframe over {r['keyframes']} held-out keyframes: ONNX Runtime "
                  f"{r['onnxruntime_ms']} ms, torch {r['torch_ms']} ms.", ""]
    if "large" in res:
        g = res["large"]
        lines += ["## The one-GPU recipe on this CPU", "",
                  f"`--config large` ({g['image']}, width {g['width']}, depth {g['depth'][0]}+{g['depth'][1]}, "
                  f"{g['scenes']} scenes, batch {g['batch']}): {g['s_per_step_cpu_1thread']} s per step on one CPU "
                  f"thread, so its {g['recipe_steps']} steps would take about {g['recipe_hours_cpu_1thread']} h "
                  f"here. {g['note']}.", ""]
    lines += ["## Targets", ""] + [f"- {k}: {v}" for k, v in res["passes"].items()]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "training"))
    ap.add_argument("--steps", type=int, default=120, help="training steps of each throughput run")
    ap.add_argument("--warmup", type=int, default=40, help="steps left out of the throughput figure")
    ap.add_argument("--batches", type=int, nargs="+", default=[2, 8], help="global batches of the throughput runs")
    ap.add_argument("--repeats", type=int, default=50, help="latency runs per graph and backend")
    ap.add_argument("--keyframes", type=int, default=20, help="keyframes of the runner latency comparison")
    ap.add_argument("--large-steps", type=int, default=3, help="steps of the --config large timing (0 = skip)")
    a = ap.parse_args(argv)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    res: dict = {"machine": f"{platform.machine()}, {os.cpu_count()} cores"}
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        res["throughput"] = []
        for b in a.batches:
            res["throughput"].append(throughput(tmp, a.steps, a.warmup, b))
            print(json.dumps(res["throughput"][-1]), flush=True)
        res["exports"] = exports(tmp, a.repeats)
        os.environ["XDG_CACHE_HOME"] = str(tmp / "cache")  # the runner's own export stays in the temporary folder
        res["runner"] = runner_latency(a.keyframes)
        if a.large_steps > 0:
            res["large"] = large_recipe(tmp, a.large_steps)
    bb = res["exports"]["semantic4d"]["graphs"]["backbone"]
    res["targets"] = TARGETS
    res["passes"] = {
        "ddp_speedup": all(t["speedup"] >= TARGETS["ddp_speedup"] for t in res["throughput"]),
        "max_abs_diff": all(r["max_abs_diff"] <= TARGETS["max_abs_diff"] for r in res["exports"].values()),
        "backbone_ort_over_torch": bb["onnxruntime_ms"] <= bb["torch_ms"]}
    (out / "training.json").write_text(json.dumps(res, indent=1))
    (out / "training.md").write_text(markdown(res))
    print(markdown(res))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
