"""Fuzzing our parsers with hypothesis (about 10 000 cases in all): mutated images, point clouds and bags give a
clear genie4d error (or a counted drop) and nothing else — no crash, no hang, no other exception type."""
from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from genie4d_core.errors import Genie4DError
from genie4d_core.io import open_source, open_writer
from genie4d_core.io.calibration import euroc_cam0
from genie4d_core.io.images import SUPPORTED_ENCODINGS, decode_image
from genie4d_core.types import ImageFrame, ImuNoise, ImuSample

ENCODINGS = st.one_of(st.sampled_from(SUPPORTED_ENCODINGS), st.text(max_size=12))


@settings(max_examples=4000, deadline=None)
@given(height=st.integers(-2, 64), width=st.integers(-2, 64), encoding=ENCODINGS, big=st.integers(0, 1),
       step=st.integers(-4, 300), data=st.binary(max_size=4096))
def test_image_decoding_never_crashes(height, width, encoding, big, step, data) -> None:
    try:
        img, canonical = decode_image(height, width, encoding, big, step, data)
    except Genie4DError:
        return
    assert img.shape[:2] == (height, width) and canonical in ("mono8", "rgb8", "mono16", "16UC1", "32FC1")


@settings(max_examples=3000, deadline=None)
@given(fields=st.lists(st.tuples(st.text(min_size=1, max_size=4), st.integers(0, 40), st.integers(0, 10),
                                 st.integers(0, 3)), max_size=5),
       point_step=st.integers(0, 48), width=st.integers(0, 20), height=st.integers(0, 3), row_pad=st.integers(0, 8),
       data=st.binary(max_size=2048))
def test_point_cloud_decoding_never_crashes(fields, point_step, width, height, row_pad, data) -> None:
    pytest.importorskip("sensor_msgs")
    from sensor_msgs.msg import PointCloud2, PointField

    from genie4d_ros.conversions import cloud_to_structured

    msg = PointCloud2(height=height, width=width, point_step=point_step, row_step=point_step * width + row_pad,
                      data=data, fields=[PointField(name=n, offset=o, datatype=t, count=c) for n, o, t, c in fields])
    try:
        pts = cloud_to_structured(msg)
    except ValueError:
        return  # the documented error for a malformed cloud
    assert len(pts) == width * height


@pytest.fixture(scope="module")
def small_bags(tmp_path_factory) -> dict[str, bytes]:
    root = tmp_path_factory.mktemp("fuzz")
    cam = replace(euroc_cam0(), width=64, height=48)
    rng = np.random.default_rng(0)
    out = {}
    for fmt, name, layout in (("mcap", "a.mcap", None), ("ros1", "b.bag", "tum")):
        with open_writer(fmt, root / name, {"cam0": cam}, ImuNoise(), layout=layout) as w:
            for i in range(30):
                w.write(ImuSample(1000 + i * 5_000_000, rng.normal(size=3), rng.normal(size=3)))
                if i % 10 == 0:
                    w.write(ImageFrame(1000 + i * 5_000_000, rng.integers(0, 256, (48, 64), dtype=np.uint8), "mono8",
                                       "cam0", "cam0"))
        out[name] = (root / name).read_bytes()
    return out


def _read_all(path: Path) -> None:
    try:
        with open_source(path, require_calibration=False) as src:
            for _ in src:
                pass
            src.ground_truth()
    except Genie4DError:
        pass


@settings(max_examples=1500, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(name=st.sampled_from(["a.mcap", "b.bag"]), cuts=st.lists(st.tuples(st.floats(0, 1), st.binary(min_size=1,
       max_size=16)), min_size=1, max_size=4), truncate=st.one_of(st.none(), st.floats(0.05, 1.0)))
def test_mutated_bags_give_clear_errors(small_bags, tmp_path, name, cuts, truncate) -> None:
    data = bytearray(small_bags[name])
    for where, blob in cuts:
        i = int(where * (len(data) - 1))
        data[i: i + len(blob)] = blob
    if truncate is not None:
        data = data[: max(1, int(len(data) * truncate))]
    path = tmp_path / f"m{len(data)}_{name}"
    path.write_bytes(bytes(data))
    _read_all(path)
