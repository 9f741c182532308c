"""APD / EPE (3D point tracking) and Chamfer distance (reconstruction) of the semantic-4D model and baselines.

Metrics follow ``docs/metrics.md`` (St4RTrack protocol):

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
  classical baseline; lost tracks hold their last 3D position) — row ``classical`` — and, row
  ``classical_model_depth``, the same 2D tracks lifted with the full model's reconstruction head (the same depth
  and camera motion the model's own tracks have: what the tracking head adds over 2D tracking).
"""
from __future__ import annotations

import itertools
import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from genie4d_core.errors import ConfigError
from genie4d_core.eval.trajectory import umeyama
from genie4d_core.semantic4d.data import SequenceFrames, clip_frames, collate
from genie4d_core.viz.mpl import save_figure

APD_THRESHOLDS_M = (0.1, 0.3, 0.5, 1.0)
DYNAMIC_MOTION_M = 0.01
CHAMFER_CLIP_M = 0.5
DEPTH_BINS_M = (0.0, 4.0, 8.0, 12.0, float("inf"))
"""Edges of the reference-depth bins of the APD breakdown [m] (:func:`apd_metrics` ``depth_m``)."""
DEPTH_BREAKDOWN_FIELDS = ("share", "apd_0.1", "apd_0.3", "epe_m")


def depth_bin_labels(edges_m: tuple[float, ...] = DEPTH_BINS_M) -> list[str]:
    """``["0-4m", "4-8m", ..., "12m+"]`` for the bins between consecutive edges."""
    if len(edges_m) < 2 or any(not b > a for a, b in itertools.pairwise(edges_m)):
        raise ConfigError(f"depth bins: need at least two strictly increasing edges, got {edges_m}")
    return [f"{a:g}m+" if np.isinf(b) else f"{a:g}-{b:g}m" for a, b in itertools.pairwise(edges_m)]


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
                thresholds: tuple[float, ...] = APD_THRESHOLDS_M, depth_m: np.ndarray | None = None,
                depth_bins_m: tuple[float, ...] = DEPTH_BINS_M) -> dict[str, float]:
    """pred, gt: (T, N, 3) tracks [m]; dynamic: (N,) bool (default: summed gt motion > 0.01 m).

    Returns apd_<δ> (percent) for each δ, apd_mean, epe_m, scale, n_points and the same ``*_dynamic`` over the
    dynamic tracks (alignment from all points; NaN where there are none).

    depth_m: optional (N,) reference-frame depth of each track [m]. Then, for the STATIC tracks of each bin between
    the ``depth_bins_m`` edges (label L from :func:`depth_bin_labels`), ``share_L`` (percent of all N tracks),
    ``apd_0.1_L``, ``apd_0.3_L`` and ``epe_m_L`` (NaN for an empty bin), from the same alignment.

    Also the decomposition of the static tracks' error (:func:`static_error_decomposition`) and the reference-pair
    control (:func:`static_hold_apd`), keys ``static_*``."""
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
    if depth_m is not None:
        depth_m = np.asarray(depth_m, float)
        if depth_m.shape != (N,):
            raise ConfigError(f"apd_metrics: depth_m must be ({N},), got {depth_m.shape}")
        for (lo, hi), label in zip(itertools.pairwise(depth_bins_m), depth_bin_labels(depth_bins_m), strict=True):
            e = err[:, (depth_m >= lo) & (depth_m < hi) & ~dynamic]
            out[f"share_{label}"] = 100.0 * e.shape[1] / max(N, 1)
            for d in (0.1, 0.3):
                out[f"apd_{d:.1f}_{label}"] = 100.0 * float(np.mean(e <= d)) if e.size else float("nan")
            out[f"epe_m_{label}"] = float(np.mean(e)) if e.size else float("nan")
    out.update(static_error_decomposition(flat.reshape(T, N, 3), gt, ~dynamic))
    out.update(static_hold_apd(pred, gt, ~dynamic, align))
    return out


