"""A live camera (OpenCV device) or a video file as a :class:`SensorSource` of images only (no IMU).

``open_camera("0")`` or ``open_camera("/dev/video0")`` opens device 0 (as a ROS parameter write
``path:=/dev/video0``: ``path:=0`` would be an integer); ``open_camera("clip.mp4")`` opens a video file.
Frames come as ``rgb8`` (colour) on sensor ``cam0``. Stamps: a device is stamped with the host wall clock when a
frame is read (ns since the epoch); a video file with its own frame times (``CAP_PROP_POS_MSEC``) added to the
wall-clock time at which it was opened, so a replay looks live to the graph and stamps still follow the file.
Intrinsics: an EuRoC-style ``sensor.yaml`` (``calibration=``) or, without one, a distortion-free pinhole with the
principal point at the image centre and ``hfov_deg`` horizontal field of view (an assumption, logged: calibrate the
camera for metric use). A frame that cannot be read ends a video file; a device gets ``max_read_failures``
consecutive retries, then a :class:`SourceError`.
"""
from __future__ import annotations

import logging
import math
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from genie4d_core.io.base import SensorSource, SourceOptions, StreamInfo
from genie4d_core.io.errors import SourceError
from genie4d_core.types import CameraModel, ImageFrame, Sample

log = logging.getLogger("genie4d.io")


def is_device_spec(spec: str) -> bool:
    """A device index (``0``) or a V4L2 device path (``/dev/video0``), as opposed to a video file."""
    spec = str(spec).strip()
    return spec.isdigit() or (spec.startswith("/dev/video") and spec[len("/dev/video"):].isdigit())


def pinhole_from_hfov(width: int, height: int, hfov_deg: float, name: str = "cam0") -> CameraModel:
    """A distortion-free pinhole with square pixels, principal point at the centre, horizontal FOV ``hfov_deg``."""
    if not 1.0 <= hfov_deg <= 179.0:
        raise SourceError(f"camera hfov_deg must be in [1, 179] degrees, got {hfov_deg}")
    f = 0.5 * width / math.tan(math.radians(hfov_deg) / 2.0)
    return CameraModel(name, int(width), int(height), f, f, (width - 1) / 2.0, (height - 1) / 2.0)


class CameraSource(SensorSource):
    """Images from ``cv2.VideoCapture`` (device index or video file); see the module docstring."""

    def __init__(self, spec: str, *, hfov_deg: float = 60.0, calibration: str | Path | None = None,
                 max_read_failures: int = 30) -> None:
        import cv2

        self.spec = str(spec).strip()
        self.is_device = is_device_spec(self.spec)
        super().__init__(path=Path(self.spec), options=SourceOptions(), kind="camera" if self.is_device else "video")
        if not self.is_device and not Path(self.spec).is_file():
            raise SourceError("no such video file (give a device index such as 0, or a video file)", path=self.spec)
        self._cv2 = cv2
        self._cap = cv2.VideoCapture(int(self.spec) if self.spec.isdigit() else self.spec)
        if not self._cap.isOpened():
            self._cap.release()
            what = f"camera device {self.spec}" if self.is_device else "video file (unknown format or codec?)"
            raise SourceError(f"cannot open {what}", path=self.spec)
        ok, first = self._cap.read()
        if not ok or first is None:
            self._cap.release()
            raise SourceError("no frame could be read", path=self.spec)
        self._first = first
        self._opened_ns = time.time_ns()
        self.max_read_failures = int(max_read_failures)
        h, w = first.shape[:2]
        if calibration:
            from genie4d_core.io.calibration import read_euroc_sensor_yaml

            cam = read_euroc_sensor_yaml(calibration, "cam0")
            if (cam.width, cam.height) != (w, h):
                raise SourceError(f"calibration {calibration} is for {cam.width}x{cam.height}, the camera gives "
                                  f"{w}x{h}", path=self.spec)
        else:
            cam = pinhole_from_hfov(w, h, hfov_deg)
            log.warning("%s: no calibration given: assuming a pinhole with %.0f deg horizontal FOV (f = %.1f px)",
                        self.spec, hfov_deg, cam.fx)
        self.cameras = {"cam0": cam}
        self.fps = float(self._cap.get(cv2.CAP_PROP_FPS) or 0.0)
        count = 0 if self.is_device else int(self._cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
        self.streams = [StreamInfo(self.spec, "opencv", "camera", "cam0", count)]

    def _frame(self, bgr: np.ndarray, t_ns: int) -> ImageFrame:
        if bgr.ndim == 2:
            return ImageFrame(t_ns, np.ascontiguousarray(bgr), "mono8", "cam0")
        rgb = self._cv2.cvtColor(bgr, self._cv2.COLOR_BGR2RGB)
        return ImageFrame(t_ns, np.ascontiguousarray(rgb), "rgb8", "cam0")

    def _stamp(self) -> int:
        if self.is_device:
            return time.time_ns()
        return self._opened_ns + round(self._cap.get(self._cv2.CAP_PROP_POS_MSEC) * 1e6)

    def _samples(self) -> Iterator[Sample]:
        frame, failures = self._first, 0
        t_ns = self._stamp()
        self._first = None
        while True:
            if frame is not None:
                failures = 0
                yield self._frame(frame, t_ns)
            ok, frame = self._cap.read()
            t_ns = self._stamp()
            if ok and frame is not None:
                continue
            frame = None
            if not self.is_device:
                return  # end of the file
            failures += 1
            self.skips["read_failure"] += 1
            if failures >= self.max_read_failures:
                raise SourceError(f"{failures} consecutive frames could not be read from the device",
                                  path=self.spec)
            time.sleep(0.01)

    def __iter__(self) -> Iterator[Sample]:
        if self._cap is None:
            raise SourceError("camera source is closed", path=self.spec)
        if self._first is None and not self.is_device:  # a file is read once: re-open it for another pass
            self._cap.release()
            self._cap = self._cv2.VideoCapture(self.spec)
            ok, self._first = self._cap.read()
            if not ok:
                return iter(())
            self._opened_ns = time.time_ns()
        return super().__iter__()

    def close(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None


def open_camera(spec: str, *, hfov_deg: float = 60.0, calibration: str | Path | None = None) -> CameraSource:
    """Open a camera device (``"0"``) or a video file as an image-only source (see the module docstring)."""
    return CameraSource(spec, hfov_deg=hfov_deg, calibration=calibration)
