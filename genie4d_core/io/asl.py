"""EuRoC ASL folders (``<seq>/mav0/``): reader and writer.

``cam*/data.csv`` (``#timestamp [ns],filename``) + ``cam*/data/<t_ns>.png`` + ``sensor.yaml``;
``imu0/data.csv`` (``#timestamp [ns],w_RS_S_x..z [rad s^-1],a_RS_S_x..z [m s^-2]``, gyro first);
ground truth ``state_groundtruth_estimate0/data.csv`` (preferred), else ``vicon0/data.csv`` (pose, w first),
else ``leica0/data.csv`` (position only).
"""
from __future__ import annotations

import csv
import heapq
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np

from genie4d_core.errors import ConfigError
from genie4d_core.io.base import SensorSource, SensorWriter, SourceOptions, StreamInfo, state_to_pose
from genie4d_core.io.calibration import read_euroc_sensor_yaml, write_euroc_sensor_yaml
from genie4d_core.io.errors import CalibrationError, SourceError
from genie4d_core.io.groundtruth import read_euroc_state_csv, write_euroc_state_csv
from genie4d_core.types import CameraModel, GroundTruthState, ImageFrame, ImuSample, PoseSample, Sample

IMU_HEADER = ("#timestamp [ns],w_RS_S_x [rad s^-1],w_RS_S_y [rad s^-1],w_RS_S_z [rad s^-1],"
              "a_RS_S_x [m s^-2],a_RS_S_y [m s^-2],a_RS_S_z [m s^-2]")
CAM_HEADER = "#timestamp [ns],filename"
VICON_HEADER = "#timestamp [ns],p_RS_R_x [m],p_RS_R_y [m],p_RS_R_z [m],q_RS_w [],q_RS_x [],q_RS_y [],q_RS_z []"
LEICA_HEADER = "#timestamp [ns],p_RS_R_x [m],p_RS_R_y [m],p_RS_R_z [m]"


def mav0(path: Path) -> Path:
    return path / "mav0" if (path / "mav0").is_dir() else path


def is_asl_folder(path: Path) -> bool:
    root = mav0(path)
    folders = ("imu0", "cam0", "state_groundtruth_estimate0", "vicon0", "leica0")
    return any((root / name / "data.csv").is_file() for name in folders)


def _csv_rows(path: Path) -> Iterator[tuple[int, list[str]]]:
    # undecodable bytes become U+FFFD: the row then fails to parse and is dropped (counted) like any bad row
    with open(path, encoding="utf-8", errors="replace", newline="") as f:
        for line_no, row in enumerate(csv.reader(f), start=1):
            if row and not row[0].lstrip().startswith("#"):
                yield line_no, [c.strip() for c in row]


class AslSource(SensorSource):
    def __init__(self, path: Path, options: SourceOptions | None = None):
        super().__init__(Path(path), options or SourceOptions())
        self.kind = "euroc-asl"
        self.root = mav0(self.path)
        self._cam_dirs = sorted(d for d in self.root.glob("cam*") if (d / "data.csv").is_file())
        for d in self._cam_dirs:
            yaml_path = d / "sensor.yaml"
            if yaml_path.is_file():
                cam = read_euroc_sensor_yaml(yaml_path, d.name)
                self.cameras[d.name] = cam
            elif self.options.calibration is not None and d.name == "cam0":
                self.cameras[d.name] = read_euroc_sensor_yaml(self.options.calibration, "cam0")
            elif self.options.require_calibration:
                raise CalibrationError(f"{d.name}/sensor.yaml missing; pass calibration=<sensor.yaml>", path=d)
            self.streams.append(StreamInfo(str(d / "data.csv"), "png", "camera", d.name,
                                           sum(1 for _ in _csv_rows(d / "data.csv"))))
        imu_yaml = self.root / "imu0" / "sensor.yaml"
        if imu_yaml.is_file():
            noise = read_euroc_sensor_yaml(imu_yaml, "imu0")
            self.imu_noise = noise if not isinstance(noise, CameraModel) else None
        self._imu_csv = self.root / "imu0" / "data.csv"
        if self._imu_csv.is_file():
            self.streams.append(StreamInfo(str(self._imu_csv), "csv", "imu", "imu", 0))
        self._gt_csv = None
        for name in ("state_groundtruth_estimate0", "vicon0", "leica0"):
            if (self.root / name / "data.csv").is_file():
                self._gt_csv = self.root / name / "data.csv"
                self.streams.append(StreamInfo(str(self._gt_csv), "csv", "ground_truth", name, 0))
                break

    def _camera(self, d: Path) -> Iterator[ImageFrame]:
        for line_no, row in _csv_rows(d / "data.csv"):
            try:
                t_ns, name = int(row[0]), row[1]
            except (IndexError, ValueError):
                self.drop("bad_row", f"line {line_no}: {row}", str(d / "data.csv"), line_no)
                continue
            if self.options.start_ns is not None and t_ns < self.options.start_ns:
                continue
            if self.options.stop_ns is not None and t_ns >= self.options.stop_ns:
                return
            img = cv2.imread(str(d / "data" / name), cv2.IMREAD_UNCHANGED)
            if img is None:
                self.drop("missing_image", f"cannot read {d / 'data' / name}", str(d / "data.csv"), line_no)
                continue
            if img.ndim == 3:
                img, enc = np.ascontiguousarray(cv2.cvtColor(img[..., :3], cv2.COLOR_BGR2RGB)), "rgb8"
            else:
                enc = "mono8" if img.dtype == np.uint8 else "16UC1"
            yield ImageFrame(t_ns, img, enc, d.name, d.name)

    def _imu(self) -> Iterator[ImuSample]:
        for line_no, row in _csv_rows(self._imu_csv):
            try:
                t_ns = int(row[0])
                v = np.array([float(x) for x in row[1:7]])
                if v.size != 6:
                    raise ValueError("expected 7 columns")
            except (IndexError, ValueError) as exc:
                self.drop("bad_row", f"line {line_no}: {exc}", str(self._imu_csv), line_no)
                continue
            if self.options.start_ns is not None and t_ns < self.options.start_ns:
                continue
            if self.options.stop_ns is not None and t_ns >= self.options.stop_ns:
                return
            yield ImuSample(t_ns, v[0:3], v[3:6], "imu0")

    def _gt(self) -> Iterator[PoseSample]:
        if self._gt_csv is None:
            return
        if self._gt_csv.parent.name == "state_groundtruth_estimate0":
            yield from (state_to_pose(s) for s in read_euroc_state_csv(self._gt_csv))
            return
        for line_no, row in _csv_rows(self._gt_csv):
            try:
                t_ns, v = int(row[0]), np.array([float(x) for x in row[1:]])
            except (IndexError, ValueError) as exc:
                self.drop("bad_row", f"line {line_no}: {exc}", str(self._gt_csv), line_no)
                continue
            if v.size >= 7:
                yield PoseSample(t_ns, v[0:3], np.array([v[4], v[5], v[6], v[3]]), "world", "body")
            else:
                yield PoseSample(t_ns, v[0:3], np.full(4, np.nan), "world", "prism")

    def _samples(self) -> Iterator[Sample]:
        gens: list[Iterator[Sample]] = [self._camera(d) for d in self._cam_dirs]
        if self._imu_csv.is_file():
            gens.append(self._imu())
        gens.append(self._gt())
        # sensor order breaks ties (camera, IMU, ground truth) so the output order is deterministic
        return heapq.merge(*gens, key=lambda s: s.t_ns)

    def _ground_truth_samples(self) -> Iterator[PoseSample]:
        return self._gt()

    def ground_truth_states(self) -> list[GroundTruthState] | None:
        if self._gt_csv is not None and self._gt_csv.parent.name == "state_groundtruth_estimate0":
            return read_euroc_state_csv(self._gt_csv)
        return None


