"""Place a recorded trajectory (EuRoC / TUM ground truth, in its own mocap frame) into the synthetic street.

A rigid yaw rotation about the world z axis and a translation — gravity stays along -z, so the motion, and hence the
IMU it produces, is unchanged: the trajectory's mean position moves to the preset's ``traj_center_m`` and the mean
horizontal direction of the camera's optical axis turns to the preset's viewing direction (the north façade)."""
from __future__ import annotations

import numpy as np

from genie4d_core.geometry import quat_xyzw_to_matrix, so3_batch
from genie4d_core.synth.presets import SynthPreset


def place_in_scene(p_world_m: np.ndarray, quat_xyzw: np.ndarray, preset: SynthPreset
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(N, 3) body positions and (N, 4) body orientations of a recorded trajectory -> the same motion in the
    preset's street: (p (N, 3), quat_xyzw (N, 4), T_scene_recorded (4, 4))."""
    p = np.asarray(p_world_m, float)
    R = quat_xyzw_to_matrix(np.asarray(quat_xyzw, float))
    R_body_cam = np.asarray(preset.T_body_cam_rows, float)[:3, :3]
    optical_axis_world = R @ R_body_cam @ np.array([0.0, 0.0, 1.0])  # (N, 3)
    mean_dir = optical_axis_world[:, :2].mean(axis=0)
    yaw = preset.traj_angle_mean_rad[0] - np.arctan2(mean_dir[1], mean_dir[0])
    c, s = np.cos(yaw), np.sin(yaw)
    Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    t = np.asarray(preset.traj_center_m, float) - Rz @ p.mean(axis=0)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = Rz, t
    return p @ Rz.T + t, so3_batch.matrix_to_quat_xyzw(Rz @ R), T
