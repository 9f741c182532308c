"""Classical baselines of the semantic-4D evaluation.

:func:`klt_tracks`: pyramidal Lucas-Kanade (OpenCV) chained frame to frame from the reference pixels, lifted to 3D
with the GROUND-TRUTH depth and GROUND-TRUTH poses (an upper-bound-ish classical baseline; lost tracks hold their
last 3D position) — row ``classical`` — or, row ``classical_model_depth``, the same 2D tracks lifted with the full
model's reconstruction head (the same depth and camera motion the model's own tracks have: what the tracking head
adds over 2D tracking).

:func:`klt_tracks_slam`: the same 2D tracks lifted with what the graph's SLAM knows
(:class:`~genie4d_core.semantic4d.slam_inputs.SlamGeometry`: the VIO's poses and the dense BA's depth, landmark
depth where nothing denser exists) — row ``classical_slam``, the classical baseline a robot can deploy.
"""
from __future__ import annotations

import numpy as np

from genie4d_core.semantic4d.data import SequenceFrames
from genie4d_core.semantic4d.slam_inputs import LANDMARK_RADIUS


def klt_pixel_tracks(frames: SequenceFrames, clip: list[int], uv0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pyramidal Lucas-Kanade (OpenCV) chained frame to frame from the query pixels uv0 (N, 2): (uv (T, N, 2)
    pixel positions in every clip frame, alive (T, N) bool: tracked so far and inside the image). A lost track
    keeps its last position."""
    import cv2

    def gray(k: int) -> np.ndarray:
        img = (frames.frame(k)["image"].transpose(1, 2, 0) * 255).astype(np.uint8)
        return cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)

    pts = uv0.astype(np.float32).reshape(-1, 1, 2)
    alive = np.ones(len(uv0), bool)
    uvs = np.zeros((len(clip), len(uv0), 2))
    oks = np.zeros((len(clip), len(uv0)), bool)
    prev = gray(clip[0])
    for t, k in enumerate(clip):
        if t > 0:
            cur = gray(k)
            nxt, st, _ = cv2.calcOpticalFlowPyrLK(prev, cur, pts, None, winSize=(15, 15), maxLevel=3)
            alive &= st.reshape(-1).astype(bool)
            pts = np.where(alive[:, None, None], nxt, pts)
            prev = cur
        uv = pts.reshape(-1, 2)
        inside = (uv[:, 0] >= 0) & (uv[:, 0] <= frames.W - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= frames.H - 1)
        alive &= inside
        uvs[t], oks[t] = uv, alive
    return uvs, oks


def klt_tracks(frames: SequenceFrames, clip: list[int], uv0: np.ndarray, recon: np.ndarray | None = None,
               pixel_tracks: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """(T, N, 3) classical KLT tracks of the query pixels uv0 (N, 2) in the reference camera frame, lifted with
    ground-truth depth + poses [m], or, with ``recon`` (T, 3, H, W), with a model's reconstruction head ^0X^j_j
    (frame j's geometry in the reference camera: the model's depth and camera motion, its scale); a lost track holds
    its last 3D position. ``pixel_tracks``: ``klt_pixel_tracks`` of the same clip (computed when None)."""
    from genie4d_core.geometry import T_inverse

    uvs, oks = pixel_tracks if pixel_tracks is not None else klt_pixel_tracks(frames, clip, uv0)
    T_ref_w = T_inverse(frames.frame(clip[0])["T_world_cam"])
    K = frames.K
    out = np.zeros((len(clip), len(uv0), 3))
    last = None
    for t, k in enumerate(clip):
        uv = uvs[t]
        ui = np.clip(np.round(uv[:, 0]).astype(int), 0, frames.W - 1)
        vi = np.clip(np.round(uv[:, 1]).astype(int), 0, frames.H - 1)
        if recon is None:
            z = frames.frame(k)["depth"][vi, ui]
            ok = oks[t] & (z > 0)
            Xc = np.stack([(uv[:, 0] - K[0, 2]) / K[0, 0] * z, (uv[:, 1] - K[1, 2]) / K[1, 1] * z, z], axis=1)
            T = T_ref_w @ frames.frame(k)["T_world_cam"]
            X = Xc @ T[:3, :3].T + T[:3, 3]
        else:
            ok = oks[t]
            X = recon[t][:, vi, ui].T.astype(np.float64)
        if last is None:
            last = X.copy()
        X = np.where(ok[:, None], X, last)
        out[t] = X
        last = X
    return out


def klt_tracks_slam(frames: SequenceFrames, clip: list[int], uv0: np.ndarray, geometry,
                    pixel_tracks: tuple[np.ndarray, np.ndarray] | None = None) -> tuple[np.ndarray, float]:
    """((T, N, 3) KLT tracks of the query pixels uv0 (N, 2) in the reference camera frame lifted with the SLAM's
    geometry (a :class:`~genie4d_core.semantic4d.slam_inputs.SlamGeometry` of the same sequence), coverage): each
    frame's pixel lifted with the depth the SLAM has there (:meth:`SlamGeometry.depth_into`: dense BA, landmarks
    within :data:`LANDMARK_RADIUS`, else the nearest known pixel's depth) and moved by the SLAM's poses of that
    frame and of the reference. A lost track, or one in a frame without a pose in the reference's segment, holds its
    last 3D position (a reference without any depth: 1 m along the ray). ``coverage``: the fraction of (frame,
    track) points lifted from depth measured at their pixel (not filled from a neighbour) with the SLAM's poses."""
    uvs, oks = pixel_tracks if pixel_tracks is not None else klt_pixel_tracks(frames, clip, uv0)
    K = frames.K
    radius = LANDMARK_RADIUS * frames.W
    t_ref = int(frames.t_ns[clip[0]])
    out = np.zeros((len(clip), len(uv0), 3))
    lifted = np.zeros((len(clip), len(uv0)), bool)
    last = None
    for t, k in enumerate(clip):
        uv = uvs[t]
        ui = np.clip(np.round(uv[:, 0]).astype(int), 0, frames.W - 1)
        vi = np.clip(np.round(uv[:, 1]).astype(int), 0, frames.H - 1)
        rays = np.stack([(uv[:, 0] - K[0, 2]) / K[0, 0], (uv[:, 1] - K[1, 2]) / K[1, 1], np.ones(len(uv))], 1)
        T = geometry.relative_pose(int(frames.t_ns[k]), t_ref)  # camera k -> the reference camera
        if T is not None:
            d = geometry.depth_into(int(frames.t_ns[k]), K, frames.W, frames.H, radius, fill=True)[vi, ui]
            z = np.abs(d).astype(np.float64)
            ok = oks[t] & (z > 0)
        else:
            d, z, T, ok = np.zeros(len(uv)), np.zeros(len(uv)), np.eye(4), np.zeros(len(uv), bool)
        X = (rays * z[:, None]) @ T[:3, :3].T + T[:3, 3]
        if last is None:
            last = np.where((z > 0)[:, None], X, rays)
        X = np.where(ok[:, None], X, last)
        out[t], lifted[t], last = X, ok & (d > 0), X
    return out, float(lifted.mean()) if lifted.size else 0.0
