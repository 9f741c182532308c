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
                        smoothing_s: float = RECORDED_SMOOTHING_S, camera_of: str | None = None,
                        start_s: float = 0.0) -> SplineTrajectory:
    """A SplineTrajectory of BODY poses along the motion of ``path`` (``.csv``: EuRoC state, the body itself; else
    TUM). With ``camera_of`` (a preset name), a TUM file's poses are taken as the poses of that preset's camera, as
    TUM RGB-D ground truth is (the colour camera's optical centre), and turned into body poses through the preset's
    ``T_body_cam``: the rendered camera then moves and looks as the recorded camera did. Without it they are body
    poses. With ``place_in_preset`` the motion is then moved into that preset's street (rigid yaw + translation).
    ``start_s``: begin this far into the file (placed as the whole file is, so two windows of one file move through
    the same places: a later run on the same place). Bad files raise ConfigError."""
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
        if camera_of is not None and len(p):
            p, q = camera_to_body_poses(p, q, get_preset(camera_of).T_body_cam)
    if place_in_preset is not None and len(p):
        p, q, _ = place_in_scene(p, q, get_preset(place_in_preset))
    if start_s:
        length_s = (t[-1] - t[0]) * 1e-9 if len(t) else 0.0
        if not 0.0 <= start_s < length_s:
            raise ConfigError(f"--trajectory {path}: start {start_s} s is outside the file's {length_s:.1f} s")
        keep = t >= t[0] + round(start_s * 1e9)
        t, p, q = t[keep], p[keep], q[keep]
    try:
        return SplineTrajectory.from_recorded(t, p, q, smoothing_s=smoothing_s)
    except ValueError as exc:
        raise ConfigError(f"--trajectory {path}: {exc}") from None


def camera_to_body_poses(p_world_cam: np.ndarray, q_world_cam_xyzw: np.ndarray, T_body_cam: np.ndarray
                         ) -> tuple[np.ndarray, np.ndarray]:
    """Camera poses (N, 3) positions and (N, 4) xyzw quaternions -> the body poses of a rig with that
    ``T_body_cam``: T_world_body = T_world_cam · T_body_cam⁻¹."""
    from genie4d_core.geometry import matrix_to_quat_xyzw, quat_xyzw_to_matrix

    R_cb = T_body_cam[:3, :3].T
    t_cb = -R_cb @ T_body_cam[:3, 3]
    R_wc = np.stack([quat_xyzw_to_matrix(x) for x in q_world_cam_xyzw])
    p_wb = p_world_cam + np.einsum("nij,j->ni", R_wc, t_cb)
    q_wb = np.stack([matrix_to_quat_xyzw(R @ R_cb) for R in R_wc])
    return p_wb, q_wb


def named_or_recorded_trajectory(spec: str | Path, preset: str, place_in_scene: bool, start_s: float = 0.0
                                 ) -> SplineTrajectory:
    """``--trajectory``'s value: ``circuit`` (:mod:`genie4d_core.synth.circuit`, laps around the preset's street, the
    camera mounted as the preset's) unless a file of that name exists, else a recorded file (TUM poses taken as the
    preset's camera's; with ``place_in_scene`` moved into its street; from ``start_s``)."""
    from genie4d_core.synth.circuit import CIRCUIT_NAME, circuit_trajectory

    if str(spec) == CIRCUIT_NAME and not Path(spec).exists():
        if start_s:
            raise ConfigError("--trajectory-start applies to a recorded file, not to the circuit")
        return circuit_trajectory(get_preset(preset).T_body_cam)
    return recorded_trajectory(spec, preset if place_in_scene else None, camera_of=preset, start_s=start_s)
