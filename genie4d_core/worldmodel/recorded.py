"""Object trajectories from a synthetic export folder (``genie4d synth`` output: ``gt/tracks.npz`` +
``gt/actions.csv``), for ``genie4d eval world-model --source PATH``.

The ground-truth point tracks of every dynamic instance are resampled at the world-model step (nearest frame) and
thinned to ``n_points`` (fixed evenly spaced subset); the true action of a step interval comes from ``actions.csv``.
Headings are not part of the export, so they are NaN (the controllability direction check is skipped).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from genie4d_core.errors import ConfigError
from genie4d_core.synth.scene import CLASS_IDS
from genie4d_core.worldmodel.data import ObjectTrajectory


def _segment(t0_s: np.ndarray, t_s: np.ndarray) -> np.ndarray:
    """Index of the span (starts t0_s, sorted) containing each t_s."""
    return np.clip(np.searchsorted(t0_s, t_s, side="right") - 1, 0, len(t0_s) - 1)


def trajectories_from_export(folder: Path, step_s: float, n_points: int) -> tuple[list[ObjectTrajectory], str]:
    from genie4d_core.synth.export import read_actions_csv

    gt = folder / "gt" if (folder / "gt").is_dir() else folder
    tracks, actions = gt / "tracks.npz", gt / "actions.csv"
    if not tracks.is_file() or not actions.is_file():
        raise ConfigError(f"--source {folder}: not a synthetic preset name and no {tracks} / {actions} there "
                          "(the world-model evaluation needs ground-truth object points and actions)")
    try:
        with np.load(tracks) as f:
            t_ns, p, inst, label = f["t_ns"], f["p_world_m"], f["instance_id"], f["label"]
        spans = read_actions_csv(actions)
    except (OSError, KeyError, ValueError) as e:
        raise ConfigError(f"--source {folder}: unreadable ground truth: {e}") from e
    if len(t_ns) < 2:
        raise ConfigError(f"--source {folder}: fewer than 2 frames of tracks")
    t_s = (t_ns - t_ns[0]) * 1e-9
    steps = np.arange(0.0, t_s[-1] + 1e-9, step_s)
    fi = np.clip(np.searchsorted(t_s, steps), 0, len(t_s) - 1)
    out = []
    for iid in sorted(int(i) for i in np.unique(inst) if i > 0):
        cols = np.flatnonzero(inst == iid)
        if len(cols) < 8 or len(steps) < 3:
            continue
        cols = cols[np.linspace(0, len(cols) - 1, min(n_points, len(cols))).astype(int)]
        mine = sorted((s for s in spans if s[0] == iid), key=lambda s: s[3])
        if not mine:
            continue
        t0 = np.array([(s[3] - t_ns[0]) * 1e-9 for s in mine])
        act = np.array([s[1] for s in mine])
        tk = t_s[fi]
        mid = 0.5 * (tk[:-1] + tk[1:])
        cid = int(label[cols[0]])
        out.append(ObjectTrajectory(0, iid, cid, "cyclist" if cid == CLASS_IDS["cyclist"] else "walker", tk,
                                    p[fi][:, cols].astype(np.float32), np.full(len(fi), np.nan),
                                    act[_segment(t0, mid)].astype(np.int64),
                                    _segment(t0, tk[:-1] + 1e-9) == _segment(t0, tk[1:] - 1e-9)))
    if not out:
        raise ConfigError(f"--source {folder}: no dynamic object with >= 8 tracked points and actions")
    return out, f"synthetic export {folder} ({len(out)} objects, {t_s[-1]:.1f} s, ground-truth tracks)"
