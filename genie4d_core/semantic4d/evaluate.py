"""APD / EPE (3D point tracking) and Chamfer distance (reconstruction) of the semantic-4D model and baselines.

Metrics follow ``shared/reference/METRICS.md`` (St4RTrack protocol):

* :func:`apd_metrics`: query points = pixels valid in the clip's first (reference) frame; ground truth = their 3D
  positions at every frame of the clip in the reference camera frame; prediction = the tracking head's
  ^0X^0_j at the query pixels. One closed-form Sim(3) (Umeyama, ``eval.trajectory.umeyama``) over all T·N points
  (or ``median``: one median-norm-ratio scale, or ``none``); APD@δ = percentage of the T·N points within δ metres,
  δ ∈ {0.1, 0.3, 0.5, 1.0}; every frame counts (no occlusion mask); EPE = mean error [m]; the dynamic subset =
  tracks whose summed motion exceeds 0.01 m. APD values are PERCENT (0..100).
* :func:`chamfer`: accuracy (pred -> gt nearest neighbour), completion (gt -> pred), CD = ½(acc + comp), each
  distance clipped at 0.5 m, KD-tree (scipy) nearest neighbours; metres in, metres out.
* :func:`klt_tracks`: the classical baseline, pyramidal Lucas-Kanade (OpenCV) chained frame to frame from the
  reference pixels, lifted to 3D with the GROUND-TRUTH depth and GROUND-TRUTH poses (so it is an upper-bound-ish
  classical baseline; lost tracks hold their last 3D position).
"""
from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from genie4d_core.errors import ConfigError
from genie4d_core.eval.trajectory import umeyama
from genie4d_core.semantic4d.data import SequenceFrames, clip_frames, collate

APD_THRESHOLDS_M = (0.1, 0.3, 0.5, 1.0)
DYNAMIC_MOTION_M = 0.01
CHAMFER_CLIP_M = 0.5


def align_points(pred: np.ndarray, gt: np.ndarray, align: str = "sim3") -> tuple[np.ndarray, float]:
    """pred, gt (M, 3) corresponding -> (pred aligned (M, 3), scale). align: sim3 | median | none."""
    if align == "sim3":
        R, t, s = umeyama(pred, gt, with_scale=True)
        return s * pred @ R.T + t, float(s)
    if align == "median":
        s = float(np.median(np.linalg.norm(gt, axis=1)) / max(np.median(np.linalg.norm(pred, axis=1)), 1e-12))
        return pred * s, s
    if align == "none":
        return pred.copy(), 1.0
    raise ConfigError(f"unknown alignment {align!r}; expected sim3, median or none")


def apd_metrics(pred: np.ndarray, gt: np.ndarray, *, align: str = "sim3", dynamic: np.ndarray | None = None,
                thresholds: tuple[float, ...] = APD_THRESHOLDS_M) -> dict[str, float]:
    """pred, gt: (T, N, 3) tracks [m]; dynamic: (N,) bool (default: summed gt motion > 0.01 m).

    Returns apd_<δ> (percent) for each δ, apd_mean, epe_m, scale, n_points and the same ``*_dynamic`` over the
    dynamic tracks (alignment from all points; NaN where there are none)."""
    pred, gt = np.asarray(pred, float), np.asarray(gt, float)
    if pred.ndim != 3 or pred.shape[-1] != 3 or pred.shape != gt.shape:
        raise ConfigError(f"apd_metrics: pred and gt must both be (T, N, 3), got {pred.shape} and {gt.shape}")
    T, N, _ = pred.shape
    flat, s = align_points(pred.reshape(-1, 3), gt.reshape(-1, 3), align)
    err = np.linalg.norm(flat.reshape(T, N, 3) - gt, axis=2)  # (T, N)
    if dynamic is None:
        dynamic = np.linalg.norm(np.diff(gt, axis=0), axis=2).sum(axis=0) > DYNAMIC_MOTION_M if T > 1 else \
            np.zeros(N, bool)
    out: dict[str, float] = {"n_points": float(T * N), "scale": s}

    def fill(e: np.ndarray, suffix: str) -> None:
        for d in thresholds:
            out[f"apd_{d:.1f}{suffix}"] = 100.0 * float(np.mean(e <= d)) if e.size else float("nan")
        out[f"apd_mean{suffix}"] = (float(np.mean([out[f"apd_{d:.1f}{suffix}"] for d in thresholds]))
                                   if e.size else float("nan"))
        out[f"epe_m{suffix}"] = float(np.mean(e)) if e.size else float("nan")

    fill(err, "")
    fill(err[:, dynamic], "_dynamic")
    out["n_dynamic_tracks"] = float(np.sum(dynamic))
    return out