def static_error_decomposition(pred_aligned: np.ndarray, gt: np.ndarray, static: np.ndarray) -> dict[str, float]:
    """Where the error of the static tracks is. pred_aligned, gt: (T, N, 3) in the reference camera frame [m]
    (already aligned); static: (N,) bool. Returns, as means over the static tracks [m]:

    - ``static_error_m``: mean error norm (the static EPE);
    - ``static_bias_m``: norm of each track's mean error over the T frames (what every pair gets wrong the same way);
    - ``static_spread_m``: RMS of each track's error about that mean (what changes from pair to pair);
    - ``static_along_ray_m`` / ``static_across_ray_m``: the error's component along the viewing ray of the
      ground-truth reference point (depth) and its norm across it.

    NaN without static tracks."""
    e = (np.asarray(pred_aligned, float) - np.asarray(gt, float))[:, static]  # (T, Ns, 3)
    keys = ("static_error_m", "static_bias_m", "static_spread_m", "static_along_ray_m", "static_across_ray_m")
    if e.size == 0:
        return dict.fromkeys(keys, float("nan"))
    bias = e.mean(axis=0)
    spread = np.sqrt(np.sum((e - bias) ** 2, axis=2).mean(axis=0))
    ray = gt[0, static] / np.maximum(np.linalg.norm(gt[0, static], axis=1, keepdims=True), 1e-12)
    along = np.sum(e * ray, axis=2)
    across = np.linalg.norm(e - along[..., None] * ray, axis=2)
    vals = (np.linalg.norm(e, axis=2).mean(), np.linalg.norm(bias, axis=1).mean(), spread.mean(),
            np.abs(along).mean(), across.mean())
    return {k: float(v) for k, v in zip(keys, vals, strict=True)}


def static_hold_apd(pred: np.ndarray, gt: np.ndarray, static: np.ndarray, align: str = "sim3") -> dict[str, float]:
    """The reference-pair control of the static tracks, each aligned on the static tracks alone:
    ``static_apd_0.3`` [%] of the prediction, and ``static_hold_apd_0.3`` of the prediction with every frame replaced
    by the reference frame's (each track held where the pair (0, 0) puts it). Equal when the pairs (0, j > 0) add
    nothing to the static geometry (no use of parallax). NaN without static tracks."""
    if not np.any(static):
        return {"static_apd_0.3": float("nan"), "static_hold_apd_0.3": float("nan")}
    g = gt[:, static]

    def apd(p: np.ndarray) -> float:
        a, _ = align_points(p.reshape(-1, 3), g.reshape(-1, 3), align)
        return 100.0 * float(np.mean(np.linalg.norm(a.reshape(g.shape) - g, axis=2) <= 0.3))

    return {"static_apd_0.3": apd(pred[:, static]),
            "static_hold_apd_0.3": apd(np.broadcast_to(pred[:1, static], g.shape))}


def depth_breakdown(result: dict, edges_m: tuple[float, ...] = DEPTH_BINS_M) -> dict:
    """The static-track APD of every variant per reference-depth bin, from an :func:`evaluate_semantic4d` result:
    ``{"bins": [label], "edges_m": [...], "variants": {name: {field: [value per bin]}}}`` with the fields of
    ``DEPTH_BREAKDOWN_FIELDS`` (share = percent of the query tracks that are static and in the bin); variants
    evaluated without ``depth_m`` are left out."""
    labels = depth_bin_labels(edges_m)
    out: dict = {"bins": labels, "edges_m": [None if np.isinf(e) else e for e in edges_m], "variants": {}}
    for name, m in result["variants"].items():
        if all(f"share_{b}" in m for b in labels):
            out["variants"][name] = {f: [m[f"{f}_{b}"] for b in labels] for f in DEPTH_BREAKDOWN_FIELDS}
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
    """Mean wall time per frame (pair): semantic features (once per new frame, cached) + model forward (+ the
    refiner when one is used); the ground-truth rendering is not timed."""
    refiner_latency_s: float = 0.0
    """Of ``latency_s``: the refiner's share per frame (0 without a refiner)."""


