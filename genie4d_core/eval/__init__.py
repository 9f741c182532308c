"""Evaluation metrics (docs/metrics.md). Trajectories: association, Umeyama alignment, ATE, RPE; loaders and plots.

Core math (numpy only) lives in :mod:`~genie4d_core.eval.trajectory`; file loading in
:mod:`~genie4d_core.eval.trajectory_io`; plotting (matplotlib, imported on use) in :mod:`~genie4d_core.eval.plot`.
"""
from genie4d_core.eval.errors import AlignmentError, AssociationError, DeltaError, EvalError, TrajectoryInputError
from genie4d_core.eval.plot import plot_trajectories
from genie4d_core.eval.trajectory import (
    DEFAULT_MAX_DIFF_NS,
    AteResult,
    RpeResult,
    Trajectory,
    as_trajectory,
    associate,
    ate,
    rpe,
    umeyama,
)
from genie4d_core.eval.trajectory_io import load_euroc_trajectory, load_trajectory, load_tum_trajectory

__all__ = [
    "DEFAULT_MAX_DIFF_NS",
    "AlignmentError",
    "AssociationError",
    "AteResult",
    "DeltaError",
    "EvalError",
    "RpeResult",
    "Trajectory",
    "TrajectoryInputError",
    "as_trajectory",
    "associate",
    "ate",
    "load_euroc_trajectory",
    "load_trajectory",
    "load_tum_trajectory",
    "plot_trajectories",
    "rpe",
    "umeyama",
]
