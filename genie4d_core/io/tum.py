"""TUM RGB-D folders: reader and writer.

``rgb/`` and ``depth/`` PNGs named by timestamp, ``rgb.txt`` / ``depth.txt`` (``timestamp filename``, three ``#``
lines), ``accelerometer.txt`` (``timestamp ax ay az``), ``groundtruth.txt`` (``timestamp tx ty tz qx qy qz qw``).
Depth PNGs are 16-bit, 5000 per metre, 0 = no data; they are read as 32FC1 metres with NaN for no data.
genie4d extensions (written by the writer, read when present): ``imu.txt`` (``timestamp gx gy gz ax ay az``, for
IMUs with a gyro) and ``calibration.yaml`` (EuRoC-style camera sensor.yaml). Without them the intrinsics come from
the folder name (``freiburg1/2/3``) or ``calibration=``.
"""
from __future__ import annotations

import heapq
import re
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np

from genie4d_core.errors import ConfigError
from genie4d_core.io.base import SensorSource, SensorWriter, SourceOptions, StreamInfo
from genie4d_core.io.calibration import (
    TUM_DEPTH_SCALE,
    read_euroc_sensor_yaml,
    tum_camera,
    write_euroc_sensor_yaml,
)
from genie4d_core.io.errors import CalibrationError, SourceError
from genie4d_core.io.groundtruth import ns_to_seconds_str, read_tum_trajectory, seconds_str_to_ns
from genie4d_core.types import ImageFrame, ImuSample, PoseSample, Sample

LIST_HEADER = "# {what} images\n# file: genie4d\n# timestamp filename\n"


def is_tum_folder(path: Path) -> bool:
    return (path / "rgb.txt").is_file()


def _rows(path: Path) -> Iterator[tuple[int, list[str]]]:
    with open(path, encoding="utf-8") as f:
        for line_no, line in enumerate(f, start=1):
            line = line.strip()
            if line and not line.startswith("#"):
                yield line_no, line.split()


class TumFolderSource(SensorSource):
    def __init__(self, path: Path, options: SourceOptions | None = None):
        super().__init__(Path(path), options or SourceOptions())
        self.kind = "tum-folder"
        match = re.search(r"freiburg([123])", self.path.name)
        if (self.path / "calibration.yaml").is_file():
            self.cameras["cam0"] = read_euroc_sensor_yaml(self.path / "calibration.yaml", "cam0")
        elif self.options.calibration is not None:
            self.cameras["cam0"] = read_euroc_sensor_yaml(self.options.calibration, "cam0")
        elif match:
            self.cameras["cam0"] = tum_camera(f"fr{match.group(1)}", "cam0")
        elif self.options.require_calibration:
            raise CalibrationError("TUM folder without calibration.yaml whose name does not say freiburg1/2/3; "
                                   "pass calibration=<sensor.yaml>", path=self.path)
        self.streams.append(StreamInfo(str(self.path / "rgb.txt"), "png", "camera", "cam0", 0))
        if (self.path / "depth.txt").is_file():
            self.streams.append(StreamInfo(str(self.path / "depth.txt"), "png", "depth", "depth", 0))
        self._imu_file = next((self.path / n for n in ("imu.txt", "accelerometer.txt") if (self.path / n).is_file()),
                              None)
        if self._imu_file is not None:
            self.imu_has_gyro = self._imu_file.name == "imu.txt"
            self.streams.append(StreamInfo(str(self._imu_file), "txt", "imu", "imu", 0))
        if (self.path / "groundtruth.txt").is_file():
            self.streams.append(StreamInfo(str(self.path / "groundtruth.txt"), "txt", "ground_truth", "kinect", 0))

    def _in_range(self, t_ns: int) -> bool:
        o = self.options
        return (o.start_ns is None or t_ns >= o.start_ns) and (o.stop_ns is None or t_ns < o.stop_ns)

    def _images(self, listing: str, sensor: str) -> Iterator[ImageFrame]:
        for line_no, cols in _rows(self.path / listing):
            try:
                t_ns, name = seconds_str_to_ns(cols[0]), cols[1]
            except (IndexError, ValueError):
                self.drop("bad_row", f"line {line_no}: {cols}", listing, line_no)
                continue
            if not self._in_range(t_ns):
                continue
            img = cv2.imread(str(self.path / name), cv2.IMREAD_UNCHANGED)
            if img is None:
                self.drop("missing_image", f"cannot read {self.path / name}", listing, line_no)
                continue
            if sensor == "depth":
                if img.dtype != np.uint16 or img.ndim != 2:
                    self.drop("bad_image", f"depth {name} is not a 16-bit single-channel PNG", listing, line_no)
                    continue
                depth_m = img.astype(np.float32) / np.float32(TUM_DEPTH_SCALE)
                depth_m[img == 0] = np.nan
                yield ImageFrame(t_ns, depth_m, "32FC1", "depth", "openni_rgb_optical_frame")
            elif img.ndim == 3:
                yield ImageFrame(t_ns, np.ascontiguousarray(cv2.cvtColor(img[..., :3], cv2.COLOR_BGR2RGB)), "rgb8",
                                 "cam0", "openni_rgb_optical_frame")
            else:
                yield ImageFrame(t_ns, img, "mono8", "cam0", "openni_rgb_optical_frame")

    def _imu(self) -> Iterator[ImuSample]:
        if self._imu_file is None:
            return
        for line_no, cols in _rows(self._imu_file):
            try:
                t_ns, v = seconds_str_to_ns(cols[0]), np.array([float(x) for x in cols[1:]])
                if v.size != (6 if self.imu_has_gyro else 3):
                    raise ValueError(f"{v.size} values")
            except (IndexError, ValueError) as exc:
                self.drop("bad_row", f"line {line_no}: {exc}", self._imu_file.name, line_no)
                continue
            if not self._in_range(t_ns):
                continue
            gyro, accel = (v[:3], v[3:]) if self.imu_has_gyro else (np.full(3, np.nan), v)
            yield ImuSample(t_ns, gyro, accel, "imu_link")

    def _gt(self) -> Iterator[PoseSample]:
        if (self.path / "groundtruth.txt").is_file():
            for p in read_tum_trajectory(self.path / "groundtruth.txt", "world", "kinect"):
                if self._in_range(p.t_ns):
                    yield p

    def _samples(self) -> Iterator[Sample]:
        gens: list[Iterator[Sample]] = [self._images("rgb.txt", "cam0")]
        if (self.path / "depth.txt").is_file():
            gens.append(self._images("depth.txt", "depth"))
        gens += [self._imu(), self._gt()]
        return heapq.merge(*gens, key=lambda s: s.t_ns)

    def _ground_truth_samples(self) -> Iterator[PoseSample]:
        return self._gt()


