"""Which of an object's surface points the camera of its synthetic sequence sees at each world-model step.

A perception stage observes only the visible side of each object (self-occlusion, other objects in front, the image
border). Training windows that keep the anchors the camera saw (``AugmentConfig.visible_prob``) teach the world
model the partial views it gets at run time. Visibility comes from a geometry-only render of the sequence (the
camera frame nearest each step): an anchor is seen when it projects inside the image, in front of the camera, and
no nearer surface covers its pixel (rendered depth within ``depth_tolerance_m`` of the anchor's depth or beyond).
"""
from __future__ import annotations

import numpy as np

from genie4d_core.errors import ConfigError


def anchor_visibility(points_m: np.ndarray, T_world_cam: np.ndarray, K: np.ndarray, depth_m: np.ndarray,
                      depth_tolerance_m: float = 0.15) -> np.ndarray:
    """(n, 3) world points [m], camera pose (4, 4), intrinsics (3, 3), rendered depth (H, W) [m, 0 = nothing] ->
    (n,) bool: the point is seen by that camera."""
    if depth_tolerance_m <= 0:
        raise ConfigError(f"depth_tolerance_m must be > 0, got {depth_tolerance_m}")
    T_cam_world = np.linalg.inv(np.asarray(T_world_cam, np.float64))
    p = np.asarray(points_m, np.float64) @ T_cam_world[:3, :3].T + T_cam_world[:3, 3]
    z = p[:, 2]
    front = z > 1e-3
    zs = np.where(front, z, 1.0)
    u = np.round(K[0, 0] * p[:, 0] / zs + K[0, 2]).astype(np.int64)
    v = np.round(K[1, 1] * p[:, 1] / zs + K[1, 2]).astype(np.int64)
    h, w = depth_m.shape
    inside = front & (u >= 0) & (u < w) & (v >= 0) & (v < h)
    seen = np.zeros(len(p), bool)
    d = depth_m[v[inside], u[inside]]
    seen[inside] = (d <= 0) | (d >= z[inside] - depth_tolerance_m)
    return seen


def sequence_visibility(preset: str, seed: int, duration_s: float, step_times_s: np.ndarray,
                        object_points_m: list[np.ndarray], resolution_scale: float = 0.25) -> list[np.ndarray]:
    """Visibility of every object's points at every step of scene ``seed``: object_points_m is one (S, n, 3) array per
    object (the world-model trajectories' points, S = len(step_times_s)); returns one (S, n) bool array per object.
    Steps with no camera frame within a quarter step are all False."""
    from genie4d_core.synth import generate

    seq = generate(preset, int(seed), duration_s, resolution_scale=resolution_scale, distort=False)
    frame_t = seq.t_s(seq.frame_times_ns())
    K = seq.camera.K
    out = [np.zeros(p.shape[:2], bool) for p in object_points_m]
    step = float(step_times_s[1] - step_times_s[0]) if len(step_times_s) > 1 else 1.0
    for k, t in enumerate(step_times_s):
        idx = int(np.argmin(np.abs(frame_t - t)))
        if abs(frame_t[idx] - t) > 0.25 * step:
            continue
        f = seq.render_frame(idx, with_image=False)
        for o, pts in enumerate(object_points_m):
            out[o][k] = anchor_visibility(pts[k], f.T_world_cam, K, f.depth_m)
    return out
