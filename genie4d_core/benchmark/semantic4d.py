"""``genie4d eval all`` stages of the semantic-4D model: tracking APD, APD by depth, Chamfer, ablation, latency vs
T and the diffusion refiner, as :class:`~genie4d_core.benchmark.table.Table` rows from one
:func:`~genie4d_core.semantic4d.evaluate.evaluate_semantic4d` run (cached in the suite context)."""
from __future__ import annotations

from pathlib import Path

from genie4d_core.benchmark.table import Table
from genie4d_core.semantic4d.evaluate import (
    VARIANT_ROWS,
    EvalConfig,
    evaluate_semantic4d,
    measure_scaling,
    shipped_checkpoints,
)
from genie4d_core.semantic4d.figures import depth_breakdown_figure, refiner_curve_figure
from genie4d_core.semantic4d.metrics import depth_bin_labels


def _suite_result(ctx) -> dict:
    key = "semantic4d_eval"
    if key not in ctx.cache:
        seeds = tuple(s for s in ctx.seeds) or EvalConfig().seeds
        ctx.cache[key] = evaluate_semantic4d(shipped_checkpoints(), EvalConfig(seeds=seeds))
    return ctx.cache[key]


def _table(ctx, key: str, title: str, columns: list[str], fields: list[str], formats: dict[str, str],
           labels: dict[str, str] | None = None):
    res = _suite_result(ctx)
    rows = []
    for v, label in VARIANT_ROWS:
        label = (labels or {}).get(v, label)
        m = res["variants"].get(v)
        if m is not None:
            rows.append([label, *[m.get(f) for f in fields]])
    b = res["benchmark"]
    data = (f"genie4d synthetic {b['preset']} seeds {', '.join(map(str, b['seeds']))}, clips (start, stride) "
            f"{b['clips']} x {b['clip_len']} frames, resolution scale {b['resolution_scale']}, query grid step "
            f"{b['query_step']} px")
    return Table(key, title, columns, rows, formats=formats,
                 meta={"machine": ctx.machine, "data": data, "alignment": b["alignment"], "command": ctx.command,
                       "notes": "APD in percent. " + b["classical"]
                                + (f"; classical_slam: {b['classical_slam']}" if "classical_slam" in res["variants"]
                                   else "") + ". Checkpoints: "
                                + ", ".join(str(p.name) for p in shipped_checkpoints().values())
                                + _refiner_note(res)})


def _refiner_note(res: dict) -> str:
    info = res.get("refiner", {})
    if not info.get("used"):
        return f". Diffusion refiner: {info.get('note', 'not evaluated')}"
    return (f". Full = {info['base_variant']} + diffusion refiner ({Path(info['checkpoint']).name}, "
            f"K = {info['default_steps']} DDIM steps, eta = {info['eta']})")


def evaluate_tracking(ctx):
    """Suite stage ``apd``: APD@0.1/0.3/0.5/mean, EPE, dynamic subset per variant."""
    return _table(ctx, "apd", "3D point tracking APD (classical baseline, model variants)",
                  ["variant", "APD@0.1 %", "APD@0.3 %", "APD@0.5 %", "APD mean %", "EPE m", "APD@0.3 dyn %"],
                  ["apd_0.1", "apd_0.3", "apd_0.5", "apd_mean", "epe_m", "apd_0.3_dynamic"],
                  {c: ".1f" for c in ("APD@0.1 %", "APD@0.3 %", "APD@0.5 %", "APD mean %", "APD@0.3 dyn %")}
                  | {"EPE m": ".3f"})


def evaluate_tracking_by_depth(ctx):
    """Suite stage ``apd_depth``: APD@0.3 of the static tracks per reference-depth bin and variant (+ PNG)."""
    labels = depth_bin_labels()
    t = _table(ctx, "apd_depth", "Static-track APD@0.3 by reference depth (classical baseline, model variants)",
               ["variant", *[f"APD@0.3 {b} %" for b in labels]], [f"apd_0.3_{b}" for b in labels],
               {f"APD@0.3 {b} %": ".1f" for b in labels})
    bd = _suite_result(ctx)["depth_breakdown"]
    if bd["variants"]:
        share = next(iter(bd["variants"].values()))["share"]
        t.meta["notes"] += (". Static query tracks binned by their ground-truth depth in the reference frame; share "
                            "of all query tracks per bin: " + ", ".join(f"{b} {s:.0f} %" for b, s in
                                                                       zip(labels, share, strict=True)))
        png = "apd_by_depth.png"
        depth_breakdown_figure(_suite_result(ctx), Path(ctx.out_dir) / png)
        t.figures = [png]
    return t


