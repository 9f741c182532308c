"""Evaluation of the world model on held-out synthetic worlds (``genie4d eval world-model``, suite stage).

Data: every dynamic object of the held-out scenes (seeds >= 1000), windows of 12 steps (context t−1, current t, 10
future steps) every ``stride`` steps, full ground-truth point sets (no augmentation), relative to the centroid at t.

* Codebook: the code of the pair (z_t, z_{t+1}) of every window; ``codes_used`` = codes given to at least 1 % of the
  pairs; ``perplexity`` = exp(entropy of the code frequencies).
* Identifiability: ``purity`` (Σ_code max_action count / N) and ``nmi`` (mutual information / √(H(code)·H(action)))
  between codes and the true actions, over the step intervals inside one action span.
* Prediction: the predictor rolled k = 1, 5, 10 steps from (z_{t−1}, z_t) under the codes inferred from the true
  consecutive states; ``latent_error_k`` = mean over latent dimensions of (ẑ_{t+k} − z_{t+k})²;
  ``copy_last_error_k`` = the same for ẑ = z_t. ``decoded_error_m``: symmetric Chamfer (mean nearest-neighbour,
  metres) of the decoded 1-step prediction against the true points at t+1; ``hold_still_error_m``: the same for the
  points at t held still.
* ``z_std_min``: the smallest per-dimension standard deviation of z over all encoded states (collapse check).
* Controllability (table and figure, not in the JSON): every start state rolled 5 steps under each of the 8 codes;
  spread of the decoded futures and agreement of the displacement direction, in the object's true body frame, with
  the action each code stands for (its majority true action).
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from genie4d_core.errors import ConfigError
from genie4d_core.synth.scene import ACTION_NAMES
from genie4d_core.worldmodel.data import DataConfig, ObjectTrajectory, WindowSampler, build_dataset, rotate_yaw
from genie4d_core.worldmodel.model import WorldModel, chamfer_m, pair_motion

CHECKPOINT_DIR = Path(__file__).resolve().parent / "checkpoints"
DEFAULT_CHECKPOINT = CHECKPOINT_DIR / "default.pt"
JSON_KEYS = ("codes_used", "perplexity", "purity", "nmi", "latent_error_k1", "latent_error_k5", "latent_error_k10",
             "copy_last_error_k1", "copy_last_error_k5", "copy_last_error_k10", "decoded_error_m",
             "hold_still_error_m", "z_std_min")
HORIZONS = (1, 5, 10)
CODE_USED_FRACTION = 0.01
CONTROL_STEPS = 5
# Body-frame displacement sign of the translating actions: (axis 0 = x forward / 1 = y left, sign).
_DIRECTION = {"forward": (0, 1.0), "back": (0, -1.0), "left": (1, 1.0), "right": (1, -1.0)}


@dataclass(frozen=True)
class EvalConfig:
    """The held-out benchmark of the world model."""

    preset: str = "tum-dynamic"
    seeds: tuple[int, ...] = (1000, 1001, 1002, 1003)
    duration_s: float = 60.0
    stride: int = 2
    """Steps between window starts."""
    window: int = 12


def purity_nmi(codes: np.ndarray, actions: np.ndarray) -> tuple[float, float]:
    """(purity, normalised mutual information) of two integer labelings of the same N samples."""
    codes, actions = np.asarray(codes), np.asarray(actions)
    if codes.shape != actions.shape or codes.size == 0:
        raise ConfigError(f"purity_nmi: need two equal-length non-empty labelings, got {codes.shape}, {actions.shape}")
    _, ci = np.unique(codes, return_inverse=True)
    _, ai = np.unique(actions, return_inverse=True)
    m = np.zeros((ci.max() + 1, ai.max() + 1))
    np.add.at(m, (ci, ai), 1)
    n = m.sum()
    purity = float(m.max(axis=1).sum() / n)
    p = m / n
    pc, pa = p.sum(1), p.sum(0)
    nz = p > 0
    mi = float((p[nz] * np.log(p[nz] / np.outer(pc, pa)[nz])).sum())
    hc, ha = -float((pc * np.log(pc)).sum()), -float((pa * np.log(pa)).sum())
    nmi = mi / np.sqrt(hc * ha) if hc > 0 and ha > 0 else 0.0
    return purity, float(nmi)


def confusion(codes: np.ndarray, actions: np.ndarray, n_codes: int, n_actions: int = len(ACTION_NAMES)) -> np.ndarray:
    """(n_codes, n_actions) counts."""
    m = np.zeros((n_codes, n_actions), np.int64)
    np.add.at(m, (np.asarray(codes), np.asarray(actions)), 1)
    return m


@dataclass
class EncodedWindows:
    z: torch.Tensor
    """(W, L, T, d)."""
    batch: dict[str, np.ndarray]
    """The sampler's window arrays (points relative to the anchor, anchor_m, action, pure, heading_rad, class_id)."""
    kinds: list[str]


