"""Resampling of per-pixel maps that must not be blended (depth, masks, instance ids) to another resolution.

The pixel convention is the one of :func:`genie4d_core.slam.dense_ba.scaled_K`: pixel centres at integers, a
resampled image covering the same field of view, so destination pixel ``u`` of a ``1/s`` image has its centre at
source ``s·u + (s − 1)/2``. OpenCV's ``INTER_NEAREST`` takes source pixel ``floor(s·u)`` instead — the top-left of the
block, (s − 1)/2 px off that centre (1.5 px at 1/4, 3.5 px at 1/8): a depth map sampled that way is compared with a
render at a point it does not show, which biases slanted surfaces (a floor looks nearer) and misplaces every depth
edge. ``INTER_NEAREST_EXACT`` takes the source pixel holding the centre (at even factors the centre lies on a pixel
boundary: the pixel right/below it, 0.5 px off)."""
from __future__ import annotations

import cv2
import numpy as np


def resize_nearest(image: np.ndarray, size_wh: tuple[int, int]) -> np.ndarray:
    """``image`` (H, W[, C]) resampled to ``size_wh`` = (width, height) by the source pixel under each destination
    pixel's centre (no blending: depth stays a measured value, ids stay ids). Same dtype as ``image``; bool is
    kept bool."""
    a = np.asarray(image)
    w, h = int(size_wh[0]), int(size_wh[1])
    if w < 1 or h < 1:
        raise ValueError(f"resize_nearest: size must be positive, got {size_wh}")
    if a.dtype == bool:
        return cv2.resize(a.astype(np.uint8), (w, h), interpolation=cv2.INTER_NEAREST_EXACT) > 0
    return cv2.resize(a, (w, h), interpolation=cv2.INTER_NEAREST_EXACT)
