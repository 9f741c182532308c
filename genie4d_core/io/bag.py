"""ROS bags through rosbags' AnyReader: ROS 1 ``.bag`` (EuRoC, TUM), rosbag2 folders (sqlite3, MCAP), bare ``.mcap``.

Streams are chosen by message type and topic name from the bag's own connection list (never one hard-coded
name), and can be overridden through :class:`SourceOptions`. Messages are decoded one at a time.
"""
from __future__ import annotations

import logging
import re
from collections.abc import Iterator
from pathlib import Path

import numpy as np
from rosbags.highlevel import AnyReader

import genie4d_core.io.calibration as calib
from genie4d_core.errors import Genie4DError
from genie4d_core.io.base import SensorSource, SourceOptions, StreamInfo
from genie4d_core.io.errors import CalibrationError, SourceError, UnsupportedEncodingError
from genie4d_core.io.images import decode_image
from genie4d_core.io.typestore import ros1_typestore, ros2_typestore
from genie4d_core.types import ImageFrame, ImuSample, PoseSample, Sample

log = logging.getLogger("genie4d.io")

IMAGE = "sensor_msgs/msg/Image"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
IMU = "sensor_msgs/msg/Imu"
GT_TYPES = ("geometry_msgs/msg/TransformStamped", "geometry_msgs/msg/PoseStamped", "geometry_msgs/msg/PointStamped",
            "nav_msgs/msg/Odometry")
TF_TYPES = ("tf2_msgs/msg/TFMessage", "tf/msg/tfMessage")
GT_NAME = re.compile(r"ground|truth|vicon|leica|mocap|(^|/)gt(/|_|$)", re.IGNORECASE)
IMAGE_SUFFIXES = ("image_raw", "image_color", "image_rect_color", "image_rect", "image_mono", "image")


def strip_frame(frame_id: str) -> str:
    """ROS 1 frame ids carry a leading '/', ROS 2 ones must not."""
    return frame_id.lstrip("/")


def image_role(topic: str) -> tuple[str, str]:
    """(role, sensor) of an image topic from its name: depth / labels / instances, else a camera."""
    low = topic.lower()
    if "depth" in low:
        return "depth", "depth"
    if "label" in low or "semantic" in low:
        return "labels", "labels"
    if "instance" in low:
        return "instances", "instances"
    parts = [p for p in topic.strip("/").split("/") if p]
    while parts and parts[-1] in IMAGE_SUFFIXES:
        parts.pop()
    name = parts[-1] if parts else "cam0"
    return "camera", ("cam0" if name in ("camera", "rgb") else name)


def _namespace(topic: str) -> str:
    return topic.rstrip("/").rsplit("/", 1)[0]


def stamp_ns(header) -> int:
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


