"""Build rosbags message objects (ROS 1 or ROS 2 flavour) from genie4d samples, for the bag writers.

ROS 1 differs in ``Header.seq``, CameraInfo's upper-case ``D K R P`` and leading '/' in frame ids
(the writers pass frame ids as the layout wants them)."""
from __future__ import annotations

import numpy as np
from rosbags.typesys.store import Typestore

from genie4d_core.io.calibration import camera_info_fields
from genie4d_core.io.images import encode_image
from genie4d_core.types import CameraModel, ImageFrame, ImuSample, PoseSample

UNKNOWN_COVARIANCE = np.zeros(9)
NO_ORIENTATION = np.array([-1.0] + [0.0] * 8)  # REP-145: orientation not provided


class MessageFactory:
    def __init__(self, store: Typestore, ros_version: int):
        self.store, self.ros1 = store, ros_version == 1
        self.T = store.types
        self._seq: dict[str, int] = {}

    def time(self, t_ns: int):
        sec, nsec = divmod(int(t_ns), 1_000_000_000)
        return self.T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec)

    def header(self, t_ns: int, frame_id: str, seq_key: str = ""):
        if self.ros1:
            seq = self._seq.get(seq_key, 0)
            self._seq[seq_key] = seq + 1
            return self.T["std_msgs/msg/Header"](seq=seq, stamp=self.time(t_ns), frame_id=frame_id)
        return self.T["std_msgs/msg/Header"](stamp=self.time(t_ns), frame_id=frame_id)

    def image(self, frame: ImageFrame, frame_id: str, topic: str):
        height, width, encoding, step, data = encode_image(frame.image, frame.encoding)
        return self.T["sensor_msgs/msg/Image"](header=self.header(frame.t_ns, frame_id, topic), height=height,
                                               width=width, encoding=encoding, is_bigendian=0, step=step, data=data)

    def camera_info(self, t_ns: int, cam: CameraModel, frame_id: str, topic: str):
        f = camera_info_fields(cam)
        roi = self.T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
        mats = {"D": f["d"], "K": f["k"], "R": f["r"], "P": f["p"]} if self.ros1 else \
            {"d": f["d"], "k": f["k"], "r": f["r"], "p": f["p"]}
        return self.T["sensor_msgs/msg/CameraInfo"](header=self.header(t_ns, frame_id, topic), height=f["height"],
                                                    width=f["width"], distortion_model=f["distortion_model"],
                                                    binning_x=0, binning_y=0, roi=roi, **mats)

    def vector3(self, v):
        return self.T["geometry_msgs/msg/Vector3"](x=float(v[0]), y=float(v[1]), z=float(v[2]))

    def quaternion(self, q_xyzw):
        return self.T["geometry_msgs/msg/Quaternion"](x=float(q_xyzw[0]), y=float(q_xyzw[1]), z=float(q_xyzw[2]),
                                                      w=float(q_xyzw[3]))

    def imu(self, s: ImuSample, frame_id: str, topic: str, gyro_covariance: np.ndarray | None = None):
        no_gyro = bool(np.isnan(s.gyro_radps).all())  # accelerometer-only IMU: REP-145 says so with -1
        gyro = np.zeros(3) if no_gyro else s.gyro_radps  # a partly non-finite reading is written as it came
        gyro_cov = NO_ORIENTATION if no_gyro else (UNKNOWN_COVARIANCE if gyro_covariance is None else gyro_covariance)
        return self.T["sensor_msgs/msg/Imu"](
            header=self.header(s.t_ns, frame_id, topic), orientation=self.quaternion([0.0, 0.0, 0.0, 1.0]),
            orientation_covariance=NO_ORIENTATION.copy(), angular_velocity=self.vector3(gyro),
            angular_velocity_covariance=np.asarray(gyro_cov, float).copy(),
            linear_acceleration=self.vector3(s.accel_mps2), linear_acceleration_covariance=UNKNOWN_COVARIANCE.copy())

    def transform_stamped(self, p: PoseSample, parent: str, child: str, topic: str):
        tf = self.T["geometry_msgs/msg/Transform"](translation=self.vector3(p.p_parent_m),
                                                   rotation=self.quaternion(p.quat_xyzw))
        return self.T["geometry_msgs/msg/TransformStamped"](header=self.header(p.t_ns, parent, topic),
                                                           child_frame_id=child, transform=tf)

    def pose_stamped(self, p: PoseSample, frame_id: str, topic: str):
        point = self.T["geometry_msgs/msg/Point"](x=float(p.p_parent_m[0]), y=float(p.p_parent_m[1]),
                                                 z=float(p.p_parent_m[2]))
        pose = self.T["geometry_msgs/msg/Pose"](position=point, orientation=self.quaternion(p.quat_xyzw))
        return self.T["geometry_msgs/msg/PoseStamped"](header=self.header(p.t_ns, frame_id, topic), pose=pose)

    def tf_message(self, transforms: list, msgtype: str):
        return self.T[msgtype](transforms=transforms)

    def serialize(self, msg, msgtype: str) -> bytes:
        return bytes(self.store.serialize_ros1(msg, msgtype) if self.ros1 else self.store.serialize_cdr(msg, msgtype))