def encode_windows(model: WorldModel, trajs: list[ObjectTrajectory], window: int, stride: int,
                   chunk: int = 256) -> EncodedWindows:
    sampler = WindowSampler(trajs, window, augment=None, **model.cfg.frame_kwargs())
    picks = [(i, s) for i, n in enumerate(sampler.n_windows) for s in range(0, int(n), stride)]
    if not picks:
        raise ConfigError("no evaluation windows (sequences too short)")
    b = sampler.windows(picks)
    with torch.no_grad():
        pts = torch.from_numpy(b["points"])
        z = torch.cat([model.encoder(pts[i:i + chunk]) for i in range(0, len(pts), chunk)])
    return EncodedWindows(z, b, [sampler.trajs[i].kind for i, _ in picks])


@torch.no_grad()
def evaluate_model(model: WorldModel, trajs: list[ObjectTrajectory], window: int = 12, stride: int = 2,
                   out_png: str | Path | None = None) -> dict:
    """All metrics on the given held-out trajectories. Returns ``{"metrics": {JSON_KEYS...}, "details": {...}}``."""
    model.eval()
    if window < max(HORIZONS) + 2:
        raise ConfigError(f"window {window} too short for horizon {max(HORIZONS)}")
    ew = encode_windows(model, trajs, window, stride)
    z, b = ew.z, ew.batch
    W, L = z.shape[:2]
    K = model.cfg.n_codes
    # codes of every consecutive pair j -> j+1 (j = 1..L-2)
    pts_all = torch.from_numpy(b["points"])
    pairs = [model.lam(z[:, j], z[:, j + 1],
                       pair_motion(pts_all[:, j], pts_all[:, j + 1]) if model.cfg.lam_motion else None).index
             for j in range(1, L - 1)]
    codes_all = torch.stack(pairs, dim=1)  # (W, L-2)
    c0 = codes_all[:, 0].numpy()
    freq = np.bincount(c0, minlength=K) / len(c0)
    codes_used = int((freq >= CODE_USED_FRACTION).sum())
    nz = freq[freq > 0]
    perplexity = float(np.exp(-(nz * np.log(nz)).sum()))
    true_a = b["action"][:, 1]
    pure = b["pure"][:, 1]
    purity, nmi = purity_nmi(c0[pure], true_a[pure])
    conf = confusion(c0[pure], true_a[pure], K)
    # k-step prediction under the inferred codes
    pred = model.rollout(z[:, :2], codes_all)  # (W, L-2, T, d): ẑ_2 .. ẑ_{L-1}
    m: dict = {"codes_used": codes_used, "perplexity": perplexity, "purity": purity, "nmi": nmi}
    for k in HORIZONS:
        m[f"latent_error_k{k}"] = float((pred[:, k - 1] - z[:, 1 + k]).pow(2).mean())
        m[f"copy_last_error_k{k}"] = float((z[:, 1] - z[:, 1 + k]).pow(2).mean())
    pts = torch.from_numpy(b["points"])
    dec = {}
    hold = {}
    for k in HORIZONS:
        d_pts, _ = model.decoder(pred[:, k - 1])
        dec[k] = float(chamfer_m(d_pts, pts[:, 1 + k]).mean())
        hold[k] = float(chamfer_m(pts[:, 1], pts[:, 1 + k]).mean())
    m["decoded_error_m"], m["hold_still_error_m"] = dec[1], hold[1]
    zf = z.reshape(-1, z.shape[2] * z.shape[3])
    m["z_std_min"] = float(zf.std(dim=0).min())
    control = controllability(model, z, b, conf)
    details = {"n_windows": int(W), "n_pure_pairs": int(pure.sum()), "code_frequency": freq.tolist(),
               "confusion_codes_x_actions": conf.tolist(), "action_names": list(ACTION_NAMES),
               "decoded_error_m_k": {str(k): v for k, v in dec.items()},
               "hold_still_error_m_k": {str(k): v for k, v in hold.items()},
               "z_std_mean": float(zf.std(dim=0).mean()), "latent_dim": int(zf.shape[1]),
               "restarts_per_code": model.lam.vq.restarts.tolist(), "controllability": control["summary"],
               "one_step_improvement_vs_copy_last": 1.0 - m["latent_error_k1"] / max(m["copy_last_error_k1"], 1e-12),
               "codes_used_threshold": f">= {CODE_USED_FRACTION:.0%} of the pairs"}
    if out_png is not None:
        from genie4d_core.worldmodel.figures import plot_world_model

        plot_world_model(out_png, conf, control, m, ew.kinds)
        details["figure"] = str(out_png)
    return {"metrics": {k: m[k] for k in JSON_KEYS}, "details": details}


