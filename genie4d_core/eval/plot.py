"""Trajectory plots (matplotlib, Agg: no display needed; imported lazily so that the metrics stay numpy-only)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from genie4d_core.eval.errors import EvalError
from genie4d_core.eval.trajectory import AteResult, Trajectory, TrajectoryLike, as_trajectory, ate

_NS_PER_S = 1e9


def plot_trajectories(out_png: str | Path, ref: TrajectoryLike | None, est_aligned: AteResult | TrajectoryLike,
                      title: str = "") -> Path:
    """Write a PNG: top view (x–y) of reference and aligned estimate, and z [m] over time [s]; the ATE in the title.

    ref: the reference (drawn at full rate), or None to draw only the associated reference poses of an AteResult.
    est_aligned: an :class:`AteResult` (its ``p_est_aligned_m`` and ATE are used), or an already aligned trajectory
        (its ATE against ref is computed with ``alignment='none'``).
    Returns the path written (parent folders are created).
    """
    from matplotlib.figure import Figure  # Figure without pyplot: Agg canvas, no global backend state

    if isinstance(est_aligned, AteResult):
        res = est_aligned
        ref_t = as_trajectory(ref, "ref") if ref is not None else None
    else:
        if ref is None:
            raise EvalError("plot_trajectories: pass ref when est_aligned is a trajectory, not an AteResult")
        ref_t = as_trajectory(ref, "ref")
        res = ate(as_trajectory(est_aligned, "est"), ref_t, alignment="none")
    if ref_t is None:
        ref_t = Trajectory(res.t_ns, res.p_ref_m, name="ref")
    t0 = ref_t.t_ns[0]

    fig = Figure(figsize=(12, 5), dpi=110, layout="constrained")
    ax_xy, ax_z = fig.subplots(1, 2, gridspec_kw={"width_ratios": [1.2, 1.0]})
    ax_xy.plot(ref_t.p_m[:, 0], ref_t.p_m[:, 1], "-", color="0.35", lw=1.2, label=f"reference ({ref_t.name})")
    ax_xy.plot(res.p_est_aligned_m[:, 0], res.p_est_aligned_m[:, 1], "-", color="tab:blue", lw=1.0,
               label=f"estimate, aligned ({res.alignment})")
    ax_xy.plot(*ref_t.p_m[0, :2], "o", color="0.35", ms=5)
    ax_xy.plot(*res.p_est_aligned_m[0, :2], "o", color="tab:blue", ms=4)
    ax_xy.set_xlabel("x [m]")
    ax_xy.set_ylabel("y [m]")
    ax_xy.set_aspect("equal", adjustable="datalim")
    ax_xy.grid(True, alpha=0.3)
    ax_xy.legend(loc="best", fontsize=8)
    ax_xy.set_title("top view (x–y)", fontsize=10)

    ax_z.plot((ref_t.t_ns - t0) / _NS_PER_S, ref_t.p_m[:, 2], "-", color="0.35", lw=1.2, label="reference z")
    ax_z.plot((res.t_ns - t0) / _NS_PER_S, res.p_est_aligned_m[:, 2], "-", color="tab:blue", lw=1.0,
              label="estimate z")
    ax_err = ax_z.twinx()
    ax_err.plot((res.t_ns - t0) / _NS_PER_S, res.errors_m, "-", color="tab:red", lw=0.8, alpha=0.6)
    ax_err.set_ylabel("ATE per pose [m]", color="tab:red")
    ax_err.set_ylim(0.0, max(float(np.max(res.errors_m)) * 3.0, 1e-6))
    ax_z.set_xlabel("time [s]")
    ax_z.set_ylabel("z [m]")
    ax_z.grid(True, alpha=0.3)
    ax_z.legend(loc="upper left", fontsize=8)
    ax_z.set_title("height over time", fontsize=10)

    ate_text = f"ATE {res.alignment} RMSE {res.rmse_m:.4f} m (max {res.max_m:.4f} m, {res.n_pairs} poses)"
    if res.alignment == "sim3":
        ate_text += f", scale {res.scale:.4f}"
    fig.suptitle(f"{title} — {ate_text}" if title else ate_text, fontsize=11)
    out = Path(out_png)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
    return out