class BagSource(SensorSource):
    """A ROS 1 or ROS 2 bag. ``kind`` is ``ros1``, ``rosbag2`` or ``mcap``, with the dataset when recognised."""

    def __init__(self, path: Path, options: SourceOptions | None = None):
        super().__init__(Path(path), options or SourceOptions())
        self.is_ros1 = self.path.suffix == ".bag"
        self.kind = "ros1" if self.is_ros1 else ("mcap" if self.path.suffix == ".mcap" else "rosbag2")
        self._reader = self._open_reader()
        try:
            self._select_streams()
            self._load_calibration()
        except Genie4DError:
            self.close()
            raise
        except Exception as exc:  # a damaged chunk met while reading CameraInfo or /tf_static
            self.close()
            raise SourceError(f"cannot read calibration messages: {type(exc).__name__}: {exc}",
                              path=self.path) from None
        except BaseException:
            self.close()
            raise

    # --- opening -------------------------------------------------------------------------------------------
    def _open_reader(self) -> AnyReader:
        store = ros1_typestore() if self.is_ros1 else ros2_typestore()
        self._recovered_dir: str | None = None
        try:
            return self._open_any(self.path, store)
        except SourceError as first:
            if self.path.suffix != ".mcap" or not self.options.recover:
                hint = " (a ROS 1 bag whose recorder died needs `rosbag reindex`)" if self.is_ros1 else ""
                raise SourceError(f"{first}{hint}") from None
            return self._open_recovered(store, first)

    def _open_any(self, path: Path, store) -> AnyReader:
        try:
            reader = AnyReader([path], default_typestore=store)
            reader.open()
        except Exception as exc:  # rosbags raises several types for truncated or corrupt files
            raise SourceError(f"cannot open bag: {type(exc).__name__}: {exc}", path=self.path) from None
        return reader

    def _open_recovered(self, store, first: SourceError) -> AnyReader:
        """The index is damaged (recorder died?): read what precedes the damage into a temporary copy."""
        import tempfile

        from genie4d_core.io.recover import recover_mcap

        self._recovered_dir = tempfile.mkdtemp(prefix="genie4d_recover_")
        copy = Path(self._recovered_dir) / self.path.name
        report = recover_mcap(self.path, copy)
        if report.messages == 0:
            self._remove_recovered()
            raise SourceError(f"{first}; no message could be recovered ({report.stopped_by})") from None
        log.warning("%s: index damaged (%s); recovered %d messages up to t=%s ns, reading stopped by: %s",
                    self.path, first, report.messages, report.last_log_time_ns, report.stopped_by)
        self.recovery = report
        self.kind += "-recovered"
        return self._open_any(copy, store)

    def _remove_recovered(self) -> None:
        import shutil

        if getattr(self, "_recovered_dir", None):
            shutil.rmtree(self._recovered_dir, ignore_errors=True)
            self._recovered_dir = None

    def _select_streams(self) -> None:
        conns = self._reader.connections
        o = self.options
        self._image_conns, self._info_conns = {}, {}
        self._imu_conn = self._gt_conn = self._tf_conn = None
        images = sorted((c for c in conns if c.msgtype == IMAGE), key=lambda c: c.topic)
        if o.camera_topics is not None:
            missing = [t for t in o.camera_topics if t not in {c.topic for c in images}]
            if missing:
                raise SourceError(f"no image topic {missing} (image topics: {[c.topic for c in images]})",
                                  path=self.path)
        for c in images:
            role, sensor = image_role(c.topic)
            if o.camera_topics is not None:
                if c.topic in o.camera_topics:
                    role, sensor = "camera", f"cam{o.camera_topics.index(c.topic)}"
                elif role == "camera":
                    role = "ignored"
            if role != "ignored" and sensor not in self._image_conns:
                self._image_conns[sensor] = c
            else:
                role = "ignored"
            self.streams.append(StreamInfo(c.topic, c.msgtype, role, sensor, c.msgcount))
        if o.camera_topics is None and "cam0" not in self._image_conns:
            cams = sorted(k for k, c in self._image_conns.items() if image_role(c.topic)[0] == "camera")
            if cams:  # rename the first camera to cam0 so that every source has one
                self._image_conns["cam0"] = self._image_conns.pop(cams[0])
        for c in (c for c in conns if c.msgtype == CAMERA_INFO):
            for sensor, img in self._image_conns.items():
                if _namespace(img.topic) == _namespace(c.topic) and sensor not in self._info_conns:
                    self._info_conns[sensor] = c
            self.streams.append(StreamInfo(c.topic, c.msgtype, "camera_info", "", c.msgcount))
        imus = sorted((c for c in conns if c.msgtype == IMU), key=lambda c: c.topic)
        if o.imu_topic is not None:
            imus = [c for c in imus if c.topic == o.imu_topic]
            if not imus:
                raise SourceError(f"no IMU topic {o.imu_topic!r}", path=self.path)
        if imus:
            self._imu_conn = imus[0]
        # by default only topics whose name says ground truth (an Odometry topic may be an estimate)
        gts = [c for c in conns if c.msgtype in GT_TYPES and GT_NAME.search(c.topic)]
        if o.ground_truth_topic is not None:
            gts = [c for c in conns if c.topic == o.ground_truth_topic]
            if not gts:
                raise SourceError(f"no ground-truth topic {o.ground_truth_topic!r}", path=self.path)
        if gts:
            self._gt_conn = sorted(gts, key=lambda c: ("ground" not in c.topic and "vicon" not in c.topic, c.topic))[0]
        tfs = [c for c in conns if c.msgtype in TF_TYPES and c.topic.lstrip("/") == "tf"]
        if tfs and self._gt_conn is None:
            self._tf_conn = tfs[0]  # TUM: mocap ground truth world -> kinect rides on /tf
        used = {id(c) for c in [*self._image_conns.values(), *self._info_conns.values(),
                                self._imu_conn, self._gt_conn, self._tf_conn] if c is not None}
        for c in conns:
            if c.msgtype in (IMU, *GT_TYPES, *TF_TYPES):
                role = "imu" if c.msgtype == IMU else "ground_truth"
                self.streams.append(StreamInfo(c.topic, c.msgtype, role if id(c) in used else "ignored",
                                               role if id(c) in used else "", c.msgcount))
            elif c.msgtype not in (IMAGE, CAMERA_INFO):
                self.streams.append(StreamInfo(c.topic, c.msgtype, "ignored", "", c.msgcount))
        topics = {c.topic.lstrip("/") for c in conns}
        if {"cam0/image_raw", "imu0"} & topics:
            self.kind += "-euroc"
        elif "camera/rgb/image_color" in topics:
            self.kind += "-tum"

    def _static_mounts(self) -> dict[str, np.ndarray]:
        """child frame -> T_parent_child from the first ``/tf_static`` message (camera mounts on the IMU)."""
        from genie4d_core.geometry import make_T, quat_xyzw_to_matrix

        mounts: dict[str, np.ndarray] = {}
        for conn in (c for c in self._reader.connections if c.topic.lstrip("/") == "tf_static"
                     and c.msgtype in TF_TYPES):
            for _, _, raw in self._reader.messages(connections=[conn]):
                for tf in self._reader.deserialize(raw, conn.msgtype).transforms:
                    t, q = tf.transform.translation, tf.transform.rotation
                    mounts[strip_frame(tf.child_frame_id)] = make_T(quat_xyzw_to_matrix(np.array([q.x, q.y, q.z, q.w])),
                                                                    np.array([t.x, t.y, t.z]))
                break
        return mounts

    def _load_calibration(self) -> None:
        mounts = self._static_mounts()
        for sensor, conn in self._info_conns.items():
            for _, _, raw in self._reader.messages(connections=[conn]):
                msg = self._reader.deserialize(raw, conn.msgtype)
                d = msg.D if self.is_ros1 else msg.d
                k = msg.K if self.is_ros1 else msg.k
                frame = strip_frame(msg.header.frame_id)
                self.cameras[sensor] = calib.camera_from_info(sensor, msg.width, msg.height, msg.distortion_model,
                                                              d, k, frame, mounts.get(frame))
                break
        for sensor in self._image_conns:
            if sensor in self.cameras or image_role(self._image_conns[sensor].topic)[0] != "camera":
                continue
            if self.options.calibration is not None and sensor == "cam0":
                cam = calib.read_euroc_sensor_yaml(self.options.calibration, "cam0")
                if not hasattr(cam, "fx"):
                    raise CalibrationError("calibration file describes an IMU, not a camera",
                                           path=self.options.calibration)
                self.cameras[sensor] = cam
            elif self.kind.endswith("-euroc") and sensor in ("cam0", "cam1"):
                self.cameras[sensor] = calib.euroc_cam0() if sensor == "cam0" else calib.euroc_cam1()
                self.imu_noise = calib.EUROC_IMU_NOISE
            elif self.options.require_calibration:
                raise CalibrationError(
                    f"no CameraInfo for camera {sensor!r} ({self._image_conns[sensor].topic}) and the bag is not a "
                    "recognised dataset; pass calibration=<sensor.yaml> (CLI: --calibration)", path=self.path)

    def time_span_ns(self) -> tuple[int, int] | None:
        """(first, last) bag (receive) time from the bag's index: no message is read."""
        if self._reader.message_count == 0:
            return None
        return int(self._reader.start_time), int(self._reader.end_time) - 1  # rosbags' end_time is exclusive

    # --- reading -------------------------------------------------------------------------------------------
    def _connections(self) -> list:
        return [c for c in [*self._image_conns.values(), self._imu_conn, self._gt_conn, self._tf_conn] if c is not None]

    def _samples(self) -> Iterator[Sample]:
        return self._decode(self._connections())

    def _ground_truth_samples(self) -> Iterator[PoseSample]:
        conns = [c for c in (self._gt_conn, self._tf_conn) if c is not None]
        return (s for s in self._decode(conns) if isinstance(s, PoseSample)) if conns else iter(())

    def _decode(self, conns: list) -> Iterator[Sample]:
        if not conns:
            return
        sensors = {id(c): s for s, c in self._image_conns.items()}
        size_checked = {id(c): self.cameras[s] for s, c in self._image_conns.items()
                        if s in self.cameras and image_role(c.topic)[0] == "camera"}
        index = -1
        topic = None
        messages = self._reader.messages(connections=conns, start=self.options.start_ns, stop=self.options.stop_ns)
        while True:
            try:
                conn, _, raw = next(messages)
            except StopIteration:
                return
            except Exception as exc:
                raise SourceError(f"bag data unreadable after {index + 1} messages (corrupt or truncated): "
                                  f"{type(exc).__name__}: {exc}", path=self.path, topic=topic,
                                  index=index + 1) from None
            index += 1
            topic = conn.topic
            try:
                msg = self._reader.deserialize(raw, conn.msgtype)
            except Exception as exc:
                self.drop("undecodable", f"{type(exc).__name__}: {exc}", topic, index)
                continue
            if id(conn) in sensors:
                try:
                    img, enc = decode_image(msg.height, msg.width, msg.encoding, msg.is_bigendian, msg.step, msg.data,
                                            path=self.path, topic=topic, index=index)
                except UnsupportedEncodingError as exc:
                    self.drop("unknown_encoding", str(exc), topic, index)
                    continue
                except SourceError as exc:
                    self.drop("bad_image", str(exc), topic, index)
                    continue
                sensor = sensors[id(conn)]
                cam = size_checked.get(id(conn))
                if cam is not None and (img.shape[1], img.shape[0]) != (cam.width, cam.height):
                    self.drop("wrong_size", f"{img.shape[1]}x{img.shape[0]} image, calibration is "
                              f"{cam.width}x{cam.height}", topic, index)
                    continue
                yield ImageFrame(stamp_ns(msg.header), img, enc, sensor, strip_frame(msg.header.frame_id))
            elif conn is self._imu_conn:
                gyro = np.array([msg.angular_velocity.x, msg.angular_velocity.y, msg.angular_velocity.z])
                if msg.angular_velocity_covariance[0] == -1.0:  # REP-145: this IMU has no gyro
                    gyro[:] = np.nan
                    self.imu_has_gyro = False
                accel = np.array([msg.linear_acceleration.x, msg.linear_acceleration.y, msg.linear_acceleration.z])
                yield ImuSample(stamp_ns(msg.header), gyro, accel, strip_frame(msg.header.frame_id) or "imu_link")
            elif conn is self._tf_conn:
                for tf in msg.transforms:
                    parent, child = strip_frame(tf.header.frame_id), strip_frame(tf.child_frame_id)
                    if parent == "world":
                        yield self._pose_from_transform(tf, parent, child)
            else:
                yield self._pose_from_gt(msg, conn.msgtype)

    @staticmethod
    def _pose_from_transform(tf, parent: str, child: str) -> PoseSample:
        t, q = tf.transform.translation, tf.transform.rotation
        return PoseSample(stamp_ns(tf.header), np.array([t.x, t.y, t.z]), np.array([q.x, q.y, q.z, q.w]), parent, child)

    def _pose_from_gt(self, msg, msgtype: str) -> PoseSample:
        parent = strip_frame(msg.header.frame_id) or "world"
        if msgtype.endswith("TransformStamped"):
            return self._pose_from_transform(msg, parent, strip_frame(msg.child_frame_id) or "body")
        if msgtype.endswith("PointStamped"):  # EuRoC Leica: position of a prism only
            p = msg.point
            return PoseSample(stamp_ns(msg.header), np.array([p.x, p.y, p.z]), np.full(4, np.nan), parent, "prism")
        pose = msg.pose.pose if msgtype.endswith("Odometry") else msg.pose
        child = strip_frame(msg.child_frame_id) if msgtype.endswith("Odometry") else "body"
        p, q = pose.position, pose.orientation
        return PoseSample(stamp_ns(msg.header), np.array([p.x, p.y, p.z]), np.array([q.x, q.y, q.z, q.w]), parent,
                          child or "body")

    def close(self) -> None:
        reader, self._reader = getattr(self, "_reader", None), None
        if reader is not None and reader.stack is not None:
            reader.close()
        self._remove_recovered()
