"""Ground-truth 3D point tracks: surface points of the static scene and of every dynamic object (moving with their
part), their world positions at every frame, and per-frame visibility.

A point is **visible** in a frame when it is in front of the camera (z > near), its projection (through the lens
model) rounds to a pixel inside the image, that pixel's rendered surface is the point's own quad (no occluder), and
the projected depth agrees with the rendered depth (|z − depth| <= max(5 cm, 3 % z)).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from genie4d_core.synth.camera import project_points
from genie4d_core.synth.scene import Scene
from genie4d_core.types import CameraModel

STATIC_REGION_M = ((-15.0, 15.0), (-5.5, 9.5), (-0.1, 12.0))
"""(x, y, z) box [m] in which static track points are sampled (the part of the street the cameras look at)."""
_EDGE_MARGIN = 0.03  # sample s, t in [margin, 1 - margin] of a quad: points right on an edge flicker between quads


@dataclass(frozen=True, eq=False)
class TrackAnchors:
    """N tracked surface points and what they are attached to."""

    object_index: np.ndarray
    """(N,) int32 index into Scene.objects, -1 for static points."""
    part_index: np.ndarray
    """(N,) int32 part index within the object, -1 for static points."""
    p_anchor_m: np.ndarray
    """(N, 3) position: world frame for static points, part frame for dynamic ones [m]."""
    prim_id: np.ndarray
    """(N,) int32 primitive id (quad index in Scene.quads_at order) the point lies on."""
    instance_id: np.ndarray
    """(N,) int32 instance id (0 = static)."""
    label: np.ndarray
    """(N,) int32 semantic class id."""

    def __len__(self) -> int:
        return int(self.prim_id.shape[0])


def sample_track_anchors(scene: Scene, seed: int, n_static: int, n_per_object: int) -> TrackAnchors:
    """Area-weighted random surface points (seeded): n_static inside STATIC_REGION_M, n_per_object per object
    (on all faces but the bottom ones)."""
    rng = np.random.default_rng([int(seed), 0x7AC])
    st = scene.static
    obj_idx, part_idx, pts, prims, inst, lab = [], [], [], [], [], []
    if n_static > 0:
        area = st.area_m2
        prob = area / area.sum()
        (x0, x1), (y0, y1), (z0, z1) = STATIC_REGION_M
        got = 0
        for _ in range(1000):
            m = 4 * (n_static - got) + 16
            q = rng.choice(len(st), size=m, p=prob)
            s, t = rng.uniform(_EDGE_MARGIN, 1 - _EDGE_MARGIN, size=(2, m))
            p = st.origin_m[q] + s[:, None] * st.e1_m[q] + t[:, None] * st.e2_m[q]
            keep = ((p[:, 0] >= x0) & (p[:, 0] <= x1) & (p[:, 1] >= y0) & (p[:, 1] <= y1) & (p[:, 2] >= z0)
                    & (p[:, 2] <= z1))
            q, p = q[keep][: n_static - got], p[keep][: n_static - got]
            pts.append(p)
            prims.append(q)
            obj_idx.append(np.full(len(q), -1))
            part_idx.append(np.full(len(q), -1))
            inst.append(np.zeros(len(q), int))
            lab.append(st.class_id[q])
            got += len(q)
            if got >= n_static:
                break
    offsets = scene.object_quad_offsets()
    for k, (obj, (o_, e1, e2)) in enumerate(zip(scene.objects, scene.part_faces, strict=True)):
        if n_per_object <= 0:
            break
        n_parts, n_faces = o_.shape[:2]
        area = np.linalg.norm(np.cross(e1, e2), axis=-1)  # (P, F)
        area[:, 5:] = 0.0  # no points on bottom faces
        flat = rng.choice(n_parts * n_faces, size=n_per_object, p=(area / area.sum()).ravel())
        pi, fi = flat // n_faces, flat % n_faces
        s, t = rng.uniform(_EDGE_MARGIN, 1 - _EDGE_MARGIN, size=(2, n_per_object))
        pts.append(o_[pi, fi] + s[:, None] * e1[pi, fi] + t[:, None] * e2[pi, fi])
        prims.append(offsets[k] + flat)
        obj_idx.append(np.full(n_per_object, k))
        part_idx.append(pi)
        inst.append(np.full(n_per_object, obj.instance_id))
        lab.append(np.full(n_per_object, obj.class_id))

    def cat(parts: list, shape: tuple[int, ...], dtype: type) -> np.ndarray:
        return np.concatenate(parts).astype(dtype) if parts else np.zeros(shape, dtype)

    return TrackAnchors(cat(obj_idx, (0,), np.int32), cat(part_idx, (0,), np.int32), cat(pts, (0, 3), np.float64),
                        cat(prims, (0,), np.int32), cat(inst, (0,), np.int32), cat(lab, (0,), np.int32))


def anchor_positions(scene: Scene, anchors: TrackAnchors, t_s: float) -> np.ndarray:
    """(N, 3) world positions [m] of the anchors at t_s [s since sequence start]."""
    p = anchors.p_anchor_m.copy()
    for k, obj in enumerate(scene.objects):
        sel = anchors.object_index == k
        if not np.any(sel):
            continue
        T = obj.T_world_parts(t_s)[anchors.part_index[sel]]  # (n, 4, 4)
        p[sel] = np.einsum("nij,nj->ni", T[:, :3, :3], anchors.p_anchor_m[sel]) + T[:, :3, 3]
    return p


def point_visibility(camera: CameraModel, T_world_cam: np.ndarray, p_world_m: np.ndarray, prim_id: np.ndarray,
                     depth_m: np.ndarray, rendered_prim: np.ndarray, near_m: float = 0.05
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(visible (N,) bool, uv_px (N, 2), z_m (N,)) of world points against one rendered frame."""
    R, t = T_world_cam[:3, :3], T_world_cam[:3, 3]
    p_cam = (p_world_m - t) @ R  # R^T (p - t)
    uv, z = project_points(camera, p_cam)
    with np.errstate(invalid="ignore"):
        cols = np.floor(uv[:, 0] + 0.5)
        rows = np.floor(uv[:, 1] + 0.5)
        inside = (z > near_m) & (cols >= 0) & (cols < camera.width) & (rows >= 0) & (rows < camera.height)
    visible = np.zeros(len(z), bool)
    idx = np.flatnonzero(inside)
    if len(idx):
        r, c = rows[idx].astype(int), cols[idx].astype(int)
        same = rendered_prim[r, c] == prim_id[idx]
        d = depth_m[r, c]
        close = np.abs(d - z[idx]) <= np.maximum(0.05, 0.03 * z[idx])
        visible[idx] = same & close
    return visible, uv, z


