from __future__ import annotations

import numpy as np
import pytest

from genie4d_core.io.errors import SourceError, UnsupportedEncodingError
from genie4d_core.io.images import decode_image, encode_image


def padded(rows: np.ndarray, pad: int) -> tuple[bytes, int]:
    raw = rows.reshape(rows.shape[0], -1).view(np.uint8)
    step = raw.shape[1] + pad
    out = np.zeros((rows.shape[0], step), np.uint8)
    out[:, : raw.shape[1]] = raw
    return out.tobytes(), step


@pytest.mark.parametrize("pad", [0, 3])
def test_mono8_rgb8_bgr8_with_row_padding(pad: int) -> None:
    rng = np.random.default_rng(1)
    mono = rng.integers(0, 256, (5, 7), dtype=np.uint8)
    data, step = padded(mono, pad)
    img, enc = decode_image(5, 7, "mono8", 0, step, data)
    assert enc == "mono8" and np.array_equal(img, mono)
    rgb = rng.integers(0, 256, (5, 7, 3), dtype=np.uint8)
    data, step = padded(rgb, pad)
    img, enc = decode_image(5, 7, "rgb8", 0, step, data)
    assert enc == "rgb8" and np.array_equal(img, rgb)
    data, step = padded(np.ascontiguousarray(rgb[..., ::-1]), pad)
    img, enc = decode_image(5, 7, "bgr8", 0, step, data)
    assert enc == "rgb8" and np.array_equal(img, rgb), "bgr8 must come back in RGB order"


def test_depth_encodings_and_big_endian() -> None:
    depth_mm = np.arange(12, dtype=np.uint16).reshape(3, 4) * 1000
    img, enc = decode_image(3, 4, "16UC1", 0, 8, depth_mm.tobytes())
    assert enc == "16UC1" and np.array_equal(img, depth_mm)
    img, _ = decode_image(3, 4, "16UC1", 1, 8, depth_mm.astype(">u2").tobytes())
    assert np.array_equal(img, depth_mm) and img.dtype == np.uint16
    depth_m = np.linspace(0.5, 9.5, 12, dtype=np.float32).reshape(3, 4)
    data, step = padded(depth_m, 4)
    img, enc = decode_image(3, 4, "32FC1", 0, step, data)
    assert enc == "32FC1" and np.array_equal(img, depth_m)


def test_unknown_encoding_names_topic_and_index() -> None:
    with pytest.raises(UnsupportedEncodingError, match=r"'yuv422'.*topic /cam0/image_raw, message #7"):
        decode_image(2, 2, "yuv422", 0, 4, b"\0" * 8, topic="/cam0/image_raw", index=7)


def test_short_data_is_an_error() -> None:
    with pytest.raises(SourceError, match="too short"):
        decode_image(4, 4, "mono8", 0, 4, b"\0" * 10)


@pytest.mark.parametrize("encoding,array", [
    ("mono8", np.zeros((3, 4), np.uint8)), ("rgb8", np.ones((3, 4, 3), np.uint8)),
    ("16UC1", np.full((3, 4), 7, np.uint16)), ("32FC1", np.full((3, 4), 1.5, np.float32)),
])
def test_encode_decode_round_trip(encoding: str, array: np.ndarray) -> None:
    h, w, enc, step, data = encode_image(array, encoding)
    img, canonical = decode_image(h, w, enc, 0, step, data)
    assert canonical == encoding and np.array_equal(img, array)


def test_encode_refuses_wrong_shape() -> None:
    with pytest.raises(SourceError):
        encode_image(np.zeros((3, 4), np.uint8), "rgb8")
