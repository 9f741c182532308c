"""The base classes of sensor data in and out: the one reader interface :class:`SensorSource` (and its options and
stream descriptions), the writer interface :class:`SensorWriter` with its :class:`WriteReport`. The formats live in
``bag``, ``asl``, ``tum`` and ``writers``; :func:`genie4d_core.io.open_source` / :func:`~genie4d_core.io.open_writer`
pick one.

A source yields time-ordered :class:`ImuSample`, :class:`ImageFrame` and ground-truth :class:`PoseSample`
objects, streaming (memory does not grow with the recording's length). Problems in single messages (a NaN
IMU sample, a stamp that goes backwards, an unknown image encoding) are dropped, counted in ``source.skips``
and logged, unless ``strict=True`` turns them into :class:`SourceError`. Problems with the file itself
(unreadable, truncated index, corrupt chunk) always raise a :class:`SourceError` naming the file.
"""
from __future__ import annotations

import logging
import math
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from genie4d_core.io.errors import SourceError
from genie4d_core.types import CameraModel, GroundTruthState, ImageFrame, ImuNoise, ImuSample, PoseSample, Sample

log = logging.getLogger("genie4d.io")

ROLES = ("camera", "depth", "labels", "instances", "camera_info", "imu", "ground_truth", "ignored")


@dataclass(frozen=True)
class StreamInfo:
    """One input stream (a bag topic or a folder's file) and what genie4d uses it for."""

    topic: str
    msgtype: str
    role: str  # one of ROLES
    sensor: str  # cam0, depth, labels, instances, imu, ground_truth ...
    count: int = 0


@dataclass
class SourceOptions:
    """What the caller may override. Topic overrides are exact names as listed by ``streams``."""

    camera_topics: tuple[str, ...] | None = None  # images used as colour/mono cameras (first = cam0)
    imu_topic: str | None = None
    ground_truth_topic: str | None = None
    calibration: str | Path | None = None  # EuRoC-style sensor.yaml for cam0 when the source has none
    require_calibration: bool = True
    strict: bool = False  # raise on the first bad message instead of dropping it
    recover: bool = True  # read what precedes the damage of an MCAP without a valid index (temporary copy)
    start_ns: int | None = None  # first stamp to yield (bag time)
    stop_ns: int | None = None


@dataclass
class SensorSource:
    """Base class of every reader. Subclasses fill the metadata in ``__init__`` and implement ``_samples``."""

    path: Path
    options: SourceOptions = field(default_factory=SourceOptions)
    kind: str = "unknown"
    cameras: dict[str, CameraModel] = field(default_factory=dict)
    imu_noise: ImuNoise | None = None
    imu_has_gyro: bool = True  # False for accelerometer-only IMUs (TUM's Kinect): their gyro is NaN by design
    streams: list[StreamInfo] = field(default_factory=list)
    skips: Counter = field(default_factory=Counter)

    # --- the interface -------------------------------------------------------------------------------------
    def __iter__(self) -> Iterator[Sample]:
        last_ns: dict[object, int] = {}
        for index, sample in enumerate(self._samples()):
            key = self._stream_key(sample)
            if not self._finite(sample):
                self.drop("non_finite", f"non-finite values in {key}", str(key), index)
                continue
            prev = last_ns.get(key)
            if prev is not None and sample.t_ns <= prev:
                reason = "duplicate_stamp" if sample.t_ns == prev else "stamp_backwards"
                self.drop(reason, f"stamp {sample.t_ns} not after {prev} in {key}", str(key), index)
                continue
            last_ns[key] = sample.t_ns
            yield sample

    def ground_truth(self, stop_at_damage: bool = False) -> list[PoseSample]:
        """All ground-truth poses of the source (a pass over the ground-truth stream only). With
        ``stop_at_damage`` a corrupt or truncated part ends the list (logged) instead of raising."""
        poses: list[PoseSample] = []
        try:
            poses.extend(self._ground_truth_samples())
        except SourceError as exc:
            if not stop_at_damage:
                raise
            log.warning("%s; using the %d ground-truth poses before the damage", exc, len(poses))
        return poses

    def time_span_ns(self) -> tuple[int, int] | None:
        """(first, last) stamp of the recording, None when it is empty. Here a streaming pass; readers with an
        index (bags) answer from it without reading the messages."""
        first = last = None
        for sample in self:
            first = sample.t_ns if first is None else first
            last = sample.t_ns
        return None if first is None else (first, last)

    def ground_truth_states(self) -> list[GroundTruthState] | None:
        """Full states (pose, velocity, biases) where the source has them (EuRoC ASL), else None."""
        return None

    def close(self) -> None:
        """Release open files (readers open lazily; calling twice is harmless)."""

    def __enter__(self) -> SensorSource:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def describe(self) -> str:
        lines = [f"{self.path} ({self.kind})"]
        for s in self.streams:
            lines.append(f"  {s.role:<12} {s.sensor:<12} {s.topic}  [{s.msgtype}] {s.count} msgs")
        for name, cam in self.cameras.items():
            lines.append(f"  camera {name}: {cam.width}x{cam.height} f=({cam.fx:.1f},{cam.fy:.1f}) "
                         f"c=({cam.cx:.1f},{cam.cy:.1f}) {cam.distortion_model}")
        return "\n".join(lines)

    # --- for subclasses ------------------------------------------------------------------------------------
    def _samples(self) -> Iterator[Sample]:
        raise NotImplementedError

    def _ground_truth_samples(self) -> Iterator[PoseSample]:
        return (s for s in self if isinstance(s, PoseSample))

    def drop(self, reason: str, detail: str, topic: str | None = None, index: int | None = None) -> None:
        """Count (and log the first few of) a dropped message; in strict mode raise instead."""
        if self.options.strict:
            raise SourceError(f"{reason.replace('_', ' ')}: {detail}", path=self.path, topic=topic, index=index)
        self.skips[reason] += 1
        if self.skips[reason] <= 5:
            log.warning("%s: dropped message #%s on %s: %s%s", self.path, index, topic, detail,
                        " (further drops of this kind are only counted)" if self.skips[reason] == 5 else "")

    @staticmethod
    def _stream_key(sample: Sample) -> object:
        """Stamps must increase within a stream: one per image sensor, the IMU, each ground-truth frame pair."""
        cls = sample.__class__
        if cls is ImageFrame:
            return sample.sensor
        if cls is ImuSample:
            return "imu"
        return (sample.parent_frame, sample.child_frame)

    def _finite(self, sample: Sample) -> bool:
        # a sum is finite only if every term is (NaN and inf propagate): one reduction instead of two
        if isinstance(sample, ImuSample):
            gyro_ok = not self.imu_has_gyro or math.isfinite(float(sample.gyro_radps.sum()))
            return gyro_ok and math.isfinite(float(sample.accel_mps2.sum()))
        if isinstance(sample, PoseSample):
            return math.isfinite(float(sample.p_parent_m.sum()))
        return True


