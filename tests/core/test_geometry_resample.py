"""resize_nearest: the sample under each destination pixel's centre, in scaled_K's pixel convention."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from genie4d_core.geometry.resample import resize_nearest
from genie4d_core.types import CameraModel


@pytest.mark.parametrize("factor", [2, 4, 8])
def test_picks_the_source_pixel_under_the_destination_centre(factor) -> None:
    W, H = 64, 48
    col = np.tile(np.arange(W, dtype=np.float32), (H, 1))
    row = np.tile(np.arange(H, dtype=np.float32)[:, None], (1, W))
    w, h = W // factor, H // factor
    centre_u = factor * np.arange(w) + (factor - 1) / 2  # source x of destination pixel centres
    centre_v = factor * np.arange(h) + (factor - 1) / 2
    assert np.all(np.abs(resize_nearest(col, (w, h))[0] - centre_u) <= 0.5)
    assert np.all(np.abs(resize_nearest(row, (w, h))[:, 0] - centre_v) <= 0.5)
    # OpenCV's INTER_NEAREST takes the block's top-left pixel, (factor - 1) / 2 px off (what this function replaces).
    old = cv2.resize(col, (w, h), interpolation=cv2.INTER_NEAREST)[0]
    assert np.allclose(centre_u - old, (factor - 1) / 2)


def test_depth_of_a_slanted_floor_matches_scaled_K_rays() -> None:
    """A floor 1.5 m below the camera, seen at 752x480: the depth resampled to 1/4 equals the floor's depth along
    scaled_K's ray through each pixel centre (to the 0.5 px an even factor leaves); the top-left sample does not."""
    cam = CameraModel("cam0", 752, 480, 458.0, 457.0, 367.0, 248.0)
    v = np.mgrid[0:cam.height, 0:cam.width][0].astype(np.float64)
    ray_y = (v - cam.cy) / cam.fy
    depth = np.where(ray_y > 0.05, 1.5 / np.maximum(ray_y, 1e-9), 0.0).astype(np.float32)  # y down = floor
    w, h = cam.width // 4, cam.height // 4
    K = cam.scaled_K(w, h)
    vv = np.arange(h, dtype=np.float64)[:, None].repeat(w, 1)
    ry = (vv - K[1, 2]) / K[1, 1]
    ok = ry > 0.1
    truth = 1.5 / ry[ok]
    rel_new = np.abs(resize_nearest(depth, (w, h))[ok] - truth) / truth
    rel_old = np.abs(cv2.resize(depth, (w, h), interpolation=cv2.INTER_NEAREST)[ok] - truth) / truth
    # 0.5 source px on a floor at ray slope r: relative depth change 0.5 / (fy r); the top-left sample is 1.5 px off.
    assert np.all(rel_new <= 0.5 / (cam.fy * ry[ok]) * 1.05 + 1e-6)
    assert rel_old.mean() > 2.5 * rel_new.mean()


def test_any_dtype_matches_opencv_exact_nearest_and_bad_input_is_refused() -> None:
    mask = np.zeros((8, 8), bool)
    mask[4:, 4:] = True
    out = resize_nearest(mask, (4, 4))
    assert out.dtype == bool and out[3, 3] and not out[0, 0]
    ids = np.arange(64, dtype=np.int64).reshape(8, 8)  # a dtype OpenCV's resize does not take
    out = resize_nearest(ids, (3, 5))
    assert out.dtype == np.int64 and set(np.unique(out)) <= set(range(64))
    depth = np.random.default_rng(0).random((48, 64)).astype(np.float32)
    for size in ((16, 12), (32, 24), (128, 96)):  # integer factors: the pixels OpenCV's exact nearest takes
        exact = cv2.resize(depth, size, interpolation=cv2.INTER_NEAREST_EXACT)
        assert np.array_equal(resize_nearest(depth, size), exact), size
    col = np.tile(np.arange(64, dtype=np.float32), (4, 1))
    for w in (13, 47, 100):  # any factor: within half a pixel of the centre (OpenCV may pick the other one at a tie)
        centre = (np.arange(w) + 0.5) * 64 / w - 0.5
        assert np.all(np.abs(resize_nearest(col, (w, 4))[0] - centre) <= 0.5 + 1e-9), w
    rgb = np.zeros((8, 8, 3), np.uint8)
    assert resize_nearest(rgb, (4, 4)).shape == (4, 4, 3)
    with pytest.raises(ValueError, match="size must be positive"):
        resize_nearest(ids, (0, 4))
    with pytest.raises(ValueError, match="at least 2-D"):
        resize_nearest(np.zeros(5), (2, 2))