class ModelRunner:
    """Pairwise inference of a trained model over a clip (reference = the clip's first frame): O(T).

    refiner: a ``refiner.Refiner`` applied to every pair's output (``refiner_steps`` = K, None = its default), or
    None for the coarse backbone output."""

    def __init__(self, model, cfg, refiner=None, refiner_steps: int | None = None) -> None:
        from genie4d_core.semantic4d.encoders import FeatureCache, build_encoder

        self.model, self.cfg = model.eval(), cfg
        self.feats = FeatureCache(build_encoder(cfg.encoder)) if cfg.model.use_adapter else None
        self.refiner, self.refiner_steps = refiner, refiner_steps

    @classmethod
    def from_checkpoint(cls, path: str | Path, refiner: str | Path | None = None, no_refiner: bool = False,
                        refiner_steps: int | None = None) -> ModelRunner:
        """Runner of a backbone checkpoint with the refiner ON when one is present: ``refiner`` None = the shipped
        ``checkpoints/refiner.pt`` if it exists and was trained on this backbone (else off); an explicit path must
        fit the backbone (ConfigError otherwise); ``no_refiner`` turns it off."""
        from genie4d_core.semantic4d.train import load_checkpoint

        model, mcfg, _ = load_checkpoint(path)
        ref = None if no_refiner else resolve_refiner(model, refiner)[0]
        return cls(model, mcfg, ref, refiner_steps)

    @torch.no_grad()
    def coarse(self, frames: SequenceFrames, clip: list[int]) -> tuple[list, float]:
        """(backbone PairOutputs of every (reference, j) pair of the clip, mean backbone seconds per frame)."""
        ref = clip[0]
        outs = []
        busy = 0.0
        for j in clip:
            b = collate([frames.pair(ref, j)])
            t0 = time.perf_counter()
            si = sj = None
            if self.feats is not None:
                si = self.feats.get((frames.seed, ref), b["img_i"][0])[None]
                sj = self.feats.get((frames.seed, j), b["img_j"][0])[None]
            outs.append(self.model(b["img_i"], b["img_j"], si, sj))
            busy += time.perf_counter() - t0
        return outs, busy / len(clip)

    @torch.no_grad()
    def refine(self, outs: list, steps: int | None = None) -> tuple[list, float]:
        """(refined PairOutputs, mean refiner seconds per frame); the outputs unchanged without a refiner."""
        if self.refiner is None:
            return outs, 0.0
        k = self.refiner_steps if steps is None else steps
        t0 = time.perf_counter()
        res = [self.refiner.refine_outputs(o, steps=k) for o in outs]
        return res, (time.perf_counter() - t0) / max(len(outs), 1)

    @torch.no_grad()
    def predict(self, frames: SequenceFrames, clip: list[int]) -> ClipPrediction:
        outs, busy = self.coarse(frames, clip)
        outs, ref_s = self.refine(outs)
        return to_clip_prediction(outs, busy + ref_s, ref_s)


def to_clip_prediction(outs: list, latency_s: float, refiner_latency_s: float = 0.0) -> ClipPrediction:
    return ClipPrediction(np.stack([o.X_track[0].numpy() for o in outs]),
                          np.stack([o.X_recon[0].numpy() for o in outs]), latency_s, refiner_latency_s)


def resolve_refiner(backbone, refiner: str | Path | None = None):
    """(Refiner or None, note). refiner None: the shipped checkpoint when present AND trained on this backbone
    (``refiner.backbone_fingerprint``); otherwise None with the reason in the note. An explicit path that does not
    fit the backbone raises ConfigError."""
    from genie4d_core.semantic4d.refiner import DEFAULT_CHECKPOINT, load_refiner

    ref = load_refiner(refiner)
    if ref is None:
        return None, f"no refiner checkpoint at {DEFAULT_CHECKPOINT}"
    try:
        ref.check_backbone(backbone)
    except ConfigError as exc:
        if refiner is not None:
            raise
        return None, f"shipped refiner not used: {exc}"
    return ref, f"refiner {ref.path}"


def ground_truth_clip(frames: SequenceFrames, clip: list[int]) -> dict[str, np.ndarray]:
    """(T,3,H,W) track / recon ground truth, (T,H,W) valid of each frame j, (H,W) valid of the reference."""
    ps = [frames.pair(clip[0], j) for j in clip]
    return {"track": np.stack([p["X_track"].numpy() for p in ps]),
            "recon": np.stack([p["X_recon"].numpy() for p in ps]),
            "valid_j": np.stack([p["valid_j"].numpy() for p in ps]),
            "valid_ref": ps[0]["valid_i"].numpy()}


