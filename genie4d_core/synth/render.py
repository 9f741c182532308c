"""CPU ray caster (vectorised numpy + OpenCV): RGB / mono image, metric depth, semantic and instance labels.

Camera convention: OpenCV optical frame (x right, y down, z forward); ``T_world_cam`` is the pose of that frame in
the world. Every pixel casts the ray (x, y, 1) of its ``RayTable`` (undistorted through the lens model when the
camera has radtan distortion), so a hit at ray parameter t has **depth z = t** along the optical axis.

Per primitive (one-sided rectangle) the caster culls back faces, clips the rectangle to the near plane, projects it
and tests only the rays inside its pixel window; the nearest hit wins (z-buffer). Outputs:

- ``depth_m``: float32 metres along the optical axis; **0.0 where no surface is hit (sky)** (as TUM's "0 = no data").
- ``labels``: uint8 semantic class ids (``scene.CLASS_TABLE``; 0 = sky); ``instances``: uint16 (0 = static/sky).
- ``image``: float32 linear digital numbers in [0, 255] (before realism), (H, W) mono or (H, W, 3) RGB.

Textures are procedural (``textures``), looked up from the hit's surface coordinates with a per-pixel pre-filtered
level chosen from the pixel footprint. Distortion: ``rays`` renders the distorted camera directly; ``remap``
renders a wider pinhole canvas and resamples it with cv2.remap (linear for the image, nearest for depth / ids).
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from genie4d_core.synth.camera import RayTable, _coeffs, camera_rays, pinhole_rays, undistort_normalized
from genie4d_core.synth.scene import QuadSet, Scene, quad_shade
from genie4d_core.synth.textures import TEXTURE_LEVELS, TEXTURE_SIZE
from genie4d_core.types import CameraModel

_SKY_HORIZON_RGB = np.array([205.0, 218.0, 236.0], np.float32)
_SKY_ZENITH_RGB = np.array([92.0, 138.0, 206.0], np.float32)
_LUMA = np.array([0.299, 0.587, 0.114], np.float32)
# Quads are grown by this much [m] in the inside test: float32 rounding would otherwise leave one-pixel cracks
# between adjacent quads (road | crosswalk) through which the sky shows.
_EDGE_EPS_M = np.float32(2e-3)


@dataclass(frozen=True, eq=False)
class GBuffer:
    """Per-pixel nearest hit."""

    depth_m: np.ndarray
    """(H, W) float32 depth z [m]; 0 where nothing is hit."""
    prim_id: np.ndarray
    """(H, W) int32 index of the hit quad in ``Scene.quads_at`` order; -1 where nothing is hit."""
    u_m: np.ndarray
    """(H, W) float32 hit coordinate along the quad's e1 [m]."""
    v_m: np.ndarray
    """(H, W) float32 hit coordinate along the quad's e2 [m]."""
    n_dot_ray: np.ndarray
    """(H, W) float32 n·(x, y, 1) of the hit (negative; -1 where nothing is hit), for texture filtering."""


@dataclass(frozen=True, eq=False)
class RenderOutput:
    """Everything rendered for one frame, in output-image pixels."""

    depth_m: np.ndarray
    """(H, W) float32 depth z [m] (0 = sky)."""
    prim_id: np.ndarray
    """(H, W) int32 primitive id (-1 = sky)."""
    labels: np.ndarray
    """(H, W) uint8 semantic class id."""
    instances: np.ndarray
    """(H, W) uint16 instance id."""
    image: np.ndarray | None
    """(H, W) or (H, W, 3) float32 linear DN before realism; None when only geometry was asked for."""


def _clip_near(corners: np.ndarray, near: float) -> np.ndarray:
    """Sutherland–Hodgman clip of a convex polygon (K, 3) against z >= near."""
    out = []
    k = len(corners)
    for i in range(k):
        a, b = corners[i], corners[(i + 1) % k]
        ina, inb = a[2] >= near, b[2] >= near
        if ina:
            out.append(a)
        if ina != inb:
            s = (near - a[2]) / (b[2] - a[2])
            out.append(a + s * (b - a))
    return np.array(out) if out else np.zeros((0, 3))