@dataclass
class WriteReport:
    path: Path
    written: Counter = field(default_factory=Counter)  # per topic / file
    dropped: Counter = field(default_factory=Counter)  # per stream the format cannot hold

    def summary(self) -> str:
        parts = [f"wrote {sum(self.written.values())} messages to {self.path}"]
        if self.dropped:
            parts.append("not representable in this format: " + ", ".join(f"{k} ({v})" for k, v in
                                                                          sorted(self.dropped.items())))
        return "; ".join(parts)


class SensorWriter:
    """Base class: ``write(sample)`` for each sample, ``write_states`` for EuRoC-style states, then ``close()``."""

    def __init__(self, path: str | Path, cameras: dict[str, CameraModel], imu_noise: ImuNoise | None = None,
                 camera_rate_hz: float | None = None):
        self.path = Path(path)
        self.cameras = dict(cameras)
        self.imu_noise = imu_noise
        self.camera_rate_hz = camera_rate_hz
        self.report = WriteReport(self.path)
        self._closed = False

    def write(self, sample: Sample) -> None:
        if isinstance(sample, ImageFrame):
            self.write_image(sample)
        elif isinstance(sample, ImuSample):
            self.write_imu(sample)
        elif isinstance(sample, PoseSample):
            self.write_pose(sample)
        else:
            raise TypeError(f"cannot write {type(sample).__name__}")

    def write_image(self, frame: ImageFrame) -> None:
        raise NotImplementedError

    def write_imu(self, sample: ImuSample) -> None:
        raise NotImplementedError

    def write_pose(self, pose: PoseSample) -> None:
        raise NotImplementedError

    def write_states(self, states: list[GroundTruthState]) -> None:
        """Full ground-truth states; formats without a state file write them as poses."""
        for s in states:
            self.write_pose(state_to_pose(s))

    def close(self) -> WriteReport:
        if not self._closed:
            self._closed = True
            self._finish()
            log.debug("%s", self.report.summary())
        return self.report

    def _finish(self) -> None:
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def state_to_pose(s: GroundTruthState, parent: str = "world", child: str = "body") -> PoseSample:
    q = np.asarray(s.quat_world_body_wxyz, float)
    return PoseSample(s.t_ns, np.asarray(s.p_world_m, float), np.array([q[1], q[2], q[3], q[0]]), parent, child)