@dataclass(frozen=True, eq=False)
class PointTracks:
    """Ground-truth tracks of N points over T frames."""

    t_ns: np.ndarray
    """(T,) int64 frame stamps [ns]."""
    p_world_m: np.ndarray
    """(T, N, 3) float32 world positions [m]."""
    uv_px: np.ndarray
    """(T, N, 2) float32 pixel coordinates in the output image (lens model applied; NaN behind the camera)."""
    depth_m: np.ndarray
    """(T, N) float32 depth z of the point in the camera optical frame [m] (may be <= 0: behind)."""
    visible: np.ndarray
    """(T, N) bool: in view, in front and not occluded."""
    instance_id: np.ndarray
    """(N,) int32 instance id (0 = static)."""
    label: np.ndarray
    """(N,) int32 semantic class id."""
    prim_id: np.ndarray
    """(N,) int32 quad the point lies on."""
    object_index: np.ndarray
    """(N,) int32 dynamic object index (-1 = static)."""


class TrackRecorder:
    """Fills PointTracks frame by frame (from renders made anyway) so the frames are rendered once."""

    def __init__(self, scene: Scene, anchors: TrackAnchors, camera: CameraModel, frame_t_ns: np.ndarray,
                 near_m: float) -> None:
        self.scene, self.anchors, self.camera, self.near_m = scene, anchors, camera, near_m
        n, T = len(anchors), len(frame_t_ns)
        self.t_ns = np.asarray(frame_t_ns, np.int64)
        self.p = np.zeros((T, n, 3), np.float32)
        self.uv = np.zeros((T, n, 2), np.float32)
        self.z = np.zeros((T, n), np.float32)
        self.vis = np.zeros((T, n), bool)
        self.done = np.zeros(T, bool)

    def add(self, k: int, t_s: float, T_world_cam: np.ndarray, depth_m: np.ndarray, prim_id: np.ndarray) -> None:
        p = anchor_positions(self.scene, self.anchors, t_s)
        vis, uv, z = point_visibility(self.camera, T_world_cam, p, self.anchors.prim_id, depth_m, prim_id, self.near_m)
        self.p[k], self.uv[k], self.z[k], self.vis[k] = p, uv, z, vis
        self.done[k] = True

    @property
    def complete(self) -> bool:
        return bool(np.all(self.done))

    def result(self) -> PointTracks:
        a = self.anchors
        return PointTracks(self.t_ns, self.p, self.uv, self.z, self.vis, a.instance_id, a.label, a.prim_id,
                           a.object_index)
