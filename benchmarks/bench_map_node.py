"""The ``vigs_slam`` node's own on-line Gaussian map, scored as ``genie4d map --node-settings`` scores it: the
node's ``map.*`` defaults (``genie4d_core.config.MapSettings``: the named profile, resolution, steps, stride and
the background steps in the idle time before each next keyframe), no final refinement, held-out PSNR and depth
AbsRel at the mapping resolution on the synthetic EuRoC preset, 30 s per seed:

    .venv/bin/python benchmarks/bench_map_node.py --out benchmarks/results/map_node

Runs are sequential: the background steps take the wall-clock idle time, which parallel runs would share.
``--loads N`` runs N busy processes beside each run (the mapper then gets less idle time, as on a busy robot).
Targets: held-out PSNR >= 22 dB (mean over the held-out seeds) and keeping up (the per-keyframe work below the
keyframe interval on every seed). The settings were chosen on dev seeds 0-2 (seeds 100-104 were also looked at);
held-out seeds 105-109 are reported apart. Writes ``map_node.json`` and ``map_node.md``.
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
from dataclasses import asdict
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from cpu_load import busy_processes

TARGETS = {"psnr_db_heldout_mean": 22.0}
DURATION_S = 30.0
FIELDS = ("psnr_db", "depth_abs_rel", "seconds_per_keyframe", "keyframe_interval_s", "background_steps_per_keyframe",
          "seconds_per_keyframe_background", "num_gaussians", "keyframes_mapped")


def parse_seeds(text: str) -> list[int]:
    """'0-2' -> [0, 1, 2]; '0,5,7' -> [0, 5, 7]; '' -> []."""
    out: list[int] = []
    for part in filter(None, text.split(",")):
        lo, _, hi = part.partition("-")
        out += list(range(int(lo), int(hi or lo) + 1))
    return out


def one_run(seed: int, n_load: int, work: Path) -> dict:
    """One ``genie4d map --node-settings`` run (with ``n_load`` busy processes beside it): its map.json fields."""
    out = work / f"seed{seed}_load{n_load}"
    with busy_processes(n_load):
        cmd = [sys.executable, "-m", "genie4d_core.cli", "map", "--source", "euroc", "--seed", str(seed),
               "--duration", str(DURATION_S), "--node-settings", "--out", str(out)]
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=1800)
    if proc.returncode != 0:
        return {"seed": seed, "load_processes": n_load, "error": proc.stderr[-1000:]}
    res = json.loads((out / "map.json").read_text())
    row = {"seed": seed, "load_processes": n_load, **{k: res[k] for k in FIELDS}}
    row["keeps_up"] = bool(res["seconds_per_keyframe"] < res["keyframe_interval_s"])
    return row


def summarise(rows: list[dict]) -> dict:
    """Mean / min over the rows that ran: PSNR, AbsRel, background steps; whether every run kept up."""
    ok = [r for r in rows if "error" not in r]
    if not ok:
        return {"runs": len(rows), "errors": len(rows)}
    psnr = [r["psnr_db"] for r in ok]
    return {"runs": len(rows), "errors": len(rows) - len(ok), "psnr_db_mean": float(np.mean(psnr)),
            "psnr_db_min": float(np.min(psnr)), "depth_abs_rel_mean": float(np.mean([r["depth_abs_rel"] for r in ok])),
            "background_steps_per_keyframe_mean": float(np.mean([r["background_steps_per_keyframe"] for r in ok])),
            "keeps_up_all": all(r["keeps_up"] for r in ok)}


def write_outputs(out: Path, doc: dict) -> None:
    out.mkdir(parents=True, exist_ok=True)
    (out / "map_node.json").write_text(json.dumps(doc, indent=2))
    lines = ["# The vigs_slam node's on-line Gaussian map", "",
             f"`{doc['command']}` on {doc['machine']}. Synthetic EuRoC, {DURATION_S:.0f} s per seed, the node's "
             "`map.*` defaults (`genie4d map --node-settings`), no final refinement; held-out PSNR and depth AbsRel at "
             "the mapping resolution. Settings chosen on the dev seeds; the held-out seeds are apart.", "",
             "| split | load processes | seed | PSNR dB | depth AbsRel | s per keyframe (interval) | "
             "background steps per keyframe | Gaussians | keeps up |", "|---|---|---|---|---|---|---|---|---|"]
    for r in doc["rows"]:
        if "error" in r:
            lines.append(f"| {r['split']} | {r['load_processes']} | {r['seed']} | error | | | | | |")
            continue
        lines.append(f"| {r['split']} | {r['load_processes']} | {r['seed']} | {r['psnr_db']:.2f} | "
                     f"{r['depth_abs_rel']:.3f} | {r['seconds_per_keyframe']:.2f} ({r['keyframe_interval_s']:.2f}) | "
                     f"{r['background_steps_per_keyframe']:.1f} | {r['num_gaussians']} | "
                     f"{'yes' if r['keeps_up'] else 'no'} |")
    lines += ["", "| split | load processes | mean PSNR dB (min) | mean AbsRel | mean background steps | all keep up |",
              "|---|---|---|---|---|---|"]
    for key, s in doc["summary"].items():
        if "psnr_db_mean" not in s:
            continue
        split, load = key.split("/")
        lines.append(f"| {split} | {load} | {s['psnr_db_mean']:.2f} ({s['psnr_db_min']:.2f}) | "
                     f"{s['depth_abs_rel_mean']:.3f} | {s['background_steps_per_keyframe_mean']:.1f} | "
                     f"{'yes' if s['keeps_up_all'] else 'no'} |")
    t = doc["targets_met"]
    lines += ["", f"Target: held-out mean PSNR >= {TARGETS['psnr_db_heldout_mean']} dB with no load: "
              f"{'met' if t['psnr'] else 'not met'}; every run keeps up: {'yes' if t['keeps_up'] else 'no'}."]
    (out / "map_node.md").write_text("\n".join(lines) + "\n")


def main(argv: list[str] | None = None) -> int:
    from genie4d_core.config import MapSettings

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--dev-seeds", default="0-2")
    p.add_argument("--heldout-seeds", default="105-109")
    p.add_argument("--loads", default="0", help="comma-separated busy-process counts beside each run (e.g. 0,1)")
    p.add_argument("--out", default="benchmarks/results/map_node")
    args = p.parse_args(argv)
    loads = [int(x) for x in args.loads.split(",")]
    jobs = [(split, seed, n) for n in loads for split, seeds in (("dev", parse_seeds(args.dev_seeds)),
                                                                   ("held-out", parse_seeds(args.heldout_seeds)))
            for seed in seeds]
    rows = []
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="bench_map_node_") as tmp:
        for i, (split, seed, n_load) in enumerate(jobs, 1):
            row = {"split": split, **one_run(seed, n_load, Path(tmp))}
            rows.append(row)
            shown = "error" if "error" in row else (f"{row['psnr_db']:.2f} dB, "
                                                    f"{row['background_steps_per_keyframe']:.1f} background steps/kf")
            print(f"[{i}/{len(jobs)}] {split} seed {seed}, load {n_load}: {shown}", flush=True)
    summary = {f"{split}/{n}": summarise([r for r in rows if r["split"] == split and r["load_processes"] == n])
               for n in loads for split in ("dev", "held-out")}
    held = summary.get("held-out/0", {})
    doc = {"command": "benchmarks/bench_map_node.py " + " ".join(argv if argv is not None else sys.argv[1:]),
           "machine": f"{platform.machine()}, {os.cpu_count()} cores", "wall_s": time.perf_counter() - t0,
           "settings": asdict(MapSettings()), "targets": TARGETS, "rows": rows, "summary": summary,
           "targets_met": {"psnr": held.get("psnr_db_mean", 0.0) >= TARGETS["psnr_db_heldout_mean"],
                           "keeps_up": all(r.get("keeps_up", False) for r in rows)}}
    write_outputs(Path(args.out), doc)
    print(f"-> {args.out}/map_node.md")
    return 0


if __name__ == "__main__":
    sys.exit(main())
