"""3D point-tracking and reconstruction metrics of the semantic-4D evaluation (``docs/metrics.md``, St4RTrack
protocol).

* :func:`apd_metrics`: query points = pixels valid in the clip's first (reference) frame; ground truth = their 3D
  positions at every frame of the clip in the reference camera frame; prediction = the tracking head's
  ^0X^0_j at the query pixels. One closed-form Sim(3) (Umeyama, ``eval.trajectory.umeyama``) over all T·N points
  (or ``median``: one median-norm-ratio scale, or ``none``); APD@δ = percentage of the T·N points within δ metres,
  δ ∈ {0.1, 0.3, 0.5, 1.0}; every frame counts (no occlusion mask); EPE = mean error [m]; the dynamic subset =
  tracks whose summed motion exceeds 0.01 m. APD values are PERCENT (0..100).
* :func:`chamfer`: accuracy (pred -> gt nearest neighbour), completion (gt -> pred), CD = ½(acc + comp), each
  distance clipped at 0.5 m, KD-tree (scipy) nearest neighbours; metres in, metres out.
"""
from __future__ import annotations

import itertools

import numpy as np

from genie4d_core.errors import ConfigError
from genie4d_core.eval.trajectory import umeyama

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
