"""Recorded motions as synthetic trajectories: a ground-truth file (EuRoC state CSV of the body, or a TUM
trajectory) read, optionally moved into a preset's street, and turned into a low-passed spline
(:meth:`~genie4d_core.synth.trajectory.SplineTrajectory.from_recorded`), so a camera and an IMU can be rendered
along the real motion. Used by ``genie4d synth --trajectory``, ``genie4d eval vio --trajectory`` and the VIO matrix
benchmark."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from genie4d_core.errors import ConfigError
from genie4d_core.io.groundtruth import read_euroc_state_csv, read_tum_trajectory
from genie4d_core.synth.placement import place_in_scene
from genie4d_core.synth.presets import get_preset
from genie4d_core.synth.trajectory import RECORDED_SMOOTHING_S, SplineTrajectory


def recorded_trajectory(path: str | Path, place_in_preset: str | None = None,
                        smoothing_s: float = RECORDED_SMOOTHING_S) -> SplineTrajectory:
    """A SplineTrajectory along the poses of ``path`` (``.csv``: EuRoC state; else TUM); with ``place_in_preset``
    the motion is first moved into that preset's street (rigid yaw + translation). Bad files raise ConfigError."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"--trajectory {path}: no such file")
    if path.suffix == ".csv":
        states = read_euroc_state_csv(path)
        t = np.array([s.t_ns for s in states], np.int64)
        p = np.array([s.p_world_m for s in states]).reshape(-1, 3)
        q = np.array([s.quat_world_body_wxyz[[1, 2, 3, 0]] for s in states]).reshape(-1, 4)
    else:
        poses = read_tum_trajectory(path)
        t = np.array([s.t_ns for s in poses], np.int64)
        p = np.array([s.p_parent_m for s in poses]).reshape(-1, 3)
        q = np.array([s.quat_xyzw for s in poses]).reshape(-1, 4)
    if place_in_preset is not None and len(p):
        p, q, _ = place_in_scene(p, q, get_preset(place_in_preset))
    try:
        return SplineTrajectory.from_recorded(t, p, q, smoothing_s=smoothing_s)
    except ValueError as exc:
        raise ConfigError(f"--trajectory {path}: {exc}") from None