def code_meaning(conf: np.ndarray) -> list[int]:
    """Majority true action of every code (-1 for a code never given)."""
    return [int(np.argmax(r)) if r.sum() else -1 for r in conf]


@torch.no_grad()
def controllability(model: WorldModel, z: torch.Tensor, b: dict[str, np.ndarray], conf: np.ndarray,
                    n_starts: int = 256, steps: int = CONTROL_STEPS) -> dict:
    """Roll ``n_starts`` start states (evenly picked) ``steps`` steps under each code. Returns per start and code the
    decoded centroid path (S, K, steps, 3) [m, relative to the anchor], the body-frame displacement after ``steps``
    and a summary: spread (mean pairwise distance of the K final centroids) [m], direction agreement of the codes
    standing for forward/back/left/right, and |displacement| of the 'stop' code vs the 'forward' code."""
    W = z.shape[0]
    K = model.cfg.n_codes
    idx = np.linspace(0, W - 1, min(n_starts, W)).astype(int)
    ctx = z[idx, :2]
    S = len(idx)
    paths = np.zeros((S, K, steps, 3))
    for c in range(K):
        acts = torch.full((S, steps), c, dtype=torch.long)
        zz = model.rollout(ctx, acts)  # (S, steps, T, d)
        _, cen = model.decoder(zz.flatten(0, 1))
        paths[:, c] = cen.reshape(S, steps, 3).numpy()
    _, c_now = model.decoder(z[idx, 1])
    start = c_now.numpy()  # (S, 3)
    yaw = b["yaw_rad"][idx]
    paths = rotate_yaw(paths, yaw[:, None])  # model frame -> world axes (relative to the anchor)
    start = rotate_yaw(start[:, None], yaw)[:, 0]
    disp = paths[:, :, -1] - start[:, None]  # (S, K, 3) world axes
    h = b["heading_rad"][idx, 1]
    ch, sh = np.cos(h)[:, None], np.sin(h)[:, None]
    body = np.stack([ch * disp[..., 0] + sh * disp[..., 1], -sh * disp[..., 0] + ch * disp[..., 1],
                     disp[..., 2]], axis=-1)  # (S, K, 3)
    fin = paths[:, :, -1]
    spread = float(np.mean([np.linalg.norm(fin[:, i] - fin[:, j], axis=1).mean()
                            for i in range(K) for j in range(i + 1, K)]))
    meaning = code_meaning(conf)
    known_heading = bool(np.all(np.isfinite(h)))  # recorded exports carry no headings
    agree, checks = 0, 0
    per_code = []
    for c, a in enumerate(meaning):
        name = ACTION_NAMES[a] if a >= 0 else "-"
        entry = {"code": c, "majority_action": name, "mean_body_disp_m": body[:, c].mean(axis=0).round(4).tolist()}
        if name in _DIRECTION and known_heading:
            axis, sign = _DIRECTION[name]
            ok = np.sign(body[:, c, axis]) == sign
            agree += int(ok.sum())
            checks += len(ok)
            entry["direction_agreement"] = float(ok.mean())
        per_code.append(entry)
    mag = np.linalg.norm(disp[..., :2], axis=-1).mean(axis=0)  # (K,) frame-independent
    stop = [c for c, a in enumerate(meaning) if a >= 0 and ACTION_NAMES[a] == "stop"]
    fwd = [c for c, a in enumerate(meaning) if a >= 0 and ACTION_NAMES[a] == "forward"]
    summary = {"n_starts": S, "steps": steps, "spread_m": spread,
               "direction_agreement": agree / checks if checks else None, "direction_checks": checks,
               "stop_disp_m": float(np.mean(mag[stop])) if stop else None,
               "forward_disp_m": float(np.mean(mag[fwd])) if fwd else None, "per_code": per_code}
    return {"summary": summary, "paths": paths, "start": start, "heading_rad": h, "meaning": meaning,
            "class_id": b["class_id"][idx], "points_now": rotate_yaw(b["points"][idx, 1], yaw)}