def klt_pixel_tracks(frames: SequenceFrames, clip: list[int], uv0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pyramidal Lucas-Kanade (OpenCV) chained frame to frame from the query pixels uv0 (N, 2): (uv (T, N, 2)
    pixel positions in every clip frame, alive (T, N) bool: tracked so far and inside the image). A lost track
    keeps its last position."""
    import cv2

    def gray(k: int) -> np.ndarray:
        img = (frames.frame(k)["image"].transpose(1, 2, 0) * 255).astype(np.uint8)
        return cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)

    pts = uv0.astype(np.float32).reshape(-1, 1, 2)
    alive = np.ones(len(uv0), bool)
    uvs = np.zeros((len(clip), len(uv0), 2))
    oks = np.zeros((len(clip), len(uv0)), bool)
    prev = gray(clip[0])
    for t, k in enumerate(clip):
        if t > 0:
            cur = gray(k)
            nxt, st, _ = cv2.calcOpticalFlowPyrLK(prev, cur, pts, None, winSize=(15, 15), maxLevel=3)
            alive &= st.reshape(-1).astype(bool)
            pts = np.where(alive[:, None, None], nxt, pts)
            prev = cur
        uv = pts.reshape(-1, 2)
        inside = (uv[:, 0] >= 0) & (uv[:, 0] <= frames.W - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= frames.H - 1)
        alive &= inside
        uvs[t], oks[t] = uv, alive
    return uvs, oks


def klt_tracks(frames: SequenceFrames, clip: list[int], uv0: np.ndarray, recon: np.ndarray | None = None,
               pixel_tracks: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """(T, N, 3) classical KLT tracks of the query pixels uv0 (N, 2) in the reference camera frame, lifted with
    ground-truth depth + poses [m], or, with ``recon`` (T, 3, H, W), with a model's reconstruction head ^0X^j_j
    (frame j's geometry in the reference camera: the model's depth and camera motion, its scale); a lost track holds
    its last 3D position. ``pixel_tracks``: ``klt_pixel_tracks`` of the same clip (computed when None)."""
    from genie4d_core.geometry import T_inverse

    uvs, oks = pixel_tracks if pixel_tracks is not None else klt_pixel_tracks(frames, clip, uv0)
    T_ref_w = T_inverse(frames.frame(clip[0])["T_world_cam"])
    K = frames.K
    out = np.zeros((len(clip), len(uv0), 3))
    last = None
    for t, k in enumerate(clip):
        uv = uvs[t]
        ui = np.clip(np.round(uv[:, 0]).astype(int), 0, frames.W - 1)
        vi = np.clip(np.round(uv[:, 1]).astype(int), 0, frames.H - 1)
        if recon is None:
            z = frames.frame(k)["depth"][vi, ui]
            ok = oks[t] & (z > 0)
            Xc = np.stack([(uv[:, 0] - K[0, 2]) / K[0, 0] * z, (uv[:, 1] - K[1, 2]) / K[1, 1] * z, z], axis=1)
            T = T_ref_w @ frames.frame(k)["T_world_cam"]
            X = Xc @ T[:3, :3].T + T[:3, 3]
        else:
            ok = oks[t]
            X = recon[t][:, vi, ui].T.astype(np.float64)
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
    """Mean over clips of every key, ignoring NaN (a clip without dynamic tracks or without points in a depth bin);
    NaN where every clip is NaN."""
    out = {}
    for k in ms[0]:
        v = np.array([m[k] for m in ms], float)
        v = v[~np.isnan(v)]
        out[k] = float(v.mean()) if v.size else float("nan")
    return out


REFINER_STEPS = (1, 2, 5, 10)
FULL_BASE = "adapter_semloss"


def evaluate_semantic4d(checkpoints: dict[str, str | Path], cfg: EvalConfig | None = None,
                        with_classical: bool = True, *, no_refiner: bool = False,
                        refiner: str | Path | None = None, refiner_steps: tuple[int, ...] = REFINER_STEPS,
                        full_base: str = FULL_BASE) -> dict:
    """Evaluate every variant checkpoint (``{"baseline": path, "adapter": path, "adapter_semloss": path}``, any
    subset) and the classical KLT baseline on the held-out clips. Returns the issue's JSON layout:
    ``{"variants": {name: M}, "runtime": {...}, "benchmark": {...}, "refiner": {...}}`` with M holding apd_0.1,
    apd_0.3, apd_0.5, apd_1, apd_mean, epe_m, apd_0.3_dynamic, epe_m_dynamic, chamfer_cm (model variants), averaged
    over clips.

    Diffusion refiner (issue #8): unless ``no_refiner``, the refiner (``refiner`` path, None = the shipped one if it
    fits the ``full_base`` backbone) refines the ``full_base`` variant's backbone outputs (the same forward pass,
    not a second one) into the variant ``"full"`` at its default K, and ``result["refiner"]["curve"]`` holds the
    accuracy and the refiner's latency per frame at each K of ``refiner_steps``."""
    from genie4d_core.semantic4d.refiner import check_steps
    from genie4d_core.semantic4d.train import load_checkpoint

    cfg = cfg or EvalConfig()
    runners = {}
    params = {}
    for name, path in checkpoints.items():
        model, mcfg, _ = load_checkpoint(path)
        runners[name] = ModelRunner(model, mcfg)
        params[name] = model.parameter_counts()
    ref, note = (None, "disabled (no_refiner)") if no_refiner else (None, f"no {full_base} variant to refine")
    if not no_refiner and full_base in runners:
        ref, note = resolve_refiner(runners[full_base].model, refiner)
        runners[full_base].refiner = ref
    ks = sorted({check_steps(k) for k in refiner_steps} | ({ref.cfg.sample_steps} if ref is not None else set()))
    classical = ["classical", *(["classical_model_depth"] if full_base in runners else [])] if with_classical else []
    per: dict[str, list[dict]] = {n: [] for n in [*classical, *runners]}
    lat: dict[str, list[float]] = {n: [] for n in runners}
    curve: dict[int, list[dict]] = {k: [] for k in ks} if ref is not None else {}
    curve_lat: dict[int, list[float]] = {k: [] for k in curve}
    if ref is not None:
        per["full"], lat["full"], params["full"] = [], [], dict(params[full_base], refiner=ref.parameter_count())
    base_lat: list[float] = []

    def metrics(pr: ClipPrediction, gt: dict, uv: np.ndarray, g: np.ndarray) -> dict[str, float]:
        m = apd_metrics(sample_at(pr.track, uv), g, depth_m=g[0, :, 2])
        ch = recon_chamfer(pr.recon, gt["recon"], gt["valid_j"])
        m["chamfer_cm"] = 100.0 * ch["chamfer_m"]
        m["chamfer_accuracy_cm"] = 100.0 * ch["accuracy_m"]
        m["chamfer_completion_cm"] = 100.0 * ch["completion_m"]
        return m

    for seed in cfg.seeds:
        frames = SequenceFrames(cfg.preset, seed, cfg.duration_s, cfg.resolution_scale)
        for start, stride in cfg.clips:
            clip = clip_frames(frames.n_frames, start, stride, cfg.clip_len)
            gt = ground_truth_clip(frames, clip)
            uv = query_pixels(gt["valid_ref"], cfg.query_step)
            g = sample_at(gt["track"], uv)
            px = klt_pixel_tracks(frames, clip, uv) if with_classical else None
            if with_classical:
                per["classical"].append(apd_metrics(klt_tracks(frames, clip, uv, pixel_tracks=px), g,
                                                    depth_m=g[0, :, 2]))
            model_recon = None  # the full model's reconstruction head (refined when the refiner is used)
            for name, r in runners.items():
                outs, busy = r.coarse(frames, clip)
                pr = to_clip_prediction(outs, busy)
                per[name].append(metrics(pr, gt, uv, g))
                lat[name].append(busy)
                if name == full_base:
                    model_recon = pr.recon
                if name != full_base or r.refiner is None:
                    continue
                base_lat.append(busy)
                for k in ks:
                    refined, ref_s = r.refine(outs, steps=k)
                    pr = to_clip_prediction(refined, busy + ref_s, ref_s)
                    m = metrics(pr, gt, uv, g)
                    curve[k].append(m)
                    curve_lat[k].append(ref_s)
                    if k == ref.cfg.sample_steps:
                        per["full"].append(m)
                        lat["full"].append(busy + ref_s)
                        model_recon = pr.recon
            if with_classical and model_recon is not None:
                per["classical_model_depth"].append(
                    apd_metrics(klt_tracks(frames, clip, uv, recon=model_recon, pixel_tracks=px), g,
                                depth_m=g[0, :, 2]))
    variants = {n: _merge(ms) for n, ms in per.items() if ms}
    runtime = {n: {"ms_per_frame": 1000.0 * float(np.mean(v)), "parameters": params[n]} for n, v in lat.items() if v}
    refiner_info: dict = {"used": ref is not None, "note": note}
    if ref is not None:
        backbone_ms = 1000.0 * float(np.mean(base_lat))
        pts = []
        for k in ks:
            mk = _merge(curve[k])
            ms = 1000.0 * float(np.mean(curve_lat[k]))
            pts.append({"K": k, "refiner_ms_per_frame": ms, "ratio_to_backbone": ms / backbone_ms,
                        **{f: mk[f] for f in ("chamfer_cm", "chamfer_accuracy_cm", "chamfer_completion_cm",
                                              "apd_0.1", "apd_0.3", "apd_0.5", "apd_mean", "epe_m",
                                              "apd_0.3_dynamic")}})
        K0 = ref.cfg.sample_steps
        runtime["full"]["refiner_ms_per_frame"] = next(p["refiner_ms_per_frame"] for p in pts if p["K"] == K0)
        w, f = variants[full_base], variants["full"]
        refiner_info.update({
            "checkpoint": str(ref.path), "base_variant": full_base, "default_steps": K0,
            "eta": ref.cfg.eta, "parameters": ref.parameter_count(), "backbone_ms_per_frame": backbone_ms,
            "curve": pts,
            "chamfer_cm": {"w/o Diffusion": w["chamfer_cm"], "Full": f["chamfer_cm"],
                           "change_percent": 100.0 * (f["chamfer_cm"] / w["chamfer_cm"] - 1.0)},
            "apd_0.3": {"w/o Diffusion": w["apd_0.3"], "Full": f["apd_0.3"]},
            "apd_mean": {"w/o Diffusion": w["apd_mean"], "Full": f["apd_mean"]}})
    bench = {"preset": cfg.preset, "seeds": list(cfg.seeds), "clips": [list(c) for c in cfg.clips],
             "clip_len": cfg.clip_len, "query_step": cfg.query_step, "resolution_scale": cfg.resolution_scale,
             "alignment": "Sim(3) Umeyama over all T*N", "apd_unit": "percent",
             "classical": "KLT (OpenCV pyramidal LK, chained) lifted with ground-truth depth and poses",
             "classical_model_depth": f"the same KLT tracks lifted with the reconstruction head of "
                                      f"{'full' if ref is not None else full_base} (the model's depth and camera "
                                      f"motion)",
             "depth_breakdown": "static query tracks binned by their ground-truth depth in the reference frame"}
    result = {"variants": variants, "runtime": runtime, "refiner": refiner_info, "benchmark": bench}
    result["depth_breakdown"] = depth_breakdown(result)
    return result


