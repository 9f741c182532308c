"""``genie4d export``: a learned model as ONNX graphs, checked and compared with torch.

    genie4d export --model semantic4d --format onnx --out exports/semantic4d
    genie4d export --model refiner --out exports/refiner
    genie4d export --model world-model --out exports/world_model

Writes OUT/*.onnx (opset >= 17, dynamic batch), OUT/manifest.json and OUT/parity.json (max / mean |ONNX Runtime −
torch| on held-out inputs and both latencies at batch 1); prints one row per graph. The semantic4d and world_model
nodes run such a folder with ``backend:=onnxruntime onnx_dir:=OUT``.
"""
from __future__ import annotations

import argparse

PARITY_TOLERANCE = 1e-4
"""Largest |ONNX Runtime − torch| an export may show; above it the command fails (exit 1)."""


def cmd_export(args: argparse.Namespace) -> int:
    from genie4d_core.export.command import ExportRequest, export_model

    rep = export_model(ExportRequest(model=args.model, out_dir=args.out, checkpoint=args.checkpoint,
                                     labels=args.labels, backbone=args.backbone, height=args.height,
                                     width=args.width, opset=args.opset, repeats=args.repeats, threads=args.threads))
    hw = rep["image_hw"]
    print(f"{args.model} -> {args.out} (opset {rep['opset']}" + (f", {hw[1]}x{hw[0]} images" if hw else "") +
          f", {rep['threads']} thread(s), held-out seed {rep['held_out_seed']})")
    print(f"{'graph':<20} {'max |diff|':>11} {'mean |diff|':>12} {'torch ms':>9} {'onnxruntime ms':>15}")
    for name, g in rep["graphs"].items():
        print(f"{name:<20} {g['max_abs_diff']:>11.2e} {g['mean_abs_diff']:>12.2e} {g['torch_ms']:>9.2f} "
              f"{g['onnxruntime_ms']:>15.2f}")
    ok = rep["max_abs_diff"] <= PARITY_TOLERANCE
    print(f"parity: max |diff| {rep['max_abs_diff']:.2e} " + ("<=" if ok else ">") + f" {PARITY_TOLERANCE:g}"
          + ("" if ok else "  FAILED"))
    return 0 if ok else 1


def register(p: argparse.ArgumentParser) -> None:
    p.add_argument("--model", required=True, choices=("semantic4d", "refiner", "world-model"),  # bundle.MODELS
                   help="which learned model")
    p.add_argument("--format", default="onnx", choices=("onnx",), help="export format (onnx)")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--checkpoint", help="the model's checkpoint (default: the shipped one)")
    p.add_argument("--labels", help="semantic4d: label-probe checkpoint (default: the shipped one; 'none': no probe)")
    p.add_argument("--backbone", help="refiner: its backbone checkpoint (default: the shipped adapter_semloss.pt)")
    p.add_argument("--height", type=int, help="semantic4d/refiner: input rows (default: the training size)")
    p.add_argument("--width", type=int, help="semantic4d/refiner: input columns (default: the training size)")
    p.add_argument("--opset", type=int, default=17, help="ONNX opset (>= 17; default 17)")
    p.add_argument("--repeats", type=int, default=20, help="latency runs per backend and graph (default 20)")
    p.add_argument("--threads", type=int, default=1, help="intra-op threads of torch and ONNX Runtime (default 1)")
    p.set_defaults(func=cmd_export)
