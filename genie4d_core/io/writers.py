"""Bag writers: bare MCAP (ROS 2 Kilted, CDR) and ROS 1 bags in the EuRoC and TUM layouts (EuRoC ASL folders and
TUM folders are written by :mod:`asl` and :mod:`tum`; :func:`genie4d_core.io.open_writer` picks the writer).

A writer takes samples one at a time (streaming), in time order. Streams a format cannot hold (depth in an
EuRoC bag, labels in a TUM bag) are dropped and counted in the :class:`WriteReport`. A writer used as a
context manager always finishes its file, also when the producer fails part-way, so what was written stays
readable (MCAP chunks are closed and the summary written; ROS 1 bags get their index).
"""
from __future__ import annotations

import logging
from collections import Counter
from pathlib import Path
from typing import ClassVar

import numpy as np
from mcap.writer import CompressionType
from mcap.writer import Writer as McapRawWriter

from genie4d_core.errors import ConfigError
from genie4d_core.geometry import matrix_to_quat_xyzw
from genie4d_core.io.base import SensorWriter
from genie4d_core.io.rosmsg import MessageFactory
from genie4d_core.io.typestore import ros1_typestore, ros2_typestore
from genie4d_core.types import ImageFrame, ImuSample, PoseSample

log = logging.getLogger("genie4d.io")

class _BagWriter(SensorWriter):
    """Shared logic of the MCAP and ROS 1 writers: role -> topic tables, one connection per topic."""

    ros_version = 2
    # sensor -> (image topic, camera_info topic or None)
    camera_topics: ClassVar[dict[str, tuple[str, str | None]]] = {}
    imu_topic = "/imu/data_raw"
    pose_topic: str | None = None
    pose_type = "geometry_msgs/msg/TransformStamped"
    frame_prefix = ""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.factory = MessageFactory(ros1_typestore() if self.ros_version == 1 else ros2_typestore(),
                                      self.ros_version)
        self._conns: dict[str, object] = {}
        self._static_done = False

    def _frame(self, frame_id: str) -> str:
        return self.frame_prefix + frame_id.lstrip("/")

    def _emit(self, topic: str, msgtype: str, t_ns: int, msg) -> None:
        raise NotImplementedError

    def _camera_topics(self, sensor: str) -> tuple[str, str | None] | None:
        return self.camera_topics.get(sensor)

    def write_image(self, frame: ImageFrame) -> None:
        topics = self._camera_topics(frame.sensor)
        if topics is None:
            self.report.dropped[f"images:{frame.sensor}"] += 1
            return
        self._static_transforms(frame.t_ns)
        image_topic, info_topic = topics
        self._emit(image_topic, "sensor_msgs/msg/Image", frame.t_ns,
                   self.factory.image(frame, self._frame(frame.frame_id), image_topic))
        cam = self.cameras.get(frame.sensor) or (self.cameras.get("cam0") if frame.sensor == "depth" else None)
        if info_topic is not None and cam is not None:
            self._emit(info_topic, "sensor_msgs/msg/CameraInfo", frame.t_ns,
                       self.factory.camera_info(frame.t_ns, cam, self._frame(frame.frame_id), info_topic))

    def write_imu(self, sample: ImuSample) -> None:
        self._static_transforms(sample.t_ns)
        self._emit(self.imu_topic, "sensor_msgs/msg/Imu", sample.t_ns,
                   self.factory.imu(sample, self._frame(sample.frame_id), self.imu_topic))

    def write_pose(self, pose: PoseSample) -> None:
        if self.pose_topic is None:
            self.report.dropped["ground_truth"] += 1
            return
        parent, child = self._frame(pose.parent_frame), self._frame(pose.child_frame)
        if self.pose_type.endswith("TFMessage") or self.pose_type.endswith("tfMessage"):
            tf = self.factory.transform_stamped(pose, parent, child, self.pose_topic)
            msg = self.factory.tf_message([tf], self.pose_type)
        elif self.pose_type.endswith("PointStamped"):
            T = self.factory.T
            point = T["geometry_msgs/msg/Point"](x=float(pose.p_parent_m[0]), y=float(pose.p_parent_m[1]),
                                                 z=float(pose.p_parent_m[2]))
            msg = T["geometry_msgs/msg/PointStamped"](header=self.factory.header(pose.t_ns, parent, self.pose_topic),
                                                      point=point)
        else:
            msg = self.factory.transform_stamped(pose, parent, child, self.pose_topic)
        self._emit(self.pose_topic, self.pose_type, pose.t_ns, msg)

    def _static_transforms(self, t_ns: int) -> None:
        """``/tf_static`` with the camera mounts (body = IMU frame), once, before the first sensor message."""
        if self._static_done or self.ros_version == 1:
            return
        self._static_done = True
        transforms = []
        for cam in self.cameras.values():
            T = np.asarray(cam.T_body_cam, float)
            pose = PoseSample(t_ns, T[:3, 3], matrix_to_quat_xyzw(T[:3, :3]), "imu_link", cam.frame_id)
            transforms.append(self.factory.transform_stamped(pose, "imu_link", cam.frame_id, "/tf_static"))
        if transforms:
            self._emit("/tf_static", "tf2_msgs/msg/TFMessage", t_ns,
                       self.factory.tf_message(transforms, "tf2_msgs/msg/TFMessage"))


