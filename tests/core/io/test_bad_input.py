"""Bad input: a clear genie4d error naming the file (and topic, message index), or a counted, logged drop."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from io_samples import T0_NS, make_samples

from genie4d_core.io import CalibrationError, SourceError, open_source, open_writer
from genie4d_core.io.calibration import write_euroc_sensor_yaml
from genie4d_core.io.writers import McapWriter
from genie4d_core.types import ImageFrame, ImuNoise, ImuSample


def write_mcap(path, samples, cameras, chunk_size: int = 1 << 20):
    with McapWriter(path, cameras, ImuNoise(), chunk_size=chunk_size) as w:
        for s in samples:
            w.write(s)


def test_missing_path_and_unknown_type(tmp_path) -> None:
    with pytest.raises(SourceError, match="no such file"):
        open_source(tmp_path / "nope.mcap")
    (tmp_path / "x.txt").write_text("hello")
    with pytest.raises(SourceError, match=r"unknown file type '\.txt'"):
        open_source(tmp_path / "x.txt")
    (tmp_path / "empty").mkdir()
    with pytest.raises(SourceError, match="not a recognised recording"):
        open_source(tmp_path / "empty")


@pytest.mark.parametrize("name", ["garbage.bag", "garbage.mcap"])
def test_garbage_file_is_a_clear_error(tmp_path, name) -> None:
    (tmp_path / name).write_bytes(np.random.default_rng(0).bytes(5000))
    with pytest.raises(SourceError, match=rf"cannot open bag.*{name}"):
        open_source(tmp_path / name)


def test_truncated_mcap_is_recovered_up_to_the_cut(tmp_path, small_camera, caplog) -> None:
    samples = make_samples(n_imu=400)
    write_mcap(tmp_path / "full.mcap", samples, {"cam0": small_camera}, chunk_size=16 << 10)
    data = (tmp_path / "full.mcap").read_bytes()
    (tmp_path / "cut.mcap").write_bytes(data[: int(len(data) * 0.6)])
    with open_source(tmp_path / "cut.mcap") as src:
        got = list(src)
        assert src.kind.endswith("-recovered")
    full = list(open_source(tmp_path / "full.mcap"))
    assert 0 < len(got) < len(full)
    assert [s.t_ns for s in got] == [s.t_ns for s in full[: len(got)]], "recovered part must equal the original start"
    assert "recovered" in caplog.text
    with pytest.raises(SourceError, match="cannot open bag"):
        open_source(tmp_path / "cut.mcap", recover=False)


def test_truncated_ros1_bag_says_reindex(tmp_path, small_camera) -> None:
    with open_writer("ros1", tmp_path / "a.bag", {"cam0": small_camera}, layout="tum") as w:
        for s in make_samples(n_imu=100, color=True):
            w.write(s)
    data = (tmp_path / "a.bag").read_bytes()
    (tmp_path / "cut.bag").write_bytes(data[: len(data) // 2])
    with pytest.raises(SourceError, match=r"cut\.bag.*rosbag reindex"):
        open_source(tmp_path / "cut.bag")


def test_corrupt_chunk_names_file_topic_and_index(tmp_path, small_camera) -> None:
    write_mcap(tmp_path / "a.mcap", make_samples(n_imu=400), {"cam0": small_camera}, chunk_size=16 << 10)
    data = bytearray((tmp_path / "a.mcap").read_bytes())
    mid = len(data) // 2
    data[mid: mid + 64] = bytes(64)
    (tmp_path / "bad.mcap").write_bytes(bytes(data))
    src = open_source(tmp_path / "bad.mcap")
    got = []
    with pytest.raises(SourceError, match=r"corrupt or truncated.*bad\.mcap, topic /\S+, message #\d+"):
        for s in src:
            got.append(s)
    assert got, "what precedes the damage is delivered first"


def _with_bad_image(tmp_path, small_camera, encoding="yuv422", size=None):
    """An MCAP whose third camera image has an unknown encoding (or the wrong size)."""
    samples = make_samples(n_imu=60, depth=False)
    path = tmp_path / "bad_image.mcap"
    with McapWriter(path, {"cam0": small_camera}, ImuNoise()) as w:
        n_img = 0
        for s in samples:
            if isinstance(s, ImageFrame):
                n_img += 1
                if n_img == 3:
                    msg = w.factory.image(s, "cam0", "/camera/image_raw")
                    if size is None:
                        msg.encoding = encoding
                    else:
                        msg = w.factory.image(replace(s, image=np.zeros(size, np.uint8)), "cam0", "/camera/image_raw")
                    w._emit("/camera/image_raw", "sensor_msgs/msg/Image", s.t_ns, msg)
                    continue
            w.write(s)
    return path, sum(isinstance(s, ImageFrame) for s in samples)


def test_unknown_encoding_mid_stream_is_dropped_and_counted(tmp_path, small_camera, caplog) -> None:
    path, n_images = _with_bad_image(tmp_path, small_camera)
    with open_source(path) as src:
        images = [s for s in src if isinstance(s, ImageFrame)]
    assert len(images) == n_images - 1
    assert src.skips["unknown_encoding"] == 1
    assert "yuv422" in caplog.text
    with pytest.raises(SourceError, match=r"yuv422.*topic /camera/image_raw, message #\d+"):
        list(open_source(path, strict=True))


def test_wrong_size_image_is_dropped(tmp_path, small_camera) -> None:
    path, n_images = _with_bad_image(tmp_path, small_camera, size=(10, 10))
    with open_source(path) as src:
        images = [s for s in src if isinstance(s, ImageFrame)]
    assert len(images) == n_images - 1 and src.skips["wrong_size"] == 1


def test_nan_imu_and_bad_stamps_are_dropped_and_counted(tmp_path, small_camera) -> None:
    samples = [s for s in make_samples(n_imu=50) if isinstance(s, ImuSample)]
    bad = list(samples)
    bad[10] = ImuSample(bad[10].t_ns, np.array([np.nan, 0, 0]), bad[10].accel_mps2, "imu0")
    bad[20] = ImuSample(bad[20].t_ns, bad[20].gyro_radps, np.array([np.inf, 0, 0]), "imu0")
    bad.insert(31, ImuSample(bad[30].t_ns, bad[30].gyro_radps, bad[30].accel_mps2, "imu0"))  # duplicate
    with McapWriter(tmp_path / "imu.mcap", {"cam0": small_camera}, ImuNoise()) as w:
        for i, s in enumerate(bad):
            w.write(s)
            if i == 40:  # received in order (bag time), but its header stamp jumps back
                late = ImuSample(bad[38].t_ns - 1, s.gyro_radps, s.accel_mps2, "imu0")
                w._emit(w.imu_topic, "sensor_msgs/msg/Imu", s.t_ns + 1, w.factory.imu(late, "imu0", w.imu_topic))
    with open_source(tmp_path / "imu.mcap") as src:
        got = list(src)
    assert dict(src.skips) == {"non_finite": 2, "duplicate_stamp": 1, "stamp_backwards": 1}
    assert len(got) == len(samples) - 2
    assert all(np.isfinite(s.gyro_radps).all() and np.isfinite(s.accel_mps2).all() for s in got)
    stamps = [s.t_ns for s in got]
    assert stamps == sorted(set(stamps))
    with pytest.raises(SourceError, match="non finite"):
        list(open_source(tmp_path / "imu.mcap", strict=True))


def test_missing_calibration_is_refused_unless_given(tmp_path, small_camera) -> None:
    samples = make_samples(n_imu=20, depth=False)
    write_mcap(tmp_path / "nocal.mcap", samples, {})  # no CameraInfo at all
    with pytest.raises(CalibrationError, match=r"no CameraInfo for camera 'cam0'.*calibration="):
        open_source(tmp_path / "nocal.mcap")
    yaml_path = tmp_path / "cam0.yaml"
    write_euroc_sensor_yaml(yaml_path, small_camera, rate_hz=20)
    with open_source(tmp_path / "nocal.mcap", calibration=yaml_path) as src:
        assert src.cameras["cam0"].fx == small_camera.fx
        assert len(list(src)) == len(samples)
    with open_source(tmp_path / "nocal.mcap", require_calibration=False) as src:
        assert "cam0" not in src.cameras and len(list(src)) == len(samples)


def test_topic_overrides_and_unknown_topic(tmp_path, small_camera) -> None:
    write_mcap(tmp_path / "a.mcap", make_samples(n_imu=20), {"cam0": small_camera})
    with open_source(tmp_path / "a.mcap", imu_topic="/imu/data_raw") as src:
        assert any(s.role == "imu" and s.topic == "/imu/data_raw" for s in src.streams)
    with pytest.raises(SourceError, match="no IMU topic '/imu0'"):
        open_source(tmp_path / "a.mcap", imu_topic="/imu0")
    with pytest.raises(SourceError, match="no image topic"):
        open_source(tmp_path / "a.mcap", camera_topics=("/nope",))
    with pytest.raises(TypeError, match="unknown option"):
        open_source(tmp_path / "a.mcap", imu_topc="/x")


def test_start_stop_window(tmp_path, small_camera) -> None:
    write_mcap(tmp_path / "a.mcap", make_samples(n_imu=40), {"cam0": small_camera})
    start, stop = T0_NS + 50_000_000, T0_NS + 100_000_000
    with open_source(tmp_path / "a.mcap", start_ns=start, stop_ns=stop) as src:
        got = list(src)
    assert got and all(start <= s.t_ns < stop + 1 for s in got)


def test_bad_ground_truth_rows(tmp_path) -> None:
    from genie4d_core.io.groundtruth import read_euroc_state_csv, read_tum_trajectory

    (tmp_path / "gt.csv").write_text("#t\n1,2,3\n")
    with pytest.raises(SourceError, match=r"line 2: expected 17.*gt\.csv"):
        read_euroc_state_csv(tmp_path / "gt.csv")
    (tmp_path / "gt.txt").write_text("# x\n1.0 0 0 0 0 0 0 1\n0.5 0 0 0 0 0 0 1\n")
    with pytest.raises(SourceError, match="line 3: timestamps not increasing"):
        read_tum_trajectory(tmp_path / "gt.txt")
    (tmp_path / "gt2.txt").write_text("1.0 a 0 0 0 0 0 1\n")
    with pytest.raises(SourceError, match="not a number"):
        read_tum_trajectory(tmp_path / "gt2.txt")
