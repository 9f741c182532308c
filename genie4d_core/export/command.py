"""``genie4d export``: load a model (the shipped checkpoint by default), write its bundle (:mod:`.bundle`), check
it against torch on held-out inputs and write ``parity.json``. Kept apart from :mod:`.bundle`, which the runners
import to load graphs, because this command loads the world model's data and checkpoints (the runners' packages)."""
from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from functools import partial
from pathlib import Path

import torch
from torch import nn

from genie4d_core.errors import ConfigError
from genie4d_core.export.bundle import (
    HELD_OUT_SEED,
    MODELS,
    check_bundle,
    held_out_images,
    load_bundle,
    refiner_specs,
    semantic4d_specs,
    world_model_specs,
    write_bundle,
)
from genie4d_core.export.graphs import inputs_of
from genie4d_core.export.onnx_graph import OPSET, GraphSpec

log = logging.getLogger(__name__)


def _semantic4d_sets(specs: list[GraphSpec], images: torch.Tensor) -> dict[str, list[tuple]]:
    """Held-out input sets for each semantic-4D graph: batches of 1 and 2 built from ``images`` through the torch
    pieces (each graph sees the inputs its predecessor gives it)."""
    by = {s.name: s for s in specs}
    sets: dict[str, list[tuple]] = {}
    batches = [images[:1], images[1:3]]
    sems = [by["semantic_encoder"].run_torch((b,))[0] if "semantic_encoder" in by else None for b in batches]
    if "semantic_encoder" in by:
        sets["semantic_encoder"] = [(b,) for b in batches]
    tok_sets = [(b, s) if s is not None and len(by["frame_tokens"].input_names) == 2 else (b,)
                for b, s in zip(batches, sems, strict=True)]
    sets["frame_tokens"] = tok_sets
    toks = [by["frame_tokens"].run_torch(ts)[0] for ts in tok_sets]
    other = [by["frame_tokens"].run_torch(((images[3:4] if len(b) == 1 else images[2:4]),
                                           *ts[1:]))[0] for b, ts in zip(batches, tok_sets, strict=True)]
    n_dec = len(by["pair_decoder"].input_names)
    sets["pair_decoder"] = [(t, o, b, b)[:n_dec] for t, o, b in zip(toks, other, batches, strict=True)]
    n_bb = len(by["backbone"].input_names)
    sets["backbone"] = [(b, b.flip(0), s, s.flip(0))[:n_bb] if s is not None else (b, b.flip(0))
                        for b, s in zip(batches, sems, strict=True)]
    if "label_probe" in by:
        sets["label_probe"] = [(s, b) for b, s in zip(batches, sems, strict=True)]
    return sets


def _refiner_sets(specs: list[GraphSpec], model: nn.Module, sem_fn, images: torch.Tensor) -> dict[str, list[tuple]]:
    from genie4d_core.semantic4d.refiner import pointmap_scale, tokens_to_grid

    by = {s.name: s for s in specs}
    sets: dict[str, list[tuple]] = {"refiner_condition": [], "refiner_denoise": []}
    gen = torch.Generator().manual_seed(HELD_OUT_SEED)
    for a, b in ((images[:1], images[3:4]), (images[:2], images[2:4])):
        with torch.no_grad():
            o = model(a, b, sem_fn(a), sem_fn(b))
        H, W = o.X_track.shape[-2:]
        xc = torch.cat([o.X_track, o.X_recon], dim=1)
        ins = (xc / pointmap_scale(xc), tokens_to_grid(o.F_fused_i, H, W), tokens_to_grid(o.F_fused_j, H, W))
        sets["refiner_condition"].append(ins)
        cond = by["refiner_condition"].run_torch(ins)
        z = torch.randn(by["refiner_denoise"].example[0].shape[1:], generator=gen).expand(len(a), -1, -1, -1)
        t = torch.full((len(a),), 300, dtype=torch.long)
        sets["refiner_denoise"].append((z.contiguous(), t, *cond))
    return sets


def _world_model_sets(specs: list[GraphSpec], model: nn.Module, cfg) -> dict[str, list[tuple]]:
    from genie4d_core.worldmodel.data import DataConfig, WindowSampler, build_dataset
    from genie4d_core.worldmodel.model import pair_motion

    data = DataConfig(seeds=(HELD_OUT_SEED,), duration_s=6.0, n_points=cfg.data.n_points)
    trajs = build_dataset(data)
    if not trajs:
        raise ConfigError(f"held-out scene {HELD_OUT_SEED} has no moving object to draw world-model inputs from")
    sampler = WindowSampler(trajs, cfg.window, seed=HELD_OUT_SEED, augment=None, **cfg.model.frame_kwargs())
    pts = torch.from_numpy(sampler.sample(2)["points"])  # (2, L, n, 3)
    sets: dict[str, list[tuple]] = {k: [] for k in ("state_encoder", "latent_action", "predictor", "point_decoder")}
    C = model.cfg.context
    for b in (1, 2):
        p = pts[:b]
        with torch.no_grad():
            z = model.encoder(p)  # (b, L, T, d)
            motion = pair_motion(p[:, 1], p[:, 2]) if model.cfg.lam_motion else None
            seen, vq = inputs_of(model.lam.net, partial(model.lam, z[:, 1], z[:, 2], motion))
        sets["state_encoder"].append((p[:, 0].contiguous(),))
        sets["latent_action"].append((seen[0],))
        sets["predictor"].append((z[:, 2 - C + 1:3].contiguous() if C <= 3 else torch.stack([z[:, 0]] * C, 1),
                                  vq.quantized.detach()))
        sets["point_decoder"].append((z[:, 2].contiguous(),))
    return sets


