"""sensor_msgs/Image <-> numpy, with every encoding genie4d meets in EuRoC, TUM and phone data.

Decoding returns canonical arrays (see :mod:`genie4d_core.types`): colour as RGB, row padding removed,
byte order native. Encodings not listed raise :class:`UnsupportedEncodingError`.
"""
from __future__ import annotations

import numpy as np

from genie4d_core.io.errors import SourceError, UnsupportedEncodingError

# encoding -> (dtype, channels, canonical encoding)
_DECODE: dict[str, tuple[str, int, str]] = {
    "mono8": ("u1", 1, "mono8"),
    "8UC1": ("u1", 1, "mono8"),
    "rgb8": ("u1", 3, "rgb8"),
    "bgr8": ("u1", 3, "rgb8"),
    "rgba8": ("u1", 4, "rgb8"),
    "bgra8": ("u1", 4, "rgb8"),
    "8UC3": ("u1", 3, "rgb8"),  # OpenCV's 3-channel default is BGR; treated as bgr8 below
    "mono16": ("u2", 1, "mono16"),
    "16UC1": ("u2", 1, "16UC1"),
    "32FC1": ("f4", 1, "32FC1"),
}

SUPPORTED_ENCODINGS = tuple(_DECODE)


def decode_image(height: int, width: int, encoding: str, is_bigendian: int, step: int, data: np.ndarray | bytes,
                 *, path: object = None, topic: str | None = None, index: int | None = None) -> tuple[np.ndarray, str]:
    """Decode raw image fields -> (array, canonical encoding). Errors name the file, topic and message index."""
    if encoding not in _DECODE:
        raise UnsupportedEncodingError(
            f"unsupported image encoding {encoding!r} (supported: {', '.join(SUPPORTED_ENCODINGS)})",
            path=path, topic=topic, index=index)
    kind, channels, canonical = _DECODE[encoding]
    dtype = np.dtype(kind).newbyteorder(">" if is_bigendian else "<")
    row_bytes = width * channels * dtype.itemsize
    buf = np.frombuffer(data, dtype=np.uint8) if not isinstance(data, np.ndarray) else data.view(np.uint8)
    if height <= 0 or width <= 0:
        raise SourceError(f"empty image {width}x{height}", path=path, topic=topic, index=index)
    if step < row_bytes or buf.size < step * (height - 1) + row_bytes:
        raise SourceError(f"image data too short: {buf.size} bytes for {width}x{height} {encoding} with step {step}",
                          path=path, topic=topic, index=index)
    if step == row_bytes:  # no row padding: a view, no copy (read-only, like the message buffer)
        flat = buf[: height * row_bytes]
    else:
        flat = np.ascontiguousarray(np.lib.stride_tricks.as_strided(buf, shape=(height, row_bytes), strides=(step, 1)))
    img = flat.view(dtype).reshape((height, width, channels) if channels > 1 else (height, width))
    if dtype.byteorder not in ("=", "|") and dtype.byteorder != ("<" if np.little_endian else ">"):
        img = img.astype(dtype.newbyteorder("="))
    if encoding in ("bgr8", "8UC3"):
        img = img[..., ::-1]
    elif encoding == "rgba8":
        img = img[..., :3]
    elif encoding == "bgra8":
        img = img[..., 2::-1]
    return (img if img.flags.c_contiguous else np.ascontiguousarray(img)), canonical


def encode_image(image: np.ndarray, encoding: str) -> tuple[int, int, str, int, np.ndarray]:
    """Canonical array -> (height, width, encoding, step, data as uint8 array), little endian, no padding."""
    expected = {"mono8": ("u1", 2), "rgb8": ("u1", 3), "mono16": ("u2", 2), "16UC1": ("u2", 2), "32FC1": ("f4", 2)}
    if encoding not in expected:
        raise UnsupportedEncodingError(f"cannot encode {encoding!r} (encodable: {', '.join(expected)})")
    kind, ndim = expected[encoding]
    if image.ndim != ndim or (ndim == 3 and image.shape[2] != 3):
        raise SourceError(f"array of shape {image.shape} does not fit encoding {encoding}")
    arr = np.ascontiguousarray(image, dtype=np.dtype(kind).newbyteorder("<"))
    height, width = arr.shape[:2]
    return height, width, encoding, arr.strides[0], arr.view(np.uint8).reshape(-1)