def evaluate_reconstruction(ctx):
    """Suite stage ``chamfer``: Chamfer of the reconstruction head per model variant."""
    t = _table(ctx, "chamfer", "Dense reconstruction Chamfer distance",
               ["variant", "accuracy cm", "completion cm", "CD cm"],
               ["chamfer_accuracy_cm", "chamfer_completion_cm", "chamfer_cm"],
               {"accuracy cm": ".2f", "completion cm": ".2f", "CD cm": ".2f"},
               labels={"adapter_semloss": "w/o Diffusion (+ semantic-consistency loss)",
                       "full": "Full (+ Diffusion refine)"})
    t.rows = [r for r in t.rows if r[1] is not None]
    return t if t.rows else Table(t.key, t.title, status="not_available", reason="no model checkpoint")


def evaluate_ablation(ctx):
    """Suite stage ``ablation``: baseline -> + adapter -> + semantic loss -> + diffusion refine (APD@0.3, CD)."""
    t = _table(ctx, "ablation", "Ablation (Semantic Injection Adapter, semantic loss, diffusion refiner)",
               ["variant", "APD@0.3 %", "CD cm"], ["apd_0.3", "chamfer_cm"],
               {"APD@0.3 %": ".1f", "CD cm": ".2f"})
    t.meta["notes"] += (". One training seed per variant; differences of about 1.5 points APD@0.3 are within the "
                        "training-seed spread in docs/experiments/semantic4d_checkpoints")
    return t


def evaluate_latency(ctx):
    """Suite stage ``latency``: per-frame latency vs T, pairwise vs global attention (this CPU)."""
    r = measure_scaling()
    rows = []
    for T, ms in r["pairwise_ms_per_frame"].items():
        rows.append([int(T), ms, r["global_ms_per_frame"].get(T)])
    return Table("latency", "Latency vs sequence length T (pairwise vs global attention)",
                 ["T frames", "pairwise ms/frame", "global attention ms/frame"], rows,
                 formats={"T frames": "d", "pairwise ms/frame": ".1f", "global attention ms/frame": ".1f"},
                 meta={"machine": ctx.machine, "data": f"random {r['image_hw']} images, "
                                                      f"{r['tokens_per_frame']} tokens per frame",
                       "alignment": "n/a", "command": ctx.command,
                       "notes": "global attention: encoder per frame + ONE self-attention block over all T frames' "
                                "tokens (not measured at T = 384: minutes per block on this CPU)"})


def evaluate_refiner(ctx):
    """Suite stage ``refiner``: accuracy and refiner latency per frame vs the number of steps K (+ PNG curve)."""
    res = _suite_result(ctx)
    info = res.get("refiner", {})
    if not info.get("used"):
        return Table("refiner", "Diffusion refiner: accuracy and latency vs K", status="not_available",
                     reason=info.get("note", "no refiner"))
    png = "refiner_vs_steps.png"
    refiner_curve_figure(res, Path(ctx.out_dir) / png)
    rows = [[p["K"], p["chamfer_cm"], p["apd_0.3"], p["apd_mean"], p["refiner_ms_per_frame"],
             100.0 * p["ratio_to_backbone"]] for p in info["curve"]]
    rows.insert(0, ["0 (w/o Diffusion)", info["chamfer_cm"]["w/o Diffusion"], info["apd_0.3"]["w/o Diffusion"],
                    info["apd_mean"]["w/o Diffusion"], 0.0, 0.0])
    b = res["benchmark"]
    return Table("refiner", "Diffusion refiner: accuracy and latency vs K",
                 ["K steps", "CD cm", "APD@0.3 %", "APD mean %", "refiner ms/frame", "% of backbone"], rows,
                 formats={"CD cm": ".2f", "APD@0.3 %": ".1f", "APD mean %": ".1f", "refiner ms/frame": ".2f",
                          "% of backbone": ".1f"},
                 meta={"machine": ctx.machine, "command": ctx.command, "alignment": b["alignment"],
                       "data": f"genie4d synthetic {b['preset']} seeds {', '.join(map(str, b['seeds']))}",
                       "notes": f"backbone = {info['base_variant']} (features + forward) "
                                f"{info['backbone_ms_per_frame']:.1f} ms/frame in the same run; deterministic DDIM "
                                f"(eta = {info['eta']}); the shipped default is K = {info['default_steps']}"},
                 figures=[png])
