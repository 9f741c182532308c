"""Figure of the world-model evaluation: code usage vs true actions (confusion) and a controllability rollout."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from genie4d_core.synth.scene import ACTION_NAMES, CLASS_TABLE
from genie4d_core.viz.mpl import save_figure


def plot_world_model(path: str | Path, conf: np.ndarray, control: dict, metrics: dict, kinds: list[str]) -> Path:
    """Left: (codes × true actions) counts, normalised per code. Middle / right: one start state of a cyclist and
    of a pedestrian rolled out 5 steps under every code (decoded centroid paths, top view, world axes, relative to
    the start), the true heading as an arrow."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(16, 5.2))
    ax = axes[0]
    norm = conf / np.maximum(conf.sum(axis=1, keepdims=True), 1)
    ax.imshow(norm, cmap="Blues", vmin=0, vmax=1, aspect="auto")
    for i in range(conf.shape[0]):
        for j in range(conf.shape[1]):
            if conf[i, j]:
                ax.text(j, i, str(conf[i, j]), ha="center", va="center", fontsize=7,
                        color="white" if norm[i, j] > 0.6 else "black")
    ax.set_xticks(range(len(ACTION_NAMES)), ACTION_NAMES, rotation=45, ha="right")
    ax.set_yticks(range(conf.shape[0]), [f"code {i} (n={conf[i].sum()})" for i in range(conf.shape[0])])
    ax.set_xlabel("true action")
    ax.set_title(f"codes vs true actions (held-out)\npurity {metrics['purity']:.3f}, NMI {metrics['nmi']:.3f}, "
                 f"{metrics['codes_used']} codes used", fontsize=10)
    cls = control["class_id"]
    meaning = control["meaning"]
    colors = plt.get_cmap("tab10")
    for ax, name in zip(axes[1:], ("cyclist", "pedestrian"), strict=True):
        cid = next(c.class_id for c in CLASS_TABLE if c.name == name)
        sel = np.flatnonzero(cls == cid)
        if not len(sel):
            ax.set_axis_off()
            continue
        s = int(sel[len(sel) // 2])
        start = control["start"][s]
        pts = control["points_now"][s]
        ax.scatter(pts[:, 0] - start[0], pts[:, 1] - start[1], s=4, c="0.6", label="points at t")
        h = control["heading_rad"][s]
        ax.arrow(0, 0, 0.5 * np.cos(h), 0.5 * np.sin(h), width=0.02, color="k", label="true heading")
        for c in range(control["paths"].shape[1]):
            p = np.vstack([start, control["paths"][s, c]]) - start
            lab = ACTION_NAMES[meaning[c]] if meaning[c] >= 0 else "-"
            ax.plot(p[:, 0], p[:, 1], "-o", ms=3, color=colors(c), label=f"code {c} ({lab})")
        ax.set_aspect("equal")
        ax.grid(alpha=0.3)
        ax.set_xlabel("x [m] (world, rel. to start)")
        ax.set_ylabel("y [m]")
        ax.set_title(f"{name}: 5-step rollout under each code ({control['paths'].shape[2] * 0.2:g} s)", fontsize=10)
        ax.legend(fontsize=7, loc="best")
    return save_figure(fig, path)