def chamfer(pred: np.ndarray, gt: np.ndarray, clip_m: float = CHAMFER_CLIP_M) -> dict[str, float]:
    """pred (N, 3), gt (M, 3) [m] -> accuracy_m, completion_m, chamfer_m (distances clipped at clip_m)."""
    from scipy.spatial import cKDTree

    pred, gt = np.asarray(pred, float).reshape(-1, 3), np.asarray(gt, float).reshape(-1, 3)
    if len(pred) == 0 or len(gt) == 0:
        raise ConfigError(f"chamfer: empty point set (pred {len(pred)}, gt {len(gt)})")
    acc = np.minimum(cKDTree(gt).query(pred)[0], clip_m).mean()
    comp = np.minimum(cKDTree(pred).query(gt)[0], clip_m).mean()
    return {"accuracy_m": float(acc), "completion_m": float(comp), "chamfer_m": float(0.5 * (acc + comp))}


def query_pixels(valid: np.ndarray, step: int) -> np.ndarray:
    """(N, 2) int (u, v) pixels on a step grid where valid (H, W) is true."""
    v, u = np.mgrid[step // 2: valid.shape[0]: step, step // 2: valid.shape[1]: step]
    keep = valid[v, u]
    return np.stack([u[keep], v[keep]], axis=1)


@dataclass
class ClipPrediction:
    track: np.ndarray
    """(T, 3, H, W) ^0X^0_j of every clip frame j."""
    recon: np.ndarray
    """(T, 3, H, W) ^0X^j_j."""
    latency_s: float
    """Mean wall time per frame (pair): semantic features (once per new frame, cached) + model forward; the
    ground-truth rendering is not timed."""


class ModelRunner:
    """Pairwise inference of a trained model over a clip (reference = the clip's first frame): O(T)."""

    def __init__(self, model, cfg) -> None:
        from genie4d_core.semantic4d.encoders import FeatureCache, build_encoder

        self.model, self.cfg = model.eval(), cfg
        self.feats = FeatureCache(build_encoder(cfg.encoder)) if cfg.model.use_adapter else None

    @torch.no_grad()
    def predict(self, frames: SequenceFrames, clip: list[int]) -> ClipPrediction:
        ref = clip[0]
        tr, rc = [], []
        busy = 0.0
        for j in clip:
            b = collate([frames.pair(ref, j)])
            t0 = time.perf_counter()
            si = sj = None
            if self.feats is not None:
                si = self.feats.get((frames.seed, ref), b["img_i"][0])[None]
                sj = self.feats.get((frames.seed, j), b["img_j"][0])[None]
            o = self.model(b["img_i"], b["img_j"], si, sj)
            busy += time.perf_counter() - t0
            tr.append(o.X_track[0].numpy())
            rc.append(o.X_recon[0].numpy())
        return ClipPrediction(np.stack(tr), np.stack(rc), busy / len(clip))


def ground_truth_clip(frames: SequenceFrames, clip: list[int]) -> dict[str, np.ndarray]:
    """(T,3,H,W) track / recon ground truth, (T,H,W) valid of each frame j, (H,W) valid of the reference."""
    ps = [frames.pair(clip[0], j) for j in clip]
    return {"track": np.stack([p["X_track"].numpy() for p in ps]),
            "recon": np.stack([p["X_recon"].numpy() for p in ps]),
            "valid_j": np.stack([p["valid_j"].numpy() for p in ps]),
            "valid_ref": ps[0]["valid_i"].numpy()}


def klt_tracks(frames: SequenceFrames, clip: list[int], uv0: np.ndarray) -> np.ndarray:
    """(T, N, 3) classical KLT tracks of the query pixels uv0 (N, 2) in the reference camera frame [m], lifted
    with ground-truth depth + poses; a lost track holds its last 3D position."""
    import cv2

    from genie4d_core.geometry import T_inverse

    def gray(k: int) -> np.ndarray:
        img = (frames.frame(k)["image"].transpose(1, 2, 0) * 255).astype(np.uint8)
        return cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)

    T_ref_w = T_inverse(frames.frame(clip[0])["T_world_cam"])
    K = frames.K
    pts = uv0.astype(np.float32).reshape(-1, 1, 2)
    alive = np.ones(len(uv0), bool)
    out = np.zeros((len(clip), len(uv0), 3))
    prev = gray(clip[0])
    last = None
    for t, k in enumerate(clip):
        if t > 0:
            cur = gray(k)
            nxt, st, _ = cv2.calcOpticalFlowPyrLK(prev, cur, pts, None, winSize=(15, 15), maxLevel=3)
            alive &= st.reshape(-1).astype(bool)
            pts = np.where(alive[:, None, None], nxt, pts)
            prev = cur
        uv = pts.reshape(-1, 2)
        ui = np.clip(np.round(uv[:, 0]).astype(int), 0, frames.W - 1)
        vi = np.clip(np.round(uv[:, 1]).astype(int), 0, frames.H - 1)
        inside = (uv[:, 0] >= 0) & (uv[:, 0] <= frames.W - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= frames.H - 1)
        z = frames.frame(k)["depth"][vi, ui]
        ok = alive & inside & (z > 0)
        alive &= inside
        Xc = np.stack([(uv[:, 0] - K[0, 2]) / K[0, 0] * z, (uv[:, 1] - K[1, 2]) / K[1, 1] * z, z], axis=1)
        T = T_ref_w @ frames.frame(k)["T_world_cam"]
        X = Xc @ T[:3, :3].T + T[:3, 3]
        if last is None:
            last = X.copy()
        X = np.where(ok[:, None], X, last)
        out[t] = X
        last = X
    return out


