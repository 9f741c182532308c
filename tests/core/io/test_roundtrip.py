"""write -> read gives the same samples, for every format; the files open with rosbags and mcap's own readers."""
from __future__ import annotations

import numpy as np
import pytest
from io_samples import make_samples
from rosbags.highlevel import AnyReader

from genie4d_core.io import open_source, open_writer
from genie4d_core.io.base import state_to_pose
from genie4d_core.io.calibration import euroc_cam0
from genie4d_core.types import GroundTruthState, ImageFrame, ImuNoise, ImuSample, PoseSample

CASES = [  # format, output name, layout, streams the format cannot hold
    ("mcap", "rec.mcap", None, set()),
    ("ros1", "euroc.bag", "euroc", {"depth"}),
    ("ros1", "tum.bag", "tum", set()),
    ("asl", "asl", None, {"depth"}),
    ("tum", "tum_folder", None, set()),
]


def write_all(fmt, out, layout, samples, cameras):
    with open_writer(fmt, out, cameras, ImuNoise(), layout=layout, camera_rate_hz=20.0) as w:
        for s in samples:
            w.write(s)
    return w.report


def assert_same(a, b, depth_tol: float = 0.0) -> None:
    assert type(a) is type(b) and a.t_ns == b.t_ns
    if isinstance(a, ImuSample):
        assert np.array_equal(a.gyro_radps, b.gyro_radps) and np.array_equal(a.accel_mps2, b.accel_mps2)
    elif isinstance(a, ImageFrame):
        assert (a.sensor, a.encoding, a.image.shape) == (b.sensor, b.encoding, b.image.shape)
        if a.encoding == "32FC1" and depth_tol:
            assert np.nanmax(np.abs(a.image - b.image)) <= depth_tol
        else:
            assert np.array_equal(a.image, b.image)
    else:
        assert np.allclose(a.p_parent_m, b.p_parent_m, atol=1e-12, equal_nan=True)
        assert np.allclose(a.quat_xyzw, b.quat_xyzw, atol=1e-12, equal_nan=True)


@pytest.mark.parametrize("fmt,name,layout,dropped", CASES, ids=[c[1] for c in CASES])
def test_round_trip(tmp_path, small_camera, fmt, name, layout, dropped) -> None:
    color = fmt == "tum" or layout == "tum"
    if layout == "euroc":  # EuRoC bags carry no CameraInfo: the reader uses the published cam0 calibration
        small_camera = euroc_cam0()
    shape = (small_camera.height, small_camera.width)
    samples = make_samples(color=color, shape=shape)
    report = write_all(fmt, tmp_path / name, layout, samples, {"cam0": small_camera})
    assert {k.split(":")[-1] for k in report.dropped} == dropped
    expected = [s for s in samples if not (isinstance(s, ImageFrame) and s.sensor in dropped)]
    with open_source(tmp_path / name) as src:
        got = list(src)
        assert not src.skips
        cam = src.cameras["cam0"]
        assert (cam.width, cam.height, cam.fx, cam.cy) == (small_camera.width, small_camera.height, small_camera.fx,
                                                           small_camera.cy)
        assert cam.distortion_model == "radtan" and np.allclose(cam.distortion[:4], small_camera.distortion)
        if fmt in ("mcap", "asl") or layout == "euroc":  # formats that carry the camera mount
            assert np.allclose(cam.T_body_cam, small_camera.T_body_cam, atol=1e-9)
        assert len(src.ground_truth()) == sum(isinstance(s, PoseSample) for s in samples)
    assert len(got) == len(expected)
    depth_tol = 1.0 / 5000 if fmt == "tum" else 0.0  # TUM depth PNGs hold 1/5000 m steps
    by_key = lambda s: (s.t_ns, type(s).__name__, getattr(s, "sensor", ""))  # noqa: E731
    for a, b in zip(sorted(expected, key=by_key), sorted(got, key=by_key), strict=True):
        assert_same(a, b, depth_tol)
    assert [s.t_ns for s in got] == sorted(s.t_ns for s in got), "samples must come out in time order"