def refiner_curve_figure(result: dict, path: str | Path) -> Path | None:
    """PNG: Chamfer [cm] and APD@0.3 [%] vs K (left axes) and refiner ms per frame vs K (right), with the
    w/o-Diffusion level dashed. None when the result has no refiner curve."""
    info = result.get("refiner", {})
    if not info.get("used"):
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pts = info["curve"]
    K = [p["K"] for p in pts]
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(9, 3.4))
    a1.plot(K, [p["chamfer_cm"] for p in pts], "o-", label="Full (refined)")
    a1.axhline(info["chamfer_cm"]["w/o Diffusion"], ls="--", c="gray", label="w/o Diffusion")
    a1.set_xlabel("refiner steps K")
    a1.set_ylabel("Chamfer distance [cm]")
    a1.set_xscale("log")
    a1.set_xticks(K, [str(k) for k in K])
    a1.legend()
    a1b = a1.twinx()
    a1b.plot(K, [p["apd_0.3"] for p in pts], "s:", c="tab:green")
    a1b.set_ylabel("APD@0.3 [%]", color="tab:green")
    a2.plot(K, [p["refiner_ms_per_frame"] for p in pts], "o-", c="tab:red", label="refiner")
    a2.axhline(info["backbone_ms_per_frame"], ls="--", c="gray", label="backbone (features + forward)")
    a2.axhline(0.25 * info["backbone_ms_per_frame"], ls=":", c="gray", label="25 % of backbone")
    a2.set_xlabel("refiner steps K")
    a2.set_ylabel("ms per frame")
    a2.set_xscale("log")
    a2.set_xticks(K, [str(k) for k in K])
    a2.legend(fontsize=8)
    fig.suptitle("Diffusion refiner: accuracy and latency vs K (held-out synthetic clips)")
    return save_figure(fig, path)


