"""What the perception stage shows of each object: the synthetic scenes run through the semantic-4D runner, step by
step, as the node graph runs them; and, for training, each true object's perceived points in its own body frame.

:func:`perceive_steps` renders the frame nearest every world-model step and passes it to
``semantic4d.infer.Semantic4DRunner`` (ground-truth camera pose standing in for the VIO, ground-truth depth for an
RGB-D camera when ``use_depth``); the observation is what ``observation.observed_state`` takes from its output,
exactly what the ``world_model`` node receives. ``perception_eval`` scores the world model on it.

:func:`perceived_views` (training data, ``DataConfig.perceived``): the dynamic-class points of each observation are
clustered as the runner clusters them (``clusters.cluster_points``), each cluster is given to the true object whose
centroid is nearest (< ``match_m``), and the largest cluster of each object is stored in that object's body frame
(relative to its true centroid, rotated by −its true heading). A training window then carries one such view along
the object's true motion (``AugmentConfig.perceived_prob``): the encoder learns the shapes perception gives it (one
side, the pixels the label head found, a neighbour's or the ground's pixels where the labels spill), not only
subsets of the true surface. Rendering and running the runner costs about 0.1 s per step here, so the views are
cached (``build/wm_perceived``, keyed by the scene, the settings and the runner's checkpoints).
"""
from __future__ import annotations

import hashlib
import json
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from genie4d_core.errors import ConfigError

if TYPE_CHECKING:
    from genie4d_core.worldmodel.data import DataConfig, ObjectTrajectory

CACHE_DIR = Path(__file__).resolve().parents[2] / "build" / "wm_perceived"


@dataclass(frozen=True)
class PerceiveConfig:
    """How perception is run on a synthetic sequence."""

    preset: str = "tum-dynamic"
    resolution_scale: float = 0.25
    """Rendered image scale (0.25 -> 160 x 120 for tum-dynamic: the semantic-4D model's training size)."""
    use_depth: bool = True
    """Give the semantic-4D runner the ground-truth depth (metric scale as with an RGB-D camera)."""
    max_points: int = 4000
    """Points the semantic-4D runner samples per reference."""
    reanchor_every: int = 10
    """Keyframes per semantic-4D reference."""
    match_m: float = 1.0
    """Largest cluster-to-true-object centroid distance of an association [m] (training views)."""


def perceive_steps(seed: int, duration_s: float, step_s: float, cfg: PerceiveConfig,
                   runner_cfg: object | None = None, progress: str | None = None) -> Iterator[tuple[int, np.ndarray]]:
    """(step index k, observation) for every world-model step k (time k·step_s) that has a camera frame within a
    quarter step. runner_cfg: a ``semantic4d.infer.RunnerConfig`` (None = the shipped model with ``cfg.max_points``
    / ``cfg.reanchor_every``); progress: a tqdm description, or None for no bar."""
    from genie4d_core.semantic4d.infer import KeyframeInput, RunnerConfig, Semantic4DRunner
    from genie4d_core.synth import generate
    from genie4d_core.worldmodel.observation import observed_state

    seq = generate(cfg.preset, int(seed), duration_s, resolution_scale=cfg.resolution_scale, distort=False)
    frame_t = seq.t_s(seq.frame_times_ns())
    s4d = Semantic4DRunner(runner_cfg if runner_cfg is not None else
                           RunnerConfig(max_points=cfg.max_points, reanchor_every=cfg.reanchor_every))
    n_steps = int(np.floor(duration_s / step_s + 1e-9)) + 1
    steps = range(n_steps)
    if progress:
        from tqdm import tqdm

        steps = tqdm(steps, desc=progress, unit="step", mininterval=5.0)
    for k in steps:
        t = k * step_s
        idx = int(np.argmin(np.abs(frame_t - t)))
        if abs(frame_t[idx] - t) > 0.25 * step_s:
            continue
        f = seq.render_frame(idx)
        p4 = s4d.process(KeyframeInput(int(f.t_ns), k, f.image, seq.camera.K, f.T_world_cam,
                                       f.depth_m if cfg.use_depth else None))
        yield k, observed_state(p4.to_structured())


def _cache_key(seed: int, duration_s: float, step_s: float, cfg: PerceiveConfig) -> str:
    from genie4d_core.export.bundle import file_sha256
    from genie4d_core.semantic4d.infer import RunnerConfig, Semantic4DRunner

    h = hashlib.sha256(json.dumps({"seed": int(seed), "duration_s": duration_s, "step_s": step_s, **asdict(cfg)},
                                  sort_keys=True).encode())
    sources = Semantic4DRunner(RunnerConfig(max_points=cfg.max_points, reanchor_every=cfg.reanchor_every)).sources()
    for role in sorted(sources):
        h.update(f"{role}={file_sha256(sources[role])};".encode())
    return h.hexdigest()[:20]