def sample_at(maps: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """maps (T, 3, H, W), uv (N, 2) int -> (T, N, 3)."""
    return maps[:, :, uv[:, 1], uv[:, 0]].transpose(0, 2, 1)


def recon_chamfer(pred: np.ndarray, gt: np.ndarray, valid: np.ndarray, step: int = 2) -> dict[str, float]:
    """Per-frame Chamfer of the reconstruction head (T,3,H,W) against ground truth, valid (T,H,W); one Sim(3)
    (Umeyama on the per-pixel correspondences of all frames) aligns the prediction; mean over frames."""
    sub = (slice(None), slice(None), slice(None, None, step), slice(None, None, step))
    P, G, V = pred[sub], gt[sub], valid[:, ::step, ::step]
    p_all = P.transpose(0, 2, 3, 1)[V]
    g_all = G.transpose(0, 2, 3, 1)[V]
    R, t, s = umeyama(p_all, g_all, with_scale=True)
    res = []
    for k in range(len(P)):
        pk = P[k].transpose(1, 2, 0)[V[k]]
        gk = G[k].transpose(1, 2, 0)[V[k]]
        if len(pk) and len(gk):
            res.append(chamfer(s * pk @ R.T + t, gk))
    return {key: float(np.mean([r[key] for r in res])) for key in res[0]} if res else {}


@dataclass(frozen=True)
class EvalConfig:
    """The held-out benchmark of ``evaluate_semantic4d``."""

    preset: str = "tum-dynamic"
    """Synthetic preset (dynamic scenes)."""
    seeds: tuple[int, ...] = (1000, 1001)
    """Held-out generator seeds (>= 1000, disjoint from training)."""
    duration_s: float = 5.0
    """Sequence length [s]."""
    resolution_scale: float = 0.25
    """Image scale (must match the checkpoints' training resolution)."""
    clip_len: int = 24
    """Frames per clip."""
    clips: tuple[tuple[int, int], ...] = ((0, 2), (40, 4), (100, 1))
    """(start frame, stride) of each evaluated clip per sequence."""
    query_step: int = 4
    """Query pixels on a grid with this step (valid in the reference frame)."""


def _merge(ms: list[dict[str, float]]) -> dict[str, float]:
    keys = ms[0].keys()
    return {k: float(np.nanmean([m[k] for m in ms])) for k in keys}


def evaluate_semantic4d(checkpoints: dict[str, str | Path], cfg: EvalConfig | None = None,
                        with_classical: bool = True) -> dict:
    """Evaluate every variant checkpoint (``{"baseline": path, "adapter": path, "adapter_semloss": path}``, any
    subset) and the classical KLT baseline on the held-out clips. Returns the issue's JSON layout:
    ``{"variants": {name: M}, "runtime": {...}, "benchmark": {...}}`` with M holding apd_0.1, apd_0.3, apd_0.5,
    apd_1, apd_mean, epe_m, apd_0.3_dynamic, epe_m_dynamic, chamfer_cm (model variants), averaged over clips."""
    from genie4d_core.semantic4d.train import load_checkpoint

    cfg = cfg or EvalConfig()
    runners = {}
    params = {}
    for name, path in checkpoints.items():
        model, mcfg, _ = load_checkpoint(path)
        runners[name] = ModelRunner(model, mcfg)
        params[name] = model.parameter_counts()
    per: dict[str, list[dict]] = {n: [] for n in [*(["classical"] if with_classical else []), *runners]}
    lat: dict[str, list[float]] = {n: [] for n in runners}
    for seed in cfg.seeds:
        frames = SequenceFrames(cfg.preset, seed, cfg.duration_s, cfg.resolution_scale)
        for start, stride in cfg.clips:
            clip = clip_frames(frames.n_frames, start, stride, cfg.clip_len)
            gt = ground_truth_clip(frames, clip)
            uv = query_pixels(gt["valid_ref"], cfg.query_step)
            g = sample_at(gt["track"], uv)
            if with_classical:
                per["classical"].append(apd_metrics(klt_tracks(frames, clip, uv), g))
            for name, r in runners.items():
                pr = r.predict(frames, clip)
                m = apd_metrics(sample_at(pr.track, uv), g)
                ch = recon_chamfer(pr.recon, gt["recon"], gt["valid_j"])
                m["chamfer_cm"] = 100.0 * ch["chamfer_m"]
                m["chamfer_accuracy_cm"] = 100.0 * ch["accuracy_m"]
                m["chamfer_completion_cm"] = 100.0 * ch["completion_m"]
                per[name].append(m)
                lat[name].append(pr.latency_s)
    variants = {n: _merge(ms) for n, ms in per.items() if ms}
    return {"variants": variants,
            "runtime": {n: {"ms_per_frame": 1000.0 * float(np.mean(v)), "parameters": params[n]}
                        for n, v in lat.items()},
            "benchmark": {"preset": cfg.preset, "seeds": list(cfg.seeds), "clips": [list(c) for c in cfg.clips],
                          "clip_len": cfg.clip_len, "query_step": cfg.query_step,
                          "resolution_scale": cfg.resolution_scale, "alignment": "Sim(3) Umeyama over all T*N",
                          "apd_unit": "percent", "classical": "KLT (OpenCV pyramidal LK, chained) lifted with "
                                                              "ground-truth depth and poses"}}


def write_json(result: dict, path: str | Path) -> Path:
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(json.dumps(result, indent=1))
    return p


# --- `genie4d eval all` stages (genie4d_core.eval.suite) -------------------------------------------------------------
CHECKPOINT_DIR = Path(__file__).resolve().parent / "checkpoints"
VARIANT_ROWS = (("classical", "classical: KLT + ground-truth depth and poses"),
                ("baseline", "baseline (St4RTrack-style pairwise, no adapter)"),
                ("adapter", "+ Semantic Injection Adapter (EfficientNet-Lite0 features)"),
                ("adapter_semloss", "+ semantic-consistency loss"))


def shipped_checkpoints(directory: str | Path = CHECKPOINT_DIR) -> dict[str, Path]:
    """The variant checkpoints present in ``directory`` (``<variant>.pt``); absent variants are left out."""
    d = Path(directory)
    return {v: d / f"{v}.pt" for v, _ in VARIANT_ROWS[1:] if (d / f"{v}.pt").is_file()}


def _suite_result(ctx) -> dict:
    key = "semantic4d_eval"
    if key not in ctx.cache:
        seeds = tuple(s for s in ctx.seeds) or EvalConfig().seeds
        ctx.cache[key] = evaluate_semantic4d(shipped_checkpoints(), EvalConfig(seeds=seeds))
    return ctx.cache[key]


def _table(ctx, key: str, title: str, columns: list[str], fields: list[str], formats: dict[str, str]):
    from genie4d_core.eval.suite import Table

    res = _suite_result(ctx)
    rows = []
    for v, label in VARIANT_ROWS:
        m = res["variants"].get(v)
        if m is not None:
            rows.append([label, *[m.get(f) for f in fields]])
    b = res["benchmark"]
    data = (f"genie4d synthetic {b['preset']} seeds {', '.join(map(str, b['seeds']))}, clips (start, stride) "
            f"{b['clips']} x {b['clip_len']} frames, resolution scale {b['resolution_scale']}, query grid step "
            f"{b['query_step']} px")
    return Table(key, title, columns, rows, formats=formats,
                 meta={"machine": ctx.machine, "data": data, "alignment": b["alignment"], "command": ctx.command,
                       "notes": "APD in percent. " + b["classical"] + ". Checkpoints: "
                                + ", ".join(str(p.name) for p in shipped_checkpoints().values())})


def evaluate_tracking(ctx):
    """Suite stage ``apd``: APD@0.1/0.3/0.5/mean, EPE, dynamic subset per variant."""
    return _table(ctx, "apd", "3D point tracking APD (classical baseline, model variants)",
                  ["variant", "APD@0.1 %", "APD@0.3 %", "APD@0.5 %", "APD mean %", "EPE m", "APD@0.3 dyn %"],
                  ["apd_0.1", "apd_0.3", "apd_0.5", "apd_mean", "epe_m", "apd_0.3_dynamic"],
                  {c: ".1f" for c in ("APD@0.1 %", "APD@0.3 %", "APD@0.5 %", "APD mean %", "APD@0.3 dyn %")}
                  | {"EPE m": ".3f"})


def evaluate_reconstruction(ctx):
    """Suite stage ``chamfer``: Chamfer of the reconstruction head per model variant."""
    from genie4d_core.eval.suite import Table

    t = _table(ctx, "chamfer", "Dense reconstruction Chamfer distance",
               ["variant", "accuracy cm", "completion cm", "CD cm"],
               ["chamfer_accuracy_cm", "chamfer_completion_cm", "chamfer_cm"],
               {"accuracy cm": ".2f", "completion cm": ".2f", "CD cm": ".2f"})
    t.rows = [r for r in t.rows if r[1] is not None]
    return t if t.rows else Table(t.key, t.title, status="not_available", reason="no model checkpoint")


def evaluate_ablation(ctx):
    """Suite stage ``ablation``: baseline -> + adapter -> + semantic loss (APD@0.3, CD)."""
    t = _table(ctx, "ablation", "Ablation (Semantic Injection Adapter, semantic loss; refiner: issue #8)",
               ["variant", "APD@0.3 %", "CD cm"], ["apd_0.3", "chamfer_cm"],
               {"APD@0.3 %": ".1f", "CD cm": ".2f"})
    t.meta["notes"] += (". One training seed per variant; differences of about 1.5 points APD@0.3 are within the "
                        "training-seed spread measured in semantic4d/checkpoints/README.md")
    return t


@torch.no_grad()
def measure_scaling(model_cfg=None, lengths: tuple[int, ...] = (24, 96, 384),
                    global_lengths: tuple[int, ...] = (24, 96), hw: tuple[int, int] = (120, 160),
                    max_pairs: int | None = None) -> dict:
    """Per-frame latency [ms] vs clip length T: pairwise inference (every frame j paired with the reference: O(T))
    against a global-attention variant (one self-attention block over the tokens of ALL T frames after the shared
    encoder: O(T^2) attention). Random images; ``max_pairs`` caps the pairwise frames timed per T (None = all T).
    Lengths for the global variant are kept small: at T = 384 (115 k tokens) one block takes minutes on a CPU."""
    from genie4d_core.semantic4d.model import ModelConfig, PairwiseModel, SelfBlock

    cfg = model_cfg or ModelConfig(use_adapter=False)
    model = PairwiseModel(cfg).eval()
    H, W = hw
    ref = torch.rand(1, 3, H, W)
    out: dict = {"pairwise_ms_per_frame": {}, "global_ms_per_frame": {}, "image_hw": [H, W],
                 "tokens_per_frame": (H // cfg.patch_size) * (W // cfg.patch_size)}
    model(ref, ref)  # warm-up
    for T in lengths:
        n = T if max_pairs is None else min(T, max_pairs)
        t0 = time.perf_counter()
        for _ in range(n):
            model(ref, torch.rand(1, 3, H, W))
        out["pairwise_ms_per_frame"][str(T)] = 1000.0 * (time.perf_counter() - t0) / n
    blk = SelfBlock(cfg.dim, cfg.heads, cfg.mlp_ratio).eval()
    for T in global_lengths:
        t0 = time.perf_counter()
        toks = torch.cat([model.encode_frame(torch.rand(1, 3, H, W))[0] for _ in range(T)], dim=1)
        blk(toks)
        out["global_ms_per_frame"][str(T)] = 1000.0 * (time.perf_counter() - t0) / T
    return out


def evaluate_latency(ctx):
    """Suite stage ``latency``: per-frame latency vs T, pairwise vs global attention (this CPU)."""
    from genie4d_core.eval.suite import Table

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