def cast_rays(quads_cam: QuadSet, rays: RayTable, near_m: float = 0.05) -> GBuffer:
    """Nearest hit of every pixel ray with the quads (given in the camera optical frame)."""
    H, W = rays.height, rays.width
    zbuf = np.full((H, W), np.inf, np.float32)
    prim = np.full((H, W), -1, np.int32)
    u_img = np.zeros((H, W), np.float32)
    v_img = np.zeros((H, W), np.float32)
    ndot = np.full((H, W), -1.0, np.float32)
    o, e1, e2 = quads_cam.origin_m, quads_cam.e1_m, quads_cam.e2_m
    n = quads_cam.normal
    len1 = np.linalg.norm(e1, axis=1)
    len2 = np.linalg.norm(e2, axis=1)
    u1, u2 = e1 / len1[:, None], e2 / len2[:, None]
    num = np.einsum("qi,qi->q", n, o)  # n·(o - camera centre), camera at the origin
    front = num < -1e-9
    corners = np.stack([o, o + e1, o + e1 + e2, o + e2], axis=1)  # (Q, 4, 3)
    zc = corners[..., 2]
    all_in = np.all(zc >= near_m, axis=1)
    any_in = np.any(zc >= near_m, axis=1)
    x_lo, x_hi = float(rays.col_x_lo[0]), float(rays.col_x_hi[-1])
    y_lo, y_hi = float(rays.row_y_lo[0]), float(rays.row_y_hi[-1])
    with np.errstate(divide="ignore", invalid="ignore"):
        proj = corners[..., :2] / zc[..., None]
    near32 = np.float32(near_m)
    for q in np.flatnonzero(front & any_in):
        if all_in[q]:
            pts = proj[q]
        else:
            poly = _clip_near(corners[q], near_m)
            if len(poly) < 3:
                continue
            pts = poly[:, :2] / poly[:, 2:3]
        xmin, ymin = pts.min(axis=0)
        xmax, ymax = pts.max(axis=0)
        if xmax < x_lo or xmin > x_hi or ymax < y_lo or ymin > y_hi:
            continue
        r0, r1, c0, c1 = rays.window(xmin, xmax, ymin, ymax)
        if r1 <= r0 or c1 <= c0:
            continue
        nx, ny, nz = (np.float32(v) for v in n[q])
        ax, ay, az = (np.float32(v) for v in u1[q])
        bx, by, bz = (np.float32(v) for v in u2[q])
        if rays.separable:
            xs, ys = rays.x_cols[c0:c1][None, :], rays.y_rows[r0:r1][:, None]
        else:
            xs, ys = rays.x[r0:r1, c0:c1], rays.y[r0:r1, c0:c1]
        den = (nx * xs + nz) + ny * ys
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.float32(num[q]) / den
        zb = zbuf[r0:r1, c0:c1]
        mask = (t > near32) & (t < zb)
        u = t * ((ax * xs + az) + ay * ys)
        u -= np.float32(u1[q] @ o[q])
        mask &= (u >= -_EDGE_EPS_M) & (u <= np.float32(len1[q] + _EDGE_EPS_M))
        v = t * ((bx * xs + bz) + by * ys)
        v -= np.float32(u2[q] @ o[q])
        mask &= (v >= -_EDGE_EPS_M) & (v <= np.float32(len2[q] + _EDGE_EPS_M))
        np.copyto(zb, t, where=mask)
        np.copyto(prim[r0:r1, c0:c1], np.int32(q), where=mask)
        np.copyto(u_img[r0:r1, c0:c1], u, where=mask)
        np.copyto(v_img[r0:r1, c0:c1], v, where=mask)
        np.copyto(ndot[r0:r1, c0:c1], den, where=mask)
    zbuf[prim < 0] = 0.0
    return GBuffer(zbuf, prim, u_img, v_img, ndot)


def transform_quads(quads: QuadSet, T_cam_world: np.ndarray) -> QuadSet:
    """Quads expressed in another frame (p_cam = T_cam_world p_world)."""
    R, t = T_cam_world[:3, :3], T_cam_world[:3, 3]
    return QuadSet(quads.origin_m @ R.T + t, quads.e1_m @ R.T, quads.e2_m @ R.T, quads.material, quads.class_id,
                   quads.instance_id)


