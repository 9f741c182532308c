"""Latency of the diffusion refiner vs K against the backbone's per-frame latency, on held-out pairs, this CPU.

The backbone per frame = the semantic features of the NEW frame j (the reference's are cached, as in the
evaluation and the runner) + the pairwise forward; the refiner per frame = conditioning + K denoising steps. Both
are timed interleaved, round after round on the same pairs, so that a shared machine's load hits them alike;
medians are reported.

    .venv/bin/python benchmarks/bench_refiner.py [--out out/bench_refiner] [--rounds 15] [--threads 1]
"""
from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import torch


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="out/bench_refiner", help="folder for bench_refiner.json / .png")
    ap.add_argument("--backbone", help="backbone checkpoint (default: the shipped adapter_semloss.pt)")
    ap.add_argument("--refiner", help="refiner checkpoint (default: the shipped refiner.pt)")
    ap.add_argument("--steps", default="1,2,5,10", help="K values")
    ap.add_argument("--rounds", type=int, default=15)
    ap.add_argument("--pairs", type=int, default=4, help="held-out pairs per round")
    ap.add_argument("--threads", type=int, default=1)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    from genie4d_core.errors import ConfigError
    from genie4d_core.semantic4d.data import SequenceFrames, collate
    from genie4d_core.semantic4d.encoders import build_encoder
    from genie4d_core.semantic4d.refiner import load_refiner
    from genie4d_core.semantic4d.refiner_train import DEFAULT_BACKBONE
    from genie4d_core.semantic4d.train import load_checkpoint

    model, cfg, _ = load_checkpoint(a.backbone or DEFAULT_BACKBONE)
    ref = load_refiner(a.refiner)
    if ref is None:
        raise ConfigError("no refiner checkpoint: train one (genie4d train refiner) or pass --refiner")
    enc = build_encoder(cfg.encoder) if cfg.model.use_adapter else None
    frames = SequenceFrames("tum-dynamic", 1000, 5.0, 0.25)
    batches = [collate([frames.pair(0, j)]) for j in range(5, 5 + 7 * a.pairs, 7)]
    ks = [int(k) for k in a.steps.split(",")]
    t_bb: list[float] = []
    t_ref: dict[int, list[float]] = {k: [] for k in ks}
    with torch.no_grad():
        sem_ref = [enc.encode(b["img_i"]) if enc else None for b in batches]

        def backbone(n: int):
            b = batches[n]
            sj = enc.encode(b["img_j"]) if enc else None
            return model(b["img_i"], b["img_j"], sem_ref[n], sj)

        outs = [backbone(n) for n in range(len(batches))]  # warm-up
        for k in ks:
            ref.refine_outputs(outs[0], steps=k)
        t_start = time.perf_counter()
        for _ in range(a.rounds):
            for n in range(len(batches)):
                t0 = time.perf_counter()
                outs[n] = backbone(n)
                t_bb.append(time.perf_counter() - t0)
                for k in ks:
                    t0 = time.perf_counter()
                    ref.refine_outputs(outs[n], steps=k)
                    t_ref[k].append(time.perf_counter() - t0)
    bb_ms = 1000 * statistics.median(t_bb)
    res = {"backbone_ms_per_frame": bb_ms, "backbone": str(a.backbone or DEFAULT_BACKBONE),
           "refiner": str(ref.path), "refiner_parameters": ref.parameter_count(), "threads": a.threads,
           "image_hw": list(batches[0]["img_i"].shape[-2:]), "rounds": a.rounds, "pairs": len(batches),
           "wall_s": time.perf_counter() - t_start,
           "refiner_ms_per_frame": {str(k): 1000 * statistics.median(v) for k, v in t_ref.items()},
           "ratio_to_backbone": {str(k): statistics.median(v) * 1000 / bb_ms for k, v in t_ref.items()},
           "definition": "medians; backbone = new-frame semantic features + pairwise forward (reference features "
                         "cached); refiner = conditioning + K DDIM steps"}
    print(json.dumps(res, indent=1))
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "bench_refiner.json").write_text(json.dumps(res, indent=1))
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.4))
    ax.plot(ks, [res["refiner_ms_per_frame"][str(k)] for k in ks], "o-", label="refiner")
    ax.axhline(bb_ms, ls="--", c="gray", label="backbone per frame")
    ax.axhline(0.25 * bb_ms, ls=":", c="gray", label="25 % of backbone")
    ax.set_xlabel("refiner steps K")
    ax.set_ylabel("ms per frame")
    ax.set_xscale("log")
    ax.set_xticks(ks, [str(k) for k in ks])
    ax.legend(fontsize=8)
    ax.set_title(f"refiner latency vs K ({a.threads} thread)")
    fig.tight_layout()
    fig.savefig(out / "bench_refiner.png", dpi=110)
    print(f"wrote {out / 'bench_refiner.json'} and {out / 'bench_refiner.png'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
