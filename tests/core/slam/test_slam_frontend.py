"""KLT front-end on synthetic images with a known warp: sub-pixel tracks, forward–backward rejection, bucketing,
radtan undistortion, keyframe decisions."""
from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np
import pytest

from genie4d_core.slam.frontend import (
    FeatureTracker,
    FrontendConfig,
    KeyframeSelector,
    project_normalised,
    undistort_points,
)
from genie4d_core.slam.simulation import euroc_like_camera

W, H = 752, 480


def _texture(seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = rng.uniform(0, 255, size=(H // 8, W // 8)).astype(np.float32)
    img = cv2.resize(img, (W, H), interpolation=cv2.INTER_CUBIC)
    img += rng.normal(scale=20, size=(H, W)).astype(np.float32)
    img = cv2.GaussianBlur(img, (0, 0), 1.5)
    return np.clip(img, 0, 255).astype(np.uint8)


def _homography(angle_deg: float = 1.5, shift=(6.0, -4.0)) -> np.ndarray:
    c = np.array([W / 2, H / 2])
    a = np.radians(angle_deg)
    R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    Hm = np.eye(3)
    Hm[:2, :2] = R
    Hm[:2, 2] = c - R @ c + np.array(shift)
    return Hm


def _apply(Hm: np.ndarray, px: np.ndarray) -> np.ndarray:
    p = np.concatenate([px, np.ones((len(px), 1))], axis=1) @ Hm.T
    return p[:, :2] / p[:, 2:3]


@pytest.fixture
def pinhole():
    return replace(euroc_like_camera(), distortion_model="none", distortion=())


def test_tracks_are_subpixel_under_known_warp(pinhole):
    img0 = _texture()
    Hm = _homography()
    img1 = cv2.warpPerspective(img0, Hm, (W, H), flags=cv2.INTER_CUBIC)
    tr = FeatureTracker(pinhole, FrontendConfig(max_features=150, use_ransac=False))
    f0 = tr.track(0, img0)
    f1 = tr.track(50_000_000, img1)
    _, i0, i1 = np.intersect1d(f0.ids, f1.ids, return_indices=True)
    assert len(i0) > 100
    expected = _apply(Hm, f0.px[i0])
    err = np.linalg.norm(f1.px[i1] - expected, axis=1)
    inside = (expected[:, 0] > 30) & (expected[:, 0] < W - 30) & (expected[:, 1] > 30) & (expected[:, 1] < H - 30)
    assert np.median(err[inside]) < 0.2
    assert np.percentile(err[inside], 95) < 0.5


def test_forward_backward_check_rejects_corrupted_tracks(pinhole):
    img0 = _texture(1)
    Hm = _homography(0.5, (3.0, 2.0))
    img1 = cv2.warpPerspective(img0, Hm, (W, H), flags=cv2.INTER_CUBIC)
    tr = FeatureTracker(pinhole, FrontendConfig(max_features=150, use_ransac=False))
    f0 = tr.track(0, img0)
    # Corrupt the neighbourhood of a third of the features in the second image with fresh noise.
    rng = np.random.default_rng(5)
    bad = rng.choice(len(f0.ids), size=len(f0.ids) // 3, replace=False)
    img1 = img1.copy()
    for x, y in _apply(Hm, f0.px[bad]).astype(int):
        x0, y0 = max(x - 14, 0), max(y - 14, 0)
        patch = img1[y0:y + 15, x0:x + 15]
        img1[y0:y + 15, x0:x + 15] = rng.uniform(0, 255, size=patch.shape).astype(np.uint8)
    f1 = tr.track(50_000_000, img1)
    survived_bad = np.isin(f0.ids[bad], f1.ids).mean()
    good = np.setdiff1d(np.arange(len(f0.ids)), bad)
    survived_good = np.isin(f0.ids[good], f1.ids).mean()
    assert tr.stats["fb_rejected"] > 0
    assert survived_bad < 0.35
    assert survived_good > 0.85
    # Whatever survived is still accurate.
    _, i0, i1 = np.intersect1d(f0.ids, f1.ids, return_indices=True)
    err = np.linalg.norm(f1.px[i1] - _apply(Hm, f0.px[i0]), axis=1)
    assert np.median(err) < 0.2


def test_ransac_rejects_outliers_on_a_rigid_scene():
    cam = euroc_like_camera()
    tr = FeatureTracker(cam, FrontendConfig(max_features=120))
    img0 = _texture(2)
    tr.track(0, img0)
    # A pure image shift is consistent with a rotation; a patch moved differently is an outlier for E.
    img1 = np.roll(img0, 3, axis=1).copy()
    img1[100:220, 200:320] = np.roll(img0, -9, axis=0)[100:220, 200:320]
    tr.track(50_000_000, img1)
    assert tr.stats["ransac_rejected"] + tr.stats["fb_rejected"] > 0


def test_bucketing_spreads_features(pinhole):
    img = _texture(3)
    cfg = FrontendConfig(max_features=120, grid_cols=6, grid_rows=4)
    f = FeatureTracker(pinhole, cfg).track(0, img)
    assert 100 <= len(f.ids) <= 120
    ci = np.clip((f.px[:, 0] / (W / cfg.grid_cols)).astype(int), 0, cfg.grid_cols - 1)
    ri = np.clip((f.px[:, 1] / (H / cfg.grid_rows)).astype(int), 0, cfg.grid_rows - 1)
    counts = np.bincount(ri * cfg.grid_cols + ci, minlength=cfg.grid_cols * cfg.grid_rows)
    assert (counts > 0).all()
    assert counts.max() <= int(np.ceil(120 / 24)) + 1  # +1: corners on a cell border
    # A strongly textured corner does not capture all features.
    img2 = img.copy()
    img2[:, 200:] = cv2.GaussianBlur(img2[:, 200:], (0, 0), 4) // 4 + 100
    f2 = FeatureTracker(pinhole, cfg).track(0, img2)
    assert (f2.px[:, 0] > 200).mean() > 0.3


def test_undistortion_roundtrip():
    cam = euroc_like_camera(distorted=True)
    rng = np.random.default_rng(0)
    norm = rng.uniform([-0.6, -0.45], [0.6, 0.45], size=(200, 2))
    px = project_normalised(cam, norm)
    back = undistort_points(cam, px)
    assert np.abs(back - norm).max() < 1e-5


def test_keyframe_selector_parallax_and_rotation_compensation():
    cfg = FrontendConfig(keyframe_min_parallax_px=10.0, keyframe_max_interval_s=10.0)
    ks = KeyframeSelector(cfg, 450.0)
    rng = np.random.default_rng(0)
    ids = np.arange(50)
    norm = rng.uniform(-0.4, 0.4, size=(50, 2))
    assert ks.decide(0, ids, norm)[0]
    # Pure rotation of 2 deg about the camera y axis moves features ~16 px, compensated by the gyro rotation.
    a = np.radians(2.0)
    R_prev_cur = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    b = np.concatenate([norm, np.ones((50, 1))], axis=1) @ R_prev_cur
    rotated = b[:, :2] / b[:, 2:3]
    ks.add_rotation(R_prev_cur)
    is_kf, par = ks.decide(1, ids, rotated)
    assert not is_kf and par < 1.0
    # Translation-like parallax triggers a keyframe.
    is_kf, par = ks.decide(2, ids, rotated + 0.03)
    assert is_kf and par > 10
    # Track loss triggers a keyframe.
    assert ks.decide(3, ids[:20], rotated[:20] + 0.03)[0]