class TumFolderWriter(SensorWriter):
    """TUM RGB-D folder (plus the ``imu.txt`` / ``calibration.yaml`` extensions). Labels are dropped."""

    def __init__(self, path, cameras, imu_noise=None, camera_rate_hz=None):
        super().__init__(path, cameras, imu_noise, camera_rate_hz)
        if self.path.exists() and any(self.path.iterdir()):
            raise ConfigError(f"refusing to write into the non-empty folder {self.path}")
        self.path.mkdir(parents=True, exist_ok=True)
        if "cam0" in self.cameras:
            write_euroc_sensor_yaml(self.path / "calibration.yaml", self.cameras["cam0"], rate_hz=camera_rate_hz)
        self._files: dict[str, object] = {}

    def _file(self, name: str, header: str):
        if name not in self._files:
            f = open(self.path / name, "w", encoding="utf-8", newline="\n")  # closed in _finish
            f.write(header)
            self._files[name] = f
        return self._files[name]

    def write_image(self, frame: ImageFrame) -> None:
        stamp = ns_to_seconds_str(frame.t_ns)
        if frame.sensor == "cam0":
            img = frame.image if frame.encoding == "mono8" else cv2.cvtColor(frame.image, cv2.COLOR_RGB2BGR)
            folder, listing, what = "rgb", "rgb.txt", "color"
        elif frame.sensor == "depth" and frame.encoding in ("32FC1", "16UC1"):
            depth_m = frame.image if frame.encoding == "32FC1" else frame.image.astype(np.float32) / 1000.0
            scaled = np.nan_to_num(depth_m, nan=0.0, posinf=0.0) * TUM_DEPTH_SCALE
            img = np.clip(np.round(scaled), 0, 65535).astype(np.uint16)
            folder, listing, what = "depth", "depth.txt", "depth"
        else:
            self.report.dropped[f"images:{frame.sensor}"] += 1
            return
        out = self.path / folder / f"{stamp}.png"
        out.parent.mkdir(parents=True, exist_ok=True)
        if not cv2.imwrite(str(out), img):
            raise SourceError("cannot write image", path=out)
        self._file(listing, LIST_HEADER.format(what=what)).write(f"{stamp} {folder}/{stamp}.png\n")
        self.report.written[folder] += 1

    def write_imu(self, sample: ImuSample) -> None:
        stamp = ns_to_seconds_str(sample.t_ns)
        self._file("accelerometer.txt", "# accelerometer data\n# file: genie4d\n# timestamp ax ay az\n").write(
            stamp + " " + " ".join(repr(float(x)) for x in sample.accel_mps2) + "\n")
        if np.isfinite(sample.gyro_radps).all():
            self._file("imu.txt", "# imu data (genie4d extension)\n# file: genie4d\n# timestamp gx gy gz ax ay az\n"
                       ).write(stamp + " " + " ".join(repr(float(x)) for x in (*sample.gyro_radps,
                                                                                 *sample.accel_mps2)) + "\n")
        self.report.written["imu"] += 1

    def write_pose(self, pose: PoseSample) -> None:
        vals = (*pose.p_parent_m, *pose.quat_xyzw)
        self._file("groundtruth.txt", "# ground truth trajectory\n# file: genie4d\n# timestamp tx ty tz qx qy qz qw\n"
                   ).write(ns_to_seconds_str(pose.t_ns) + " " + " ".join(repr(float(x)) for x in vals) + "\n")
        self.report.written["groundtruth"] += 1

    def _finish(self) -> None:
        for f in self._files.values():
            f.close()