@pytest.mark.parametrize("name,layout", [("rec.mcap", None), ("euroc.bag", "euroc"), ("tum.bag", "tum")])
def test_bags_open_with_rosbags_anyreader(tmp_path, small_camera, name, layout) -> None:
    write_all("mcap" if layout is None else "ros1", tmp_path / name, layout, make_samples(), {"cam0": small_camera})
    with AnyReader([tmp_path / name]) as reader:
        n = 0
        for conn, _, raw in reader.messages():
            reader.deserialize(raw, conn.msgtype)
            n += 1
        assert n > 60
        if layout == "tum":
            info = next(c for c in reader.connections if c.topic == "/camera/rgb/camera_info")
            msg = reader.deserialize(next(reader.messages([info]))[2], info.msgtype)
            assert msg.header.frame_id.startswith("/") and len(msg.K) == 9 and msg.D[0] == small_camera.distortion[0]


def test_mcap_opens_with_mcap_ros2_decoder(tmp_path, small_camera) -> None:
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    write_all("mcap", tmp_path / "r.mcap", None, make_samples(), {"cam0": small_camera})
    with open(tmp_path / "r.mcap", "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        assert reader.get_header().profile == "ros2"
        topics = {}
        for _, channel, _, msg in reader.iter_decoded_messages():
            topics.setdefault(channel.topic, msg)
    info = topics["/camera/camera_info"]
    assert info.k[0] == small_camera.fx and info.header.frame_id == "cam0"  # d k r p names, no leading '/'
    assert topics["/imu/data_raw"].orientation_covariance[0] == -1.0  # REP-145: no orientation
    assert topics["/tf_static"].transforms[0].header.frame_id == "imu_link"


def test_asl_states_round_trip(tmp_path, small_camera) -> None:
    rng = np.random.default_rng(3)
    states = [GroundTruthState(1_000 + i * 5_000_000, rng.normal(size=3), np.array([1.0, 0, 0, 0]), rng.normal(size=3),
                               rng.normal(size=3) * 1e-3, rng.normal(size=3) * 1e-2) for i in range(20)]
    with open_writer("asl", tmp_path / "asl", {"cam0": small_camera}, ImuNoise()) as w:
        w.write_states(states)
    with open_source(tmp_path / "asl") as src:
        back = src.ground_truth_states()
        poses = src.ground_truth()
    assert len(back) == 20 and len(poses) == 20
    for a, b in zip(states, back, strict=True):
        assert a.t_ns == b.t_ns
        assert np.allclose(a.v_world_mps, b.v_world_mps, rtol=1e-8) and np.allclose(a.accel_bias_mps2,
                                                                                   b.accel_bias_mps2, rtol=1e-8)
    assert np.allclose(poses[3].p_parent_m, state_to_pose(states[3]).p_parent_m, rtol=1e-8)
    assert src.imu_noise == ImuNoise()


def test_writers_refuse_to_overwrite(tmp_path, small_camera) -> None:
    from genie4d_core.errors import ConfigError

    write_all("mcap", tmp_path / "r.mcap", None, make_samples(n_imu=4), {"cam0": small_camera})
    with pytest.raises(ConfigError, match="refusing to overwrite"):
        open_writer("mcap", tmp_path / "r.mcap", {"cam0": small_camera})
    with pytest.raises(ConfigError, match="unknown output format"):
        open_writer("zip", tmp_path / "x", {})


@pytest.mark.parametrize("fmt,name,layout", [("mcap", "rec.mcap", None), ("ros1", "tum.bag", "tum"),
                                             ("asl", "asl", None), ("tum", "tum_folder", None)])
def test_time_span_matches_the_samples(tmp_path, small_camera, fmt, name, layout) -> None:
    """Bags answer from their index, folders with a pass: both give the first and last stamp."""
    samples = make_samples(color=fmt == "tum" or layout == "tum", shape=(small_camera.height, small_camera.width))
    write_all(fmt, tmp_path / name, layout, samples, {"cam0": small_camera})
    with open_source(tmp_path / name) as src:
        stamps = [s.t_ns for s in src]
        assert src.time_span_ns() == (min(stamps), max(stamps))