def depth_breakdown_figure(result: dict, path: str | Path, field: str = "apd_0.3") -> Path | None:
    """PNG: ``field`` (APD@δ [%] or EPE [m]) of the static query tracks per reference-depth bin, one bar per variant,
    with each bin's share of the tracks in its label. None when the result has no breakdown."""
    bd = result.get("depth_breakdown") or depth_breakdown(result)
    if not bd["variants"]:
        return None
    if field not in DEPTH_BREAKDOWN_FIELDS or field == "share":
        raise ConfigError(f"depth breakdown figure: field must be one of {DEPTH_BREAKDOWN_FIELDS[1:]}, got {field!r}")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [n for n, _ in VARIANT_ROWS if n in bd["variants"]] + \
        [n for n in bd["variants"] if n not in dict(VARIANT_ROWS)]
    share = next(iter(bd["variants"].values()))["share"]
    x = np.arange(len(bd["bins"]))
    w = 0.8 / len(names)
    fig, ax = plt.subplots(figsize=(10, 3.6))
    for k, n in enumerate(names):
        vals = np.array(bd["variants"][n][field], float)
        ax.bar(x - 0.4 + (k + 0.5) * w, np.nan_to_num(vals), w, label=n,
               hatch="//" if n.startswith("classical") else None)
    ax.set_xticks(x, [f"{b}\n({s:.0f} % of tracks)" for b, s in zip(bd["bins"], share, strict=True)])
    ax.set_xlabel("ground-truth depth of the query point in the reference frame")
    ax.set_ylabel("EPE [m]" if field == "epe_m" else f"APD@{field[4:]} [%] (static tracks)")
    ax.legend(fontsize=7, loc="center left", bbox_to_anchor=(1.01, 0.5))
    b = result["benchmark"]
    ax.set_title(f"Static-track accuracy by depth (synthetic {b['preset']}, seeds {', '.join(map(str, b['seeds']))})")
    return save_figure(fig, path)


