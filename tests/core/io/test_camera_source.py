"""The ingest node's ``camera`` source: an OpenCV video file (or device index) as an image-only SensorSource."""
from __future__ import annotations

import numpy as np
import pytest
from helpers import write_video

from genie4d_core.io.camera import is_device_spec, open_camera, pinhole_from_hfov
from genie4d_core.io.errors import SourceError
from genie4d_core.types import ImageFrame


def test_video_file_frames_stamps_and_assumed_intrinsics(tmp_path) -> None:
    path = tmp_path / "clip.avi"
    written = write_video(path)
    src = open_camera(str(path), hfov_deg=90.0)
    cam = src.cameras["cam0"]
    assert (cam.width, cam.height) == (96, 64) and cam.fx == pytest.approx(48.0) and cam.distortion_model == "none"
    frames = list(src)
    assert len(frames) == len(written) and all(isinstance(f, ImageFrame) and f.encoding == "rgb8" for f in frames)
    stamps = np.array([f.t_ns for f in frames])
    assert np.allclose(np.diff(stamps), 50e6, atol=2e6), "file frame times at 20 fps"
    means = [f.image[..., 1].mean() for f in frames]
    assert np.all(np.diff(means) > 0), "frames in file order"
    assert frames[0].image[:, :10, 0].mean() > 150 > frames[0].image[:, -10:, 0].mean(), "BGR converted to RGB"
    again = list(src)  # a second pass re-opens the file
    assert len(again) == len(frames)
    src.close()
    with pytest.raises(SourceError, match="closed"):
        list(src)


def test_calibration_file_and_bad_inputs(tmp_path) -> None:
    from genie4d_core.io.calibration import write_euroc_sensor_yaml

    path = tmp_path / "clip.avi"
    write_video(path, frames=3)
    calib = pinhole_from_hfov(96, 64, 70.0)
    write_euroc_sensor_yaml(tmp_path / "sensor.yaml", calib)
    assert open_camera(str(path), calibration=tmp_path / "sensor.yaml").cameras["cam0"].fx == pytest.approx(calib.fx)
    write_euroc_sensor_yaml(tmp_path / "other.yaml", pinhole_from_hfov(640, 480, 70.0))
    with pytest.raises(SourceError, match="is for 640x480, the camera gives 96x64"):
        open_camera(str(path), calibration=tmp_path / "other.yaml")
    with pytest.raises(SourceError, match="no such video file"):
        open_camera(str(tmp_path / "missing.mp4"))
    (tmp_path / "junk.mp4").write_bytes(b"not a video" * 100)
    with pytest.raises(SourceError, match=r"cannot open|no frame"):
        open_camera(str(tmp_path / "junk.mp4"))
    with pytest.raises(SourceError, match=r"cannot open camera device 97|no frame"):
        open_camera("97")
    assert is_device_spec("0") and is_device_spec("/dev/video2") and not is_device_spec("/dev/video_x.mp4")
    with pytest.raises(SourceError, match="hfov_deg"):
        pinhole_from_hfov(96, 64, 0.0)