def load_source(source: str | Path, seeds: tuple[int, ...] | None, cfg: EvalConfig, step_s: float,
                n_points: int) -> tuple[list[ObjectTrajectory], str]:
    """A synthetic preset name (generated object trajectories of ``seeds``) or a synthetic export folder (its
    ``gt/tracks.npz`` + ``gt/actions.csv``) -> (trajectories, description)."""
    from genie4d_core.synth.presets import PRESETS

    if str(source) in PRESETS:
        seeds = tuple(seeds) if seeds else cfg.seeds
        if min(seeds) < 1000:
            raise ConfigError(f"held-out seeds must be >= 1000 (training uses < 1000), got {seeds}")
        data = DataConfig(preset=str(source), seeds=seeds, duration_s=cfg.duration_s, step_s=step_s,
                          n_points=n_points)
        return build_dataset(data), (f"genie4d synthetic {source} seeds {', '.join(map(str, seeds))}, "
                                     f"{cfg.duration_s:g} s each, ground-truth object points every {step_s:g} s")
    from genie4d_core.worldmodel.recorded import trajectories_from_export

    return trajectories_from_export(Path(source), step_s, n_points)


def evaluate_world_model_source(source: str | Path = "tum-dynamic", seeds: tuple[int, ...] | None = None,
                                checkpoint: str | Path | None = None, out_png: str | Path | None = None,
                                cfg: EvalConfig | None = None) -> dict:
    """Load the checkpoint (default: shipped) and evaluate it on ``source``. Adds ``details.data``/``checkpoint``."""
    from genie4d_core.worldmodel.train import load_checkpoint

    cfg = cfg or EvalConfig()
    path = Path(checkpoint) if checkpoint else DEFAULT_CHECKPOINT
    model, tcfg, info = load_checkpoint(path)
    trajs, desc = load_source(source, seeds, cfg, tcfg.data.step_s, tcfg.data.n_points)
    res = evaluate_model(model, trajs, cfg.window, cfg.stride, out_png)
    res["details"].update({"data": desc, "checkpoint": str(path), "step_s": tcfg.data.step_s,
                           "trained_steps": info.get("steps_done"), "train_wall_s": info.get("wall_s")})
    return res


def write_json(metrics: dict, path: str | Path) -> Path:
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(json.dumps(metrics, indent=1))
    return p


TARGETS = {"codes_used": ">= 6 of 8", "purity": ">= 0.7", "latent_error_k1": ">= 30 % below copy-last",
           "z_std_min": "bounded away from 0"}


def table_rows(res: dict) -> list[list]:
    """[metric, value, baseline, target, met] rows of the result."""
    m, d = res["metrics"], res["details"]
    imp = d["one_step_improvement_vs_copy_last"]
    c = d["controllability"]
    rows = [["codes used (of 8)", m["codes_used"], None, TARGETS["codes_used"], m["codes_used"] >= 6],
            ["code usage perplexity", m["perplexity"], None, "", None],
            ["purity vs true actions", m["purity"], None, TARGETS["purity"], m["purity"] >= 0.7],
            ["NMI vs true actions", m["nmi"], None, "", None]]
    for k in HORIZONS:
        rows.append([f"latent error k={k} (copy-last baseline)", m[f"latent_error_k{k}"], m[f"copy_last_error_k{k}"],
                     TARGETS["latent_error_k1"] if k == 1 else "", (imp >= 0.3) if k == 1 else None])
    for k in HORIZONS:
        rows.append([f"decoded point error k={k} [m] (hold-still)", d["decoded_error_m_k"][str(k)],
                     d["hold_still_error_m_k"][str(k)], "", None])
    rows += [["z std min (per dim)", m["z_std_min"], None, TARGETS["z_std_min"], m["z_std_min"] > 0.05],
             [f"controllability: spread of {c['steps']}-step futures over codes [m]", c["spread_m"], None, "", None],
             ["controllability: direction agreement (fwd/back/left/right codes)", c["direction_agreement"], None,
              "", None],
             ["controllability: |disp| stop code vs forward code [m]", c["stop_disp_m"], c["forward_disp_m"], "",
              None]]
    return rows