class AslWriter(SensorWriter):
    """EuRoC ASL folder. Depth, labels and instance images are not part of the format and are dropped."""

    def __init__(self, path, cameras, imu_noise=None, camera_rate_hz=None):
        super().__init__(path, cameras, imu_noise, camera_rate_hz)
        if self.path.exists() and any(self.path.iterdir()):
            raise ConfigError(f"refusing to write into the non-empty folder {self.path}")
        self.root = self.path / "mav0"
        self._files: dict[str, object] = {}
        for name, cam in self.cameras.items():
            if name.startswith("cam"):
                write_euroc_sensor_yaml(self.root / name / "sensor.yaml", cam, rate_hz=camera_rate_hz)
        if imu_noise is not None:
            write_euroc_sensor_yaml(self.root / "imu0" / "sensor.yaml", imu_noise)
        (self.root / "body.yaml").parent.mkdir(parents=True, exist_ok=True)
        (self.root / "body.yaml").write_text("%YAML:1.0\ncomment: 'genie4d: the body frame is the IMU frame'\n",
                                             encoding="utf-8")

    def _csv(self, key: str, header: str):
        if key not in self._files:
            p = self.root / key / "data.csv"
            p.parent.mkdir(parents=True, exist_ok=True)
            f = open(p, "w", encoding="utf-8", newline="\n")  # closed in _finish
            f.write(header + "\n")
            self._files[key] = f
        return self._files[key]

    def write_image(self, frame: ImageFrame) -> None:
        if not frame.sensor.startswith("cam") or frame.encoding not in ("mono8", "rgb8"):
            self.report.dropped[f"images:{frame.sensor}"] += 1
            return
        img = frame.image if frame.encoding == "mono8" else cv2.cvtColor(frame.image, cv2.COLOR_RGB2BGR)
        out = self.root / frame.sensor / "data" / f"{frame.t_ns}.png"
        out.parent.mkdir(parents=True, exist_ok=True)
        if not cv2.imwrite(str(out), img):
            raise SourceError("cannot write image", path=out)
        self._csv(frame.sensor, CAM_HEADER).write(f"{frame.t_ns},{frame.t_ns}.png\n")
        self.report.written[frame.sensor] += 1

    def write_imu(self, sample: ImuSample) -> None:
        v = np.concatenate([sample.gyro_radps, sample.accel_mps2])
        self._csv("imu0", IMU_HEADER).write(f"{sample.t_ns}," + ",".join(repr(float(x)) for x in v) + "\n")
        self.report.written["imu0"] += 1

    def write_pose(self, pose: PoseSample) -> None:
        q = pose.quat_xyzw
        if np.isfinite(q).all():
            vals = [*pose.p_parent_m, q[3], q[0], q[1], q[2]]
            self._csv("vicon0", VICON_HEADER).write(f"{pose.t_ns}," + ",".join(repr(float(x)) for x in vals) + "\n")
            self.report.written["vicon0"] += 1
        else:
            self._csv("leica0", LEICA_HEADER).write(
                f"{pose.t_ns}," + ",".join(repr(float(x)) for x in pose.p_parent_m) + "\n")
            self.report.written["leica0"] += 1

    def write_states(self, states: list[GroundTruthState]) -> None:
        write_euroc_state_csv(self.root / "state_groundtruth_estimate0" / "data.csv", states)
        self.report.written["state_groundtruth_estimate0"] += len(states)

    def _finish(self) -> None:
        for f in self._files.values():
            f.close()
