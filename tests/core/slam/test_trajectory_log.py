"""TrajectoryLog: the compact whole-run pose record of the vigs_slam node (exact stamps, any length)."""
from __future__ import annotations

import numpy as np

from genie4d_core.geometry import make_T, quat_xyzw_to_matrix
from genie4d_core.slam.vio import TrajectoryLog


def test_trajectory_log_keeps_exact_stamps_and_poses_across_blocks() -> None:
    rng = np.random.default_rng(3)
    log = TrajectoryLog("odom", "base_link")
    n = TrajectoryLog.BLOCK + 17
    stamps = 1_403_636_579_763_555_584 + np.arange(n, dtype=np.int64) * 50_000_001  # not representable as float64
    quats = rng.normal(size=(n, 4))
    quats /= np.linalg.norm(quats, axis=1, keepdims=True)
    quats[quats[:, 3] < 0] *= -1
    poses = [make_T(quat_xyzw_to_matrix(q), rng.normal(size=3)) for q in quats]
    for t, T in zip(stamps, poses, strict=True):
        log.append(int(t), T)
    out = log.pose_samples()
    assert len(log) == n == len(out)
    assert [s.t_ns for s in out] == [int(t) for t in stamps], "stamps exact to the nanosecond"
    assert np.allclose([s.p_parent_m for s in out], [T[:3, 3] for T in poses])
    q_out = np.array([s.quat_xyzw for s in out])
    assert np.allclose(np.abs(np.sum(q_out * quats, axis=1)), 1.0, atol=1e-9)
    assert out[0].parent_frame == "odom" and out[0].child_frame == "base_link"
    log.clear()
    assert len(log) == 0 and log.pose_samples() == []