class Renderer:
    """Renders a scene through one camera. Build once per sequence (ray tables, lookup tables), then ``render``."""

    def __init__(self, scene: Scene, camera: CameraModel, *, mono: bool, distortion_method: str = "rays",
                 near_m: float = 0.05) -> None:
        self.scene = scene
        self.camera = camera
        self.mono = mono
        self.near_m = float(near_m)
        self.remap: RemapDistortion | None = None
        distorted = any(_coeffs(camera))
        if distorted and distortion_method == "remap":
            self.remap = RemapDistortion(camera)
            self.rays = self.remap.canvas_rays  # same focal lengths as the camera
        else:
            self.rays = camera_rays(camera)
        self.render_fx, self.render_fy = camera.fx, camera.fy
        m = scene.material_arrays()
        self._mat_tex = m["texture"]
        self._mat_inv_u = m["inv_texel_u"]
        self._mat_inv_v = m["inv_texel_v"]
        self._mat_tint = m["tint"]
        self._atlas_flat = scene.atlas.flat
        inv_n = 1.0 / np.sqrt(self.rays.x.astype(np.float64) ** 2 + self.rays.y.astype(np.float64) ** 2 + 1.0)
        self._inv_norm = inv_n.astype(np.float32)

    def render(self, t_s: float, T_world_cam: np.ndarray, *, with_image: bool = True) -> RenderOutput:
        """Render at t_s [s since sequence start] from camera pose T_world_cam (4, 4)."""
        quads = self.scene.quads_at(t_s)
        R_wc, p_wc = T_world_cam[:3, :3], T_world_cam[:3, 3]
        T_cw = np.eye(4)
        T_cw[:3, :3], T_cw[:3, 3] = R_wc.T, -R_wc.T @ p_wc
        gb = cast_rays(transform_quads(quads, T_cw), self.rays, self.near_m)
        image = self.shade(gb, quads, R_wc) if with_image else None
        depth, prim = gb.depth_m, gb.prim_id
        if self.remap is not None:
            depth, prim, image = self.remap.apply(depth, prim, image)
        lut_cls = np.concatenate([[0], quads.class_id]).astype(np.uint8)
        lut_ins = np.concatenate([[0], quads.instance_id]).astype(np.uint16)
        p1 = prim + 1
        return RenderOutput(depth, prim, lut_cls.take(p1), lut_ins.take(p1), image)

    def shade(self, gb: GBuffer, quads: QuadSet, R_world_cam: np.ndarray) -> np.ndarray:
        """Texture × Lambert shading × tint per hit; sky gradient elsewhere. float32 DN, (H, W) or (H, W, 3)."""
        S, L = TEXTURE_SIZE, TEXTURE_LEVELS
        p1 = gb.prim_id + 1  # 0 = sky
        mat_q = np.concatenate([[0], quads.material]).astype(np.int32)
        mat = mat_q.take(p1)
        inv_u = self._mat_inv_u.take(mat)
        inv_v = self._mat_inv_v.take(mat)
        iu = (gb.u_m * inv_u).astype(np.int32)
        iu &= S - 1
        iv = (gb.v_m * inv_v).astype(np.int32)
        iv &= S - 1
        # Texels per pixel ≈ depth / (f cos θ) · texels per metre, cos θ = |n·ray| / |ray| -> level = log2 of that.
        cos_inc = np.maximum(-gb.n_dot_ray * self._inv_norm, np.float32(0.2))
        footprint = gb.depth_m * (np.maximum(inv_u, inv_v) * np.float32(1.0 / min(self.render_fx, self.render_fy)))
        footprint /= cos_inc
        with np.errstate(divide="ignore"):
            level = np.log2(np.maximum(footprint, np.float32(1e-6)))
        level = np.clip(level, 0, L - 1).astype(np.int32)
        flat = self._mat_tex.take(mat) * np.int32(L)
        flat += level
        flat *= np.int32(S)
        flat += iv
        flat *= np.int32(S)
        flat += iu
        texel = self._atlas_flat.take(flat, axis=0)  # (H, W, C) uint8
        shade_q = np.concatenate([[1.0], quad_shade(quads.normal)]).astype(np.float32)
        tint_q = np.concatenate([np.ones((1, 3), np.float32), self._mat_tint[quads.material]])
        gain_q = shade_q[:, None] * tint_q
        if self.mono:
            gain_q = (gain_q @ _LUMA)[:, None]
        img = texel.astype(np.float32)
        img *= gain_q.take(p1, axis=0)
        sky = p1 == 0
        if np.any(sky):
            rows, cols = np.nonzero(sky)
            x, y = self.rays.x[rows, cols], self.rays.y[rows, cols]
            r = R_world_cam[2].astype(np.float32)
            elev = (r[0] * x + r[1] * y + r[2]) * self._inv_norm[rows, cols]
            a = np.clip(elev, 0.0, 1.0)[:, None] ** np.float32(0.6)
            color = _SKY_HORIZON_RGB * (1.0 - a) + _SKY_ZENITH_RGB * a
            if self.mono:
                color = (color @ _LUMA)[:, None]
            img[rows, cols] = color
        return img[..., 0] if self.mono else img


class RemapDistortion:
    """Distortion by resampling: a pinhole canvas (same focal lengths) wide enough that every distorted pixel maps
    inside it, and the cv2.remap maps from distorted output pixels to canvas pixels."""

    def __init__(self, camera: CameraModel) -> None:
        coeffs = _coeffs(camera)
        v, u = np.mgrid[0:camera.height, 0:camera.width].astype(float)
        x, y, _ = undistort_normalized((u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy, coeffs)
        margin = 2.0
        u_c, v_c = camera.fx * x, camera.fy * y
        cx_c, cy_c = -float(u_c.min()) + margin, -float(v_c.min()) + margin
        width = int(np.ceil(float(u_c.max()) + cx_c + margin)) + 1
        height = int(np.ceil(float(v_c.max()) + cy_c + margin)) + 1
        self.canvas_rays = pinhole_rays(width, height, camera.fx, camera.fy, cx_c, cy_c)
        self.map_x = (u_c + cx_c).astype(np.float32)
        self.map_y = (v_c + cy_c).astype(np.float32)
        self.canvas_size = (width, height)

    def apply(self, depth: np.ndarray, prim: np.ndarray, image: np.ndarray | None
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        geo = cv2.merge([depth, prim.astype(np.float32)])
        geo = cv2.remap(geo, self.map_x, self.map_y, cv2.INTER_NEAREST, borderMode=cv2.BORDER_REPLICATE)
        depth_o = np.ascontiguousarray(geo[..., 0])
        prim_o = geo[..., 1].astype(np.int32)
        img_o = None
        if image is not None:
            img_o = cv2.remap(image, self.map_x, self.map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        return depth_o, prim_o, img_o
