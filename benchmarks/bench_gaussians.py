"""Benchmark of the Gaussian map (issue #6): held-out PSNR, depth AbsRel vs ground truth, dense-BA depth AbsRel,
seconds per keyframe vs the keyframe interval, and a rasterizer throughput table (Gaussians × resolution → ms fwd/bwd).

    .venv/bin/python benchmarks/bench_gaussians.py [--duration 30] [--seed 0] [--skip-map] [--profile quality]
        [--iters N] [--refine 1200]

``--profile quality|realtime`` is ``genie4d map --profile`` (realtime: the on-line part within the keyframe interval;
its results go to ``out/bench_gaussians_realtime/``); ``--iters`` overrides the profile's on-line steps per keyframe.

``--refine N`` adds N optimisation steps over all keyframes after the sequence (``genie4d map --refine``); the
on-line scores are then under ``before_refine`` and the extra time under ``refine_seconds``.

Prints and saves ``out/bench_gaussians/bench_gaussians.json`` and ``.png``. Figures are from the machine it runs on.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import platform
import time
from pathlib import Path

import torch

from genie4d_core.slam.gaussians.model import GaussianModel
from genie4d_core.slam.gaussians.rasterizer import render


def raster_table(sizes=(1000, 5000, 20000), resolutions=((94, 60), (188, 120), (376, 240)), reps: int = 3) -> list:
    rows = []
    gen = torch.Generator().manual_seed(0)
    for n in sizes:
        for w, h in resolutions:
            f = 0.6 * w
            z = torch.rand(n, generator=gen) * 4 + 2
            u, v = torch.rand(n, generator=gen) * w, torch.rand(n, generator=gen) * h
            means = torch.stack([(u - w / 2) / f * z, (v - h / 2) / f * z, z], 1)
            g = GaussianModel.from_points(means, torch.rand(n, 3, generator=gen), math.sqrt(w * h / n) / f * z * 0.6,
                                          0.8)
            K = torch.tensor([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1]])
            fw, bw = [], []
            for _ in range(reps):
                t0 = time.perf_counter()
                r = render(g, torch.eye(4), K, w, h)
                t1 = time.perf_counter()
                (r.color.sum() + r.depth.sum()).backward()
                t2 = time.perf_counter()
                fw.append(t1 - t0)
                bw.append(t2 - t1)
            rows.append({"gaussians": n, "width": w, "height": h, "ms_forward": 1e3 * min(fw),
                         "ms_backward": 1e3 * min(bw)})
            print(f"raster {n:>6} Gaussians {w}x{h}: fwd {rows[-1]['ms_forward']:.1f} ms  "
                  f"bwd {rows[-1]['ms_backward']:.1f} ms")
    return rows


def run_map(duration: float, seed: int, depth: str, iters: int | None, downscale: int, out: Path, refine: int = 0,
            profile: str = "quality") -> dict:
    from genie4d_core.cli.map import register

    p = argparse.ArgumentParser()
    register(p)
    args = p.parse_args(["--source", "euroc", "--out", str(out / f"map_{depth}"), "--duration", str(duration),
                         "--seed", str(seed), "--depth", depth, "--downscale", str(downscale), "--refine", str(refine),
                         "--profile", profile] + ([] if iters is None else ["--iters", str(iters)]))
    args.func(args)
    return json.loads((out / f"map_{depth}" / "map.json").read_text())


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--duration", type=float, default=30.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--profile", choices=("quality", "realtime"), default="quality",
                    help="genie4d map --profile (the defaults of the dense BA and the on-line mapping)")
    ap.add_argument("--iters", type=int, default=None,
                    help="on-line steps per keyframe (default: the profile's, quality 1, realtime 0)")
    ap.add_argument("--downscale", type=int, default=4)
    ap.add_argument("--skip-map", action="store_true")
    ap.add_argument("--refine", type=int, default=1200,
                    help="extra steps over all keyframes after the sequence (1200: chosen on dev seed 7; 0 = none)")
    a = ap.parse_args()
    out = Path("out/bench_gaussians" if a.profile == "quality" else f"out/bench_gaussians_{a.profile}")
    out.mkdir(parents=True, exist_ok=True)
    res = {"profile": a.profile,
           "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "torch": torch.__version__,
                       "torch_threads": torch.get_num_threads()}}
    res["rasterizer"] = raster_table()
    if not a.skip_map:
        targets = {"psnr_db": 25.0, "depth_abs_rel": 0.05}
        res["targets"] = targets
        for depth in ("dense_ba", "sensor"):
            m = run_map(a.duration, a.seed, depth, a.iters, a.downscale, out, a.refine, a.profile)
            m["meets"] = {"psnr": m["psnr_db"] >= targets["psnr_db"],
                          "depth_abs_rel": m["depth_abs_rel"] is not None and
                          m["depth_abs_rel"] <= targets["depth_abs_rel"],
                          "keeps_up": m["seconds_per_keyframe"] <= m["keyframe_interval_s"]}
            res[f"map_{depth}"] = m
            on_line = (f"; on-line {m['before_refine']}, refine {m['refine_seconds']:.0f} s" if m["before_refine"]
                       else "")
            print(f"map ({depth} depth): PSNR {m['psnr_db']} dB (target >= 25; static pixels {m['psnr_static_db']}), "
                  f"AbsRel {m['depth_abs_rel']} (target <= 0.05), {m['seconds_per_keyframe']:.3f} s/kf vs interval "
                  f"{m['keyframe_interval_s']:.3f} s, {m['num_gaussians']} Gaussians{on_line}; meets {m['meets']}")
    (out / "bench_gaussians.json").write_text(json.dumps(res, indent=2))
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(6, 4))
        for n in sorted({r["gaussians"] for r in res["rasterizer"]}):
            rows = [r for r in res["rasterizer"] if r["gaussians"] == n]
            px = [r["width"] * r["height"] for r in rows]
            ax.plot(px, [r["ms_forward"] + r["ms_backward"] for r in rows], "o-", label=f"{n} Gaussians")
        ax.set_xscale("log")
        ax.set_xlabel("pixels")
        ax.set_ylabel("ms forward + backward")
        ax.set_title("CPU rasterizer throughput")
        ax.legend()
        fig.tight_layout()
        fig.savefig(out / "bench_gaussians.png", dpi=100)
    except ImportError:
        pass
    print(f"saved {out}/bench_gaussians.json")


if __name__ == "__main__":
    main()