def perceived_views(seed: int, duration_s: float, step_s: float, centroid_m: np.ndarray, heading_rad: np.ndarray,
                    cfg: PerceiveConfig | None = None, cache: bool = True,
                    progress: bool = False) -> list[list[np.ndarray | None]]:
    """Per true object o (``centroid_m`` (O, S, 3) true centroids [m, world], ``heading_rad`` (O, S)) and step k: its
    perceived points (n, 3) float32 in its body frame at k, or None where no cluster was given to it. The clusters
    are cached (world frame) under ``CACHE_DIR`` unless ``cache`` is False."""
    from genie4d_core.worldmodel.data import rotate_yaw

    cfg = cfg or PerceiveConfig()
    centroid_m = np.asarray(centroid_m, np.float64)
    heading_rad = np.asarray(heading_rad, np.float64)
    if centroid_m.ndim != 3 or centroid_m.shape[:2] != heading_rad.shape or centroid_m.shape[2] != 3:
        raise ConfigError(f"perceived_views: need centroids (O, S, 3) and headings (O, S), got {centroid_m.shape} "
                          f"and {heading_rad.shape}")
    n_obj, n_steps = heading_rad.shape
    path = CACHE_DIR / f"{_cache_key(seed, duration_s, step_s, cfg)}.npz"
    world = _load(path, n_obj, n_steps) if cache and path.is_file() else None
    if world is None:
        world = _world_views(seed, duration_s, step_s, centroid_m, cfg, progress)
        if cache:
            _save(path, world)
    return [[None if v is None else rotate_yaw(v - centroid_m[o, k], -heading_rad[o, k]).astype(np.float32)
             for k, v in enumerate(per)] for o, per in enumerate(world)]


def _world_views(seed: int, duration_s: float, step_s: float, centroid_m: np.ndarray, cfg: PerceiveConfig,
                 progress: bool) -> list[list[np.ndarray | None]]:
    """The largest cluster given to each object at each step, world frame [m]."""
    from genie4d_core.synth.scene import DYNAMIC_CLASS_IDS
    from genie4d_core.worldmodel.clusters import CLUSTER_LINK_M, MIN_OBJECT_POINTS, cluster_points

    n_obj, n_steps = centroid_m.shape[:2]
    out: list[list[np.ndarray | None]] = [[None] * n_steps for _ in range(n_obj)]
    for k, obs in perceive_steps(seed, duration_s, step_s, cfg,
                                 progress=f"perceived views, seed {seed}" if progress else None):
        if k >= n_steps:
            break
        xyz = np.stack([obs["x"], obs["y"], obs["z"]], axis=1).astype(np.float64)
        xyz = xyz[np.isfinite(xyz).all(axis=1) & np.isin(obs["label"], list(DYNAMIC_CLASS_IDS))]
        if len(xyz) < MIN_OBJECT_POINTS:
            continue
        cl = cluster_points(xyz, CLUSTER_LINK_M)
        for c in np.unique(cl):
            p = xyz[cl == c]
            if len(p) < MIN_OBJECT_POINTS:
                continue
            d = np.linalg.norm(centroid_m[:, k] - p.mean(axis=0), axis=1)
            o = int(np.argmin(d))
            if d[o] <= cfg.match_m and (out[o][k] is None or len(out[o][k]) < len(p)):
                out[o][k] = p.astype(np.float32)
    return out


def _load(path: Path, n_obj: int, n_steps: int) -> list[list[np.ndarray | None]] | None:
    with np.load(path) as z:
        pts, obj, step, off = z["points"], z["object"], z["step"], z["offset"]
    if len(obj) and (obj.max() >= n_obj or step.max() >= n_steps):
        return None  # another scene layout: recompute
    out: list[list[np.ndarray | None]] = [[None] * n_steps for _ in range(n_obj)]
    for i, (o, k) in enumerate(zip(obj, step, strict=True)):
        out[int(o)][int(k)] = pts[off[i]:off[i + 1]]
    return out


def _save(path: Path, views: list[list[np.ndarray | None]]) -> None:
    items = [(o, k, v) for o, per in enumerate(views) for k, v in enumerate(per) if v is not None]
    off = np.cumsum([0] + [len(v) for _, _, v in items])
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp.npz")
    np.savez_compressed(tmp, points=np.concatenate([v for _, _, v in items]) if items else np.zeros((0, 3), np.float32),
                        object=np.array([o for o, _, _ in items], np.int32),
                        step=np.array([k for _, k, _ in items], np.int32), offset=off)
    tmp.replace(path)


def with_perceived_views(trajs: list[ObjectTrajectory], data: DataConfig,
                         progress: bool = True) -> list[ObjectTrajectory]:
    """The trajectories of ``data.seeds`` (``data.object_trajectories`` output: all objects of each scene, in the
    scene's order) with ``perceived`` set from :func:`perceived_views`; unchanged where ``data.perceived`` is False."""
    from dataclasses import replace

    if not data.perceived:
        return list(trajs)
    by_seed: dict[int, list] = {}
    for o in trajs:
        by_seed.setdefault(int(o.seed), []).append(o)
    seen = {}
    for seed, objs in by_seed.items():
        cen = np.stack([o.points_m.mean(axis=1) for o in objs])
        head = np.stack([o.heading_rad for o in objs])
        seen[seed] = perceived_views(seed, data.duration_s, data.step_s, cen, head, PerceiveConfig(preset=data.preset),
                                     progress=progress)
    counts: dict[int, int] = {}
    out = []
    for o in trajs:
        k = counts.get(int(o.seed), 0)
        counts[int(o.seed)] = k + 1
        out.append(replace(o, perceived=tuple(seen[int(o.seed)][k])))
    return out
