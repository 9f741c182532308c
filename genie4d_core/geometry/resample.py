"""Resampling of per-pixel maps that must not be blended (depth, masks, instance ids) to another resolution.

The pixel convention is the one of :meth:`genie4d_core.types.CameraModel.scaled_K`: pixel centres at integers, a
resampled image covering the same field of view, so destination pixel ``u`` of a ``1/s`` image has its centre at
source ``s·u + (s − 1)/2``. OpenCV's ``INTER_NEAREST`` takes source pixel ``floor(s·u)`` instead — the top-left of the
block, (s − 1)/2 px off that centre (1.5 px at 1/4, 3.5 px at 1/8): a depth map sampled that way is compared with a
render at a point it does not show, which biases slanted surfaces (a floor looks nearer) and misplaces every depth
edge. :func:`resize_nearest` takes the source pixel holding the centre, as ``INTER_NEAREST_EXACT`` does (at even
factors the centre lies on a pixel boundary: the pixel right/below it, 0.5 px off), for any dtype."""
from __future__ import annotations

import numpy as np


def resize_nearest(image: np.ndarray, size_wh: tuple[int, int]) -> np.ndarray:
    """``image`` (H, W, ...) resampled to ``size_wh`` = (width, height) by the source pixel under each destination
    pixel's centre, ``floor((u + 0.5) · W / w)`` (no blending: depth stays a measured value, ids stay ids; the same
    pixels as OpenCV's ``INTER_NEAREST_EXACT`` at integer factors, at other factors up to the pick at a tie). Any
    dtype and channel count; same dtype as ``image``."""
    a = np.asarray(image)
    w, h = int(size_wh[0]), int(size_wh[1])
    if w < 1 or h < 1 or a.ndim < 2 or a.shape[0] < 1 or a.shape[1] < 1:
        raise ValueError(f"resize_nearest: size must be positive and the image at least 2-D, got size {size_wh} "
                         f"for an image of shape {a.shape}")
    rows = np.minimum(((np.arange(h) + 0.5) * (a.shape[0] / h)).astype(np.int64), a.shape[0] - 1)
    cols = np.minimum(((np.arange(w) + 0.5) * (a.shape[1] / w)).astype(np.int64), a.shape[1] - 1)
    return np.ascontiguousarray(a[rows[:, None], cols[None, :]])