def write_json(result: dict, path: str | Path) -> Path:
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(json.dumps(result, indent=1))
    return p


# --- `genie4d eval all` stages (genie4d_core.eval.suite) -------------------------------------------------------------
CHECKPOINT_DIR = Path(__file__).resolve().parent / "checkpoints"
VARIANT_ROWS = (("classical", "classical: KLT + ground-truth depth and poses"),
                ("classical_model_depth", "classical: KLT + the model's depth (reconstruction head)"),
                ("baseline", "baseline (St4RTrack-style pairwise, no adapter)"),
                ("adapter", "+ Semantic Injection Adapter (EfficientNet-Lite0 features)"),
                ("adapter_semloss", "+ semantic-consistency loss"),
                ("full", "+ Diffusion refine (Full)"))
CHECKPOINT_VARIANTS = ("baseline", "adapter", "adapter_semloss")
"""Variants with their own backbone checkpoint (``full`` = adapter_semloss + ``checkpoints/refiner.pt``)."""


def shipped_checkpoints(directory: str | Path = CHECKPOINT_DIR) -> dict[str, Path]:
    """The variant checkpoints present in ``directory`` (``<variant>.pt``); absent variants are left out."""
    d = Path(directory)
    return {v: d / f"{v}.pt" for v in CHECKPOINT_VARIANTS if (d / f"{v}.pt").is_file()}


def _suite_result(ctx) -> dict:
    key = "semantic4d_eval"
    if key not in ctx.cache:
        seeds = tuple(s for s in ctx.seeds) or EvalConfig().seeds
        ctx.cache[key] = evaluate_semantic4d(shipped_checkpoints(), EvalConfig(seeds=seeds))
    return ctx.cache[key]


def _table(ctx, key: str, title: str, columns: list[str], fields: list[str], formats: dict[str, str],
           labels: dict[str, str] | None = None):
    from genie4d_core.eval.suite import Table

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
                       "notes": "APD in percent. " + b["classical"] + ". Checkpoints: "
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
    from genie4d_core.eval.suite import Table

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


def evaluate_refiner(ctx):
    """Suite stage ``refiner``: accuracy and refiner latency per frame vs the number of steps K (+ PNG curve)."""
    from genie4d_core.eval.suite import Table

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