class McapWriter(_BagWriter):
    """Bare ``.mcap`` file, ROS 2 profile (``ros2msg`` schemas of the Kilted typestore, CDR), zstd chunks.

    Topics: ``/camera/image_raw`` + ``/camera/camera_info`` (cam0), ``/<camN>/image_raw`` (other cameras),
    ``/camera/depth/image_raw`` (32FC1 m), ``/camera/labels/image_raw``, ``/camera/instances/image_raw``,
    ``/imu/data_raw`` (REP-145 covariances), ``/ground_truth/transform`` (TransformStamped world -> body),
    ``/tf_static`` (camera mounts). Frame ids carry no leading '/'.
    """

    camera_topics: ClassVar[dict[str, tuple[str, str | None]]] = {
        "cam0": ("/camera/image_raw", "/camera/camera_info"),
        "depth": ("/camera/depth/image_raw", "/camera/depth/camera_info"),
        "labels": ("/camera/labels/image_raw", None),
        "instances": ("/camera/instances/image_raw", None),
    }
    pose_topic = "/ground_truth/transform"

    def __init__(self, path: str | Path, *args, chunk_size: int = 1 << 20, **kwargs):
        super().__init__(path, *args, **kwargs)
        if self.path.suffix != ".mcap":
            raise ConfigError(f"MCAP output must end in .mcap: {self.path}")
        if self.path.exists():
            raise ConfigError(f"refusing to overwrite {self.path}")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.path, "wb")  # closed in _finish
        self._mcap = McapRawWriter(self._file, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._mcap.start(profile="ros2", library="genie4d")
        self._schemas: dict[str, int] = {}
        self._seq: Counter = Counter()

    def _camera_topics(self, sensor: str) -> tuple[str, str | None] | None:
        if sensor in self.camera_topics:
            return self.camera_topics[sensor]
        return (f"/{sensor}/image_raw", f"/{sensor}/camera_info") if sensor.startswith("cam") else None

    def _emit(self, topic: str, msgtype: str, t_ns: int, msg) -> None:
        if topic not in self._conns:
            if msgtype not in self._schemas:
                msgdef, _ = self.factory.store.generate_msgdef(msgtype, ros_version=2)
                self._schemas[msgtype] = self._mcap.register_schema(msgtype, "ros2msg", msgdef.encode())
            self._conns[topic] = self._mcap.register_channel(topic, "cdr", self._schemas[msgtype])
        self._mcap.add_message(self._conns[topic], log_time=int(t_ns), data=self.factory.serialize(msg, msgtype),
                               publish_time=int(t_ns), sequence=self._seq[topic])
        self._seq[topic] += 1
        self.report.written[topic] += 1

    def _finish(self) -> None:
        self._mcap.finish()
        self._file.close()


class Ros1Writer(_BagWriter):
    """ROS 1 bag (v2.0) in the EuRoC layout (``/cam0/image_raw``, ``/imu0``, Vicon ``TransformStamped``, no
    CameraInfo) or the TUM layout (``/camera/rgb/image_color`` + ``camera_info``, ``/camera/depth/image``
    32FC1, ``/imu``, ground truth on ``/tf`` as ``tf/tfMessage``, frame ids with a leading '/', lz4 chunks)."""

    ros_version = 1
    LAYOUTS = ("euroc", "tum")

    def __init__(self, path: str | Path, *args, layout: str = "euroc", **kwargs):
        super().__init__(path, *args, **kwargs)
        from rosbags.rosbag1 import Writer

        if layout not in self.LAYOUTS:
            raise ConfigError(f"unknown ROS 1 layout {layout!r} (known: {', '.join(self.LAYOUTS)})")
        if self.path.suffix != ".bag":
            raise ConfigError(f"ROS 1 output must end in .bag: {self.path}")
        if self.path.exists():
            raise ConfigError(f"refusing to overwrite {self.path}")
        self.layout = layout
        if layout == "euroc":
            self.camera_topics = {"cam0": ("/cam0/image_raw", None), "cam1": ("/cam1/image_raw", None)}
            self.imu_topic, self.pose_topic = "/imu0", "/vicon/firefly_sbx/firefly_sbx"
            self.pose_type = "geometry_msgs/msg/TransformStamped"
        else:
            self.camera_topics = {"cam0": ("/camera/rgb/image_color", "/camera/rgb/camera_info"),
                                  "depth": ("/camera/depth/image", "/camera/depth/camera_info")}
            self.imu_topic, self.pose_topic, self.pose_type = "/imu", "/tf", "tf/msg/tfMessage"
            self.frame_prefix = "/"
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._bag = Writer(self.path)
        if layout == "tum":
            self._bag.set_compression(Writer.CompressionFormat.LZ4)
        self._bag.open()

    def write_pose(self, pose: PoseSample) -> None:
        if self.layout == "euroc" and not np.isfinite(pose.quat_xyzw).all():
            self.pose_topic, self.pose_type = "/leica/position", "geometry_msgs/msg/PointStamped"
        super().write_pose(pose)

    def _emit(self, topic: str, msgtype: str, t_ns: int, msg) -> None:
        if topic not in self._conns:
            self._conns[topic] = self._bag.add_connection(topic, msgtype, typestore=self.factory.store)
        self._bag.write(self._conns[topic], int(t_ns), self.factory.serialize(msg, msgtype))
        self.report.written[topic] += 1

    def _finish(self) -> None:
        self._bag.close()
