"""Ray caster against analytic depth, and ground-truth tracks against the rendered frames."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from genie4d_core.synth import build_scene, generate
from genie4d_core.synth.camera import camera_rays, distort_normalized, project_points, undistort_normalized
from genie4d_core.synth.render import Renderer
from genie4d_core.synth.scene import QuadSet
from genie4d_core.types import CameraModel

EUROC_RADTAN = (-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05)


def _camera(distorted: bool) -> CameraModel:
    return CameraModel("cam0", 188, 120, 114.66, 114.32, 91.68, 61.97,
                       "radtan" if distorted else "none", EUROC_RADTAN if distorted else ())


def _one_plane_scene(n_cam: np.ndarray, point_cam: np.ndarray):
    """A single large rectangle (world = camera frame here) through ``point_cam`` with normal ``n_cam``."""
    n = n_cam / np.linalg.norm(n_cam)
    a = np.cross(n, [0.0, 1.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(n, a)  # a × b = n
    e1, e2 = 40.0 * a, 40.0 * b
    quad = QuadSet(np.array([point_cam - 0.5 * e1 - 0.5 * e2]), np.array([e1]), np.array([e2]),
                   np.zeros(1, np.int32), np.array([4], np.int32), np.zeros(1, np.int32))
    np.testing.assert_allclose(quad.normal[0], n)
    base = build_scene(0, 1.0, n_cyclists=0, n_walkers=0)
    return dataclasses.replace(base, static=quad, objects=(), part_faces=())


@pytest.mark.parametrize("distorted", [False, True])
@pytest.mark.parametrize("normal", [(0.0, 0.0, -1.0), (0.25, -0.3, -1.0), (-0.4, 0.1, -0.8)])
def test_rendered_depth_of_a_plane_matches_the_analytic_depth(distorted: bool, normal: tuple) -> None:
    cam = _camera(distorted)
    point = np.array([0.3, -0.2, 4.0])
    n = np.asarray(normal) / np.linalg.norm(normal)
    scene = _one_plane_scene(np.asarray(normal), point)
    out = Renderer(scene, cam, mono=False).render(0.0, np.eye(4))
    v, u = np.mgrid[0:cam.height, 0:cam.width].astype(float)
    x, y, _ = undistort_normalized((u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, cam.distortion)
    depth = (n @ point) / (n[0] * x + n[1] * y + n[2])  # z of the ray (x, y, 1) on the plane
    np.testing.assert_allclose(out.depth_m, depth, rtol=2e-5)
    assert np.all(out.labels == 4) and np.all(out.instances == 0) and np.all(out.prim_id == 0)
    assert out.image is not None and out.image.shape == (cam.height, cam.width, 3)


def test_behind_the_camera_and_sky_give_zero_depth_and_label() -> None:
    cam = _camera(False)
    scene = _one_plane_scene(np.array([0.0, 0.0, 1.0]), np.array([0.0, 0.0, -4.0]))  # plane behind, facing away
    out = Renderer(scene, cam, mono=True).render(0.0, np.eye(4))
    assert np.all(out.depth_m == 0.0) and np.all(out.labels == 0) and np.all(out.prim_id == -1)
    assert out.image is not None and out.image.shape == (cam.height, cam.width)


def test_radtan_round_trip_and_ray_table() -> None:
    rng = np.random.default_rng(0)
    x, y = rng.uniform(-1.0, 1.0, (2, 1000))
    xd, yd = distort_normalized(x, y, EUROC_RADTAN)
    xu, yu, res = undistort_normalized(xd, yd, EUROC_RADTAN)
    np.testing.assert_allclose(xu, x, atol=1e-10)
    np.testing.assert_allclose(yu, y, atol=1e-10)
    assert res.max() < 1e-12
    cam = _camera(True)
    rays = camera_rays(cam)
    p = np.stack([rays.x.ravel(), rays.y.ravel(), np.ones(rays.x.size)], axis=1) * 3.0
    uv, _ = project_points(cam, p)
    v, u = np.mgrid[0:cam.height, 0:cam.width]
    np.testing.assert_allclose(uv[:, 0], u.ravel(), atol=1e-3)
    np.testing.assert_allclose(uv[:, 1], v.ravel(), atol=1e-3)


@pytest.mark.parametrize(("preset", "overrides"), [
    ("euroc", {}),
    ("euroc", {"distortion_method": "remap"}),
    ("tum-dynamic", {}),
])
def test_visible_track_points_land_on_their_own_surface(preset: str, overrides: dict) -> None:
    seq = generate(preset, 5, 0.4, resolution_scale=0.5, traj_still_s=0.0, n_static_track_points=300,
                   n_track_points_per_object=40, **overrides)
    tracks = seq.tracks()
    frames = [s for s in seq.iter_samples(sensors=["depth", "instances", "labels"])]
    depth = [f.image for f in frames if f.sensor == "depth"]
    inst = [f.image for f in frames if f.sensor == "instances"]
    labels = [f.image for f in frames if f.sensor == "labels"]
    assert len(depth) == len(tracks.t_ns)
    dynamic = tracks.instance_id > 0
    assert tracks.visible[:, ~dynamic].mean() > 0.1
    assert tracks.visible[:, dynamic].any(), "no dynamic point is ever visible"
    n_checked = 0
    for k in range(len(depth)):
        vis = np.flatnonzero(tracks.visible[k])
        uv = tracks.uv_px[k, vis]
        c, r = np.floor(uv[:, 0] + 0.5).astype(int), np.floor(uv[:, 1] + 0.5).astype(int)
        z = tracks.depth_m[k, vis]
        assert np.all(np.abs(depth[k][r, c] - z) <= np.maximum(0.05, 0.03 * z))
        np.testing.assert_array_equal(inst[k][r, c], tracks.instance_id[vis])
        np.testing.assert_array_equal(labels[k][r, c], tracks.label[vis])
        n_checked += len(vis)
    assert n_checked > 100
    # Independent check of the projection: camera pose x point -> same pixel as the stored uv.
    k = len(depth) // 2
    T_wc = seq.T_world_cam(int(tracks.t_ns[k]))[0]
    p_cam = (tracks.p_world_m[k].astype(float) - T_wc[:3, 3]) @ T_wc[:3, :3]
    uv, _ = project_points(seq.camera, p_cam)
    ok = tracks.visible[k]
    np.testing.assert_allclose(uv[ok], tracks.uv_px[k][ok], atol=1e-2)


def test_static_track_points_stay_put_and_dynamic_ones_move() -> None:
    seq = generate("tum-dynamic", 2, 1.0, resolution_scale=0.25, n_static_track_points=50,
                   n_track_points_per_object=10)
    tr = seq.tracks()
    static = tr.instance_id == 0
    np.testing.assert_array_equal(tr.p_world_m[0, static], tr.p_world_m[-1, static])
    moved = np.linalg.norm(tr.p_world_m[-1, ~static] - tr.p_world_m[0, ~static], axis=-1)
    assert moved.max() > 0.2
