"""Load trajectories for evaluation from TUM text files and EuRoC state CSVs (thin layer over the io readers).

Each loader returns a :class:`~genie4d_core.eval.trajectory.Trajectory`: ``t_ns`` (N,) int64 [ns], ``p_m`` (N, 3) [m],
``q_xyzw`` (N, 4); unpack with ``t_ns, p_m, q_xyzw = load_tum_trajectory(path)``.
"""
from __future__ import annotations

from pathlib import Path
from typing import Literal

import numpy as np

from genie4d_core.eval.trajectory import Trajectory
from genie4d_core.geometry.so3 import quat_wxyz_to_xyzw
from genie4d_core.io.errors import SourceError
from genie4d_core.io.groundtruth import read_euroc_state_csv, read_tum_trajectory

TrajectoryFormat = Literal["auto", "tum", "euroc"]


def load_tum_trajectory(path: str | Path, name: str | None = None) -> Trajectory:
    """TUM ``timestamp tx ty tz qx qy qz qw`` (seconds, ``#`` comments) -> Trajectory (name: the file stem)."""
    path = Path(path)
    return Trajectory.from_poses(read_tum_trajectory(path), name or path.stem)


def load_euroc_trajectory(path: str | Path, name: str | None = None) -> Trajectory:
    """EuRoC ``state_groundtruth_estimate0/data.csv`` (17 columns, or 8: stamp [ns], p, q w x y z) -> Trajectory."""
    path = Path(path)
    states = read_euroc_state_csv(path)
    return Trajectory(np.array([s.t_ns for s in states], dtype=np.int64),
                      np.array([s.p_world_m for s in states]),
                      quat_wxyz_to_xyzw(np.array([s.quat_world_body_wxyz for s in states])),
                      name or path.stem)


def load_trajectory(path: str | Path, fmt: TrajectoryFormat = "auto", name: str | None = None) -> Trajectory:
    """Load a TUM or EuRoC trajectory; ``auto``: comma-separated (``.csv``) -> EuRoC, anything else -> TUM."""
    path = Path(path)
    if fmt == "auto":
        fmt = "euroc" if path.suffix.lower() == ".csv" else "tum"
    if fmt == "euroc":
        return load_euroc_trajectory(path, name)
    if fmt == "tum":
        return load_tum_trajectory(path, name)
    raise SourceError(f"unknown trajectory format {fmt!r}; use 'tum', 'euroc' or 'auto'", path=path)