# --- the command -----------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ExportRequest:
    """What ``genie4d export`` was asked for."""

    model: str
    out_dir: str
    checkpoint: str | None = None
    """semantic4d: the pairwise model (default the shipped one); refiner: the refiner checkpoint (default the
    shipped one); world-model: the world model (default the shipped one)."""
    labels: str | None = None
    """semantic4d: the label probe (default the shipped one; 'none' = no probe graph)."""
    backbone: str | None = None
    """refiner: its backbone (default the shipped adapter_semloss.pt)."""
    height: int | None = None
    width: int | None = None
    """semantic4d / refiner: the fixed input size (default the model's training size)."""
    opset: int = OPSET
    repeats: int = 20
    """Latency runs per backend and graph."""
    threads: int = 1
    """Intra-op threads of both torch and ONNX Runtime in the latency comparison (the nodes run 1)."""


def export_model(req: ExportRequest) -> dict:
    """Export, check, compare; writes OUT/{*.onnx, manifest.json, parity.json}; returns the parity report."""
    if req.model not in MODELS:
        raise ConfigError(f"--model {req.model!r}: expected one of {', '.join(MODELS)}")
    torch.set_num_threads(max(1, req.threads))
    out = Path(req.out_dir)
    if req.model == "world-model":
        from genie4d_core.worldmodel.evaluate import DEFAULT_CHECKPOINT
        from genie4d_core.worldmodel.train import load_checkpoint

        ck = req.checkpoint or str(DEFAULT_CHECKPOINT)
        model, cfg, _ = load_checkpoint(ck)
        specs = world_model_specs(model, cfg.data.n_points)
        held = _world_model_sets(specs, model, cfg)
        sources, hw = {"world_model": ck}, None
    else:
        s4 = _load_semantic4d(req)
        model, encoder, probe, hw = s4["model"], s4["encoder"], s4["probe"], s4["hw"]
        images = held_out_images(s4["preset"], s4["scale"], model.cfg.patch_size, hw)
        hw = tuple(images.shape[-2:])
        if req.model == "semantic4d":
            specs = semantic4d_specs(model, encoder, probe, hw)
            held = _semantic4d_sets(specs, images)
            sources = {"semantic4d": s4["checkpoint"]}
            if probe is not None:
                sources["labels"] = s4["labels"]
        else:
            from genie4d_core.semantic4d.refiner import load_refiner

            refiner = load_refiner(req.checkpoint)
            if refiner is None:
                raise ConfigError("no refiner checkpoint is installed; pass --checkpoint")
            refiner.check_backbone(model)

            def sem_fn(x: torch.Tensor) -> torch.Tensor | None:
                return encoder.encode(x) if encoder is not None and model.cfg.use_adapter else None

            with torch.no_grad():
                o = model(images[:1], images[3:4], sem_fn(images[:1]), sem_fn(images[3:4]))
            specs = refiner_specs(refiner, o, o.F_fused_i, o.F_fused_j)
            held = _refiner_sets(specs, model, sem_fn, images)
            sources = {"refiner": str(refiner.path), "semantic4d": s4["checkpoint"]}
    log.info("exporting %d graph(s) of %s to %s", len(specs), req.model, out)
    manifest = write_bundle(req.model, specs, out, sources, hw, req.opset)
    graphs = load_bundle(out, req.model, threads=req.threads)
    report = {"model": req.model, "image_hw": manifest["image_hw"], "opset": req.opset, "threads": req.threads,
              "held_out_seed": HELD_OUT_SEED, "graphs": check_bundle(specs, graphs, held, req.repeats)}
    diffs = [g["max_abs_diff"] for g in report["graphs"].values()]
    report["max_abs_diff"] = float(max(diffs))
    (out / "parity.json").write_text(json.dumps(report, indent=1))
    return report


def _load_semantic4d(req: ExportRequest) -> dict:
    from genie4d_core.semantic4d.encoders import build_encoder
    from genie4d_core.semantic4d.labels import DEFAULT_CHECKPOINT as LABELS
    from genie4d_core.semantic4d.labels import load_probe
    from genie4d_core.semantic4d.refiner_train import DEFAULT_BACKBONE as DEFAULT_CHECKPOINT
    from genie4d_core.semantic4d.train import load_checkpoint

    ck = (req.backbone if req.model == "refiner" else req.checkpoint) or str(DEFAULT_CHECKPOINT)
    model, tcfg, _ = load_checkpoint(ck)
    probe, labels = None, None
    if req.model == "semantic4d" and (req.labels or "") != "none":
        labels = req.labels or str(LABELS)
        probe, _, _ = load_probe(labels)
    encoder = None
    if model.cfg.use_adapter or probe is not None:
        enc_cfg = tcfg.encoder if model.cfg.use_adapter else probe.cfg.encoder
        if probe is not None and probe.cfg.encoder != enc_cfg:
            raise ConfigError(f"label probe reads encoder {probe.cfg.encoder} but the model uses {enc_cfg}")
        encoder = build_encoder(enc_cfg)
    hw = None
    if req.height is not None or req.width is not None:
        if req.height is None or req.width is None:
            raise ConfigError("--height and --width go together")
        p = model.cfg.patch_size
        if req.height % p or req.width % p or req.height < p or req.width < p:
            raise ConfigError(f"--height/--width must be positive multiples of the patch size {p}")
        hw = (req.height, req.width)
    return {"model": model, "encoder": encoder, "probe": probe, "hw": hw, "checkpoint": ck, "labels": labels,
            "preset": tcfg.data.preset, "scale": tcfg.data.resolution_scale}
