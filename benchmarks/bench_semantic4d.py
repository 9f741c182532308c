"""Latency of the semantic-4D model on this CPU: per-frame time vs clip length T (pairwise, O(T)) against a
global-attention variant (one self-attention block over all T frames' tokens, O(T^2)), and per-module parameters.

    .venv/bin/python benchmarks/bench_semantic4d.py [--json out.json] [--threads 1]
"""
from __future__ import annotations

import argparse
import json
import time

import torch


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", help="write the result here")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--lengths", default="24,96,384", help="pairwise clip lengths")
    ap.add_argument("--global-lengths", default="24,96", help="global-attention clip lengths (T=384: minutes)")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    from genie4d_core.semantic4d.encoders import EncoderConfig, build_encoder
    from genie4d_core.semantic4d.evaluate import measure_scaling
    from genie4d_core.semantic4d.model import ModelConfig, PairwiseModel

    t0 = time.perf_counter()
    res = measure_scaling(lengths=tuple(int(x) for x in a.lengths.split(",")),
                          global_lengths=tuple(int(x) for x in a.global_lengths.split(",") if x))
    enc = build_encoder(EncoderConfig())
    x = torch.rand(1, 3, *res["image_hw"])
    enc.encode(x)
    t = time.perf_counter()
    for _ in range(20):
        enc.encode(x)
    res["semantic_encoder"] = {"name": enc.name, "parameters": enc.n_parameters(),
                               "ms_per_frame": 1000 * (time.perf_counter() - t) / 20}
    res["model_parameters"] = PairwiseModel(ModelConfig()).parameter_counts()
    res["threads"] = a.threads
    res["wall_s"] = time.perf_counter() - t0
    print(json.dumps(res, indent=1))
    if a.json:
        with open(a.json, "w") as fh:
            json.dump(res, fh, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
