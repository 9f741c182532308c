"""``vigs_slam`` node: metric visual-inertial odometry (genie4d_core.slam.VioPipeline) on live topics.

Subscribes ``camera/image_raw``, ``camera/camera_info`` and ``imu/data_raw`` (sensor-data QoS: best effort, with
a deep IMU queue), and the camera mount from ``/tf_static`` (``imu_link -> <camera frame>``; identity with a
warning if none arrives within ``mount_timeout_s``). Publishes ``genie4d/odometry`` (nav_msgs/Odometry),
``genie4d/pose`` (PoseStamped), ``genie4d/path`` (Path), TF ``odom -> base_link`` stamped with the image stamp,
``genie4d/keyframe`` (genie4d_msgs/Keyframe with ``T_odom_camera``), optionally ``genie4d/odometry_imu`` at IMU
rate, and ``/diagnostics`` (status INITIALISING / TRACKING / LOST with its reason, counts). Services ``~/reset``
(std_srvs/Trigger) and ``~/save_map`` (genie4d_msgs/SaveMap: writes the trajectory and keyframe poses as TUM files
— the Gaussian map joins them when the mapping issue lands). An image is processed once IMU samples up to its
stamp have arrived (or after ``imu_wait_s``), so preintegration always spans the frame interval.
"""
from __future__ import annotations

import sys
import threading
from collections import deque
from pathlib import Path

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from genie4d_msgs.msg import Keyframe
from genie4d_msgs.srv import SaveMap
from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import Odometry
from nav_msgs.msg import Path as PathMsg
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from sensor_msgs.msg import CameraInfo, Image, Imu
from std_srvs.srv import Trigger
from tf2_msgs.msg import TFMessage

from genie4d_core.geometry import matrix_to_quat_xyzw
from genie4d_core.io.errors import SourceError
from genie4d_core.io.groundtruth import write_tum_trajectory
from genie4d_core.slam.vio import VioPipeline, outputs_to_pose_samples
from genie4d_core.types import ImuNoise, PoseSample
from genie4d_ros import conversions as conv
from genie4d_ros.nodes._main import run_node


def _pose_fields(msg_pose, T: np.ndarray) -> None:
    q = matrix_to_quat_xyzw(T[:3, :3])
    msg_pose.position.x, msg_pose.position.y, msg_pose.position.z = (float(x) for x in T[:3, 3])
    msg_pose.orientation.x, msg_pose.orientation.y, msg_pose.orientation.z, msg_pose.orientation.w = (
        float(x) for x in q)


class VigsSlamNode(Node):
    def __init__(self, **kwargs):
        super().__init__("vigs_slam", **kwargs)
        d = ParameterDescriptor
        self.declare_parameter("odom_frame", "odom", d(description="fixed frame of the odometry"))
        self.declare_parameter("base_frame", "base_link", d(description="body frame (the IMU frame)"))
        self.declare_parameter("imu_frame", "imu_link", d(description="IMU frame of the camera mount in /tf_static"))
        self.declare_parameter("gyro_noise_density", ImuNoise().gyro_noise_density, d(description="rad/s/sqrt(Hz)"))
        self.declare_parameter("gyro_random_walk", ImuNoise().gyro_random_walk, d(description="rad/s^2/sqrt(Hz)"))
        self.declare_parameter("accel_noise_density", ImuNoise().accel_noise_density, d(description="m/s^2/sqrt(Hz)"))
        self.declare_parameter("accel_random_walk", ImuNoise().accel_random_walk, d(description="m/s^3/sqrt(Hz)"))
        self.declare_parameter("imu_rate_hz", 200.0, d(description="IMU rate [Hz]"))
        self.declare_parameter("path_length", 2000, d(description="poses kept in genie4d/path"))
        self.declare_parameter("imu_rate_odometry", False, d(description="also publish genie4d/odometry_imu"))
        self.declare_parameter("imu_wait_s", 0.2, d(description="max wait for IMU covering an image [s]"))
        self.declare_parameter("mount_timeout_s", 3.0, d(description="wait for the camera mount on /tf_static [s]"))
        self.declare_parameter("trajectory_path", "", d(description="write the TUM trajectory here on shutdown"))
        g = lambda name: self.get_parameter(name).value  # noqa: E731
        self.odom_frame, self.base_frame, self.imu_frame = g("odom_frame"), g("base_frame"), g("imu_frame")
        self.imu_noise = ImuNoise(g("gyro_noise_density"), g("gyro_random_walk"), g("accel_noise_density"),
                                  g("accel_random_walk"), g("imu_rate_hz"))
        self.path_length, self.imu_wait_ns = int(g("path_length")), int(float(g("imu_wait_s")) * 1e9)
        self.imu_rate_odometry, self.mount_timeout_s = bool(g("imu_rate_odometry")), float(g("mount_timeout_s"))
        self.trajectory_path = g("trajectory_path")

        self.vio: VioPipeline | None = None
        self.info: CameraInfo | None = None
        self.mounts: dict[str, np.ndarray] = {}
        self.started_ns = self.get_clock().now().nanoseconds
        self.pending: deque = deque(maxlen=8)  # images waiting for IMU coverage
        self.early_imu: deque = deque(maxlen=4000)  # IMU before the VIO exists (no calibration yet)
        self.last_imu_ns = -1
        self.counts = {"images": 0, "imu": 0, "bad_images": 0, "keyframes": 0, "images_dropped_waiting": 0}
        self.keyframe_poses: list[PoseSample] = []
        self.path = PathMsg()
        self.path.header.frame_id = self.odom_frame
        self._lock = threading.Lock()

        imu_qos = QoSProfile(depth=1000, reliability=qos_profile_sensor_data.reliability)
        image_qos = QoSProfile(depth=10, reliability=qos_profile_sensor_data.reliability)
        self.create_subscription(Imu, "imu/data_raw", self.on_imu, imu_qos)
        self.create_subscription(Image, "camera/image_raw", self.on_image, image_qos)
        self.create_subscription(CameraInfo, "camera/camera_info", self.on_info, image_qos)
        self.create_subscription(TFMessage, "/tf_static", self.on_tf_static,
                                 QoSProfile(depth=10, durability=DurabilityPolicy.TRANSIENT_LOCAL,
                                            reliability=ReliabilityPolicy.RELIABLE))
        self.pub_odom = self.create_publisher(Odometry, "genie4d/odometry", 10)
        self.pub_odom_imu = self.create_publisher(Odometry, "genie4d/odometry_imu", 50)
        self.pub_pose = self.create_publisher(PoseStamped, "genie4d/pose", 10)
        self.pub_path = self.create_publisher(PathMsg, "genie4d/path", 2)
        self.pub_tf = self.create_publisher(TFMessage, "/tf", 50)
        self.pub_keyframe = self.create_publisher(Keyframe, "genie4d/keyframe", 5)
        self.pub_diag = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self.create_service(Trigger, "~/reset", self.on_reset)
        self.create_service(SaveMap, "~/save_map", self.on_save_map)
        self.create_timer(1.0, self.publish_diagnostics)

    # --- inputs --------------------------------------------------------------------------------------------------
    def on_tf_static(self, msg: TFMessage) -> None:
        for tf in msg.transforms:
            if tf.header.frame_id in (self.imu_frame, self.base_frame):
                self.mounts[tf.child_frame_id] = conv.transform_to_matrix(tf)

    def on_info(self, msg: CameraInfo) -> None:
        self.info = msg

    def _ensure_vio(self, frame_id: str) -> bool:
        if self.vio is not None:
            return True
        if self.info is None:
            return False
        T = self.mounts.get(frame_id)
        if T is None:
            waited_s = (self.get_clock().now().nanoseconds - self.started_ns) * 1e-9
            if waited_s < self.mount_timeout_s:
                return False
            self.get_logger().warning(f"no /tf_static mount for {frame_id!r}: assuming camera = IMU frame")
            T = np.eye(4)
        camera = conv.info_to_camera(self.info, "cam0", T)
        self.vio = VioPipeline(camera, self.imu_noise)
        mount = "found" if frame_id in self.mounts else "assumed"
        self.get_logger().info(f"VIO started: {camera.width}x{camera.height} f={camera.fx:.1f} "
                               f"{camera.distortion_model}, mount of {frame_id!r} {mount}")
        for sample in self.early_imu:  # what arrived before the calibration did
            self.vio.add_imu(sample)
        self.early_imu.clear()
        return True

    def on_imu(self, msg: Imu) -> None:
        sample = conv.msg_to_imu(msg)
        with self._lock:
            self.counts["imu"] += 1
            if self.vio is not None:
                self.vio.add_imu(sample)
                if self.imu_rate_odometry:
                    T = self.vio.predict(sample.t_ns)
                    if T is not None:
                        self.pub_odom_imu.publish(self._odometry(sample.t_ns, T, None))
            else:
                self.early_imu.append(sample)
            self.last_imu_ns = max(self.last_imu_ns, sample.t_ns)
            self._drain()

    def on_image(self, msg: Image) -> None:
        try:
            frame = conv.msg_to_image(msg, "cam0", "camera/image_raw", self.counts["images"])
        except SourceError as exc:
            self.counts["bad_images"] += 1
            self.get_logger().warning(f"dropped image: {exc}", throttle_duration_sec=5.0)
            return
        with self._lock:
            self.counts["images"] += 1
            if len(self.pending) == self.pending.maxlen:
                self.counts["images_dropped_waiting"] += 1
            self.pending.append(frame)
            self._drain()

    def _drain(self) -> None:
        """Process queued images once the IMU covers their stamp, or once a newer image is imu_wait_s younger
        (the IMU stalled: the VIO bridges the gap itself)."""
        while self.pending:
            frame = self.pending[0]
            covered = self.last_imu_ns >= frame.t_ns
            if not covered and self.pending[-1].t_ns - frame.t_ns < self.imu_wait_ns:
                return
            self.pending.popleft()
            if not self._ensure_vio(frame.frame_id):
                continue
            out = self.vio.add_image(frame)
            if out is not None:
                self._publish(out, frame)

    # --- outputs -------------------------------------------------------------------------------------------------
    def _odometry(self, t_ns: int, T: np.ndarray, out) -> Odometry:
        odom = Odometry(child_frame_id=self.base_frame)
        odom.header.stamp = conv.time_from_ns(t_ns)
        odom.header.frame_id = self.odom_frame
        _pose_fields(odom.pose.pose, T)
        if out is not None and out.v_world_mps is not None:
            v_body = T[:3, :3].T @ out.v_world_mps  # Odometry twist is in the child frame
            odom.twist.twist.linear.x, odom.twist.twist.linear.y, odom.twist.twist.linear.z = (float(x) for x in v_body)
        if out is not None and out.covariance is not None:
            odom.pose.covariance = np.asarray(out.covariance, float).reshape(-1).tolist()
        return odom

    def _publish(self, out, frame) -> None:
        if out.T_world_body is None:
            return
        T = np.asarray(out.T_world_body, float)
        odom = self._odometry(out.t_ns, T, out)
        self.pub_odom.publish(odom)
        pose = PoseStamped()
        pose.header = odom.header
        pose.pose = odom.pose.pose
        self.pub_pose.publish(pose)
        self.path.header.stamp = odom.header.stamp
        self.path.poses.append(pose)
        if len(self.path.poses) > self.path_length:
            del self.path.poses[: len(self.path.poses) - self.path_length]
        self.pub_path.publish(self.path)
        self.pub_tf.publish(TFMessage(transforms=[conv.matrix_to_transform(T, self.odom_frame, self.base_frame,
                                                                           out.t_ns)]))
        if out.is_keyframe:
            T_odom_cam = T @ np.asarray(self.vio.camera.T_body_cam, float)
            kf = Keyframe(keyframe_id=self.counts["keyframes"])
            kf.header = odom.header
            kf.image = conv.image_to_msg(frame)
            kf.camera_info = conv.camera_to_info(self.vio.camera, out.t_ns, frame.frame_id)
            kf.pose.header = odom.header
            _pose_fields(kf.pose.pose, T_odom_cam)
            self.pub_keyframe.publish(kf)
            self.keyframe_poses.append(PoseSample(out.t_ns, T_odom_cam[:3, 3], matrix_to_quat_xyzw(T_odom_cam[:3, :3]),
                                                  self.odom_frame, frame.frame_id))
            self.counts["keyframes"] += 1

    def publish_diagnostics(self) -> None:
        status = DiagnosticStatus(name="genie4d/vigs_slam", hardware_id="vio")
        if self.vio is None:
            status.level, status.message = DiagnosticStatus.WARN, "waiting for camera_info, /tf_static and images"
            values = dict(self.counts)
        else:
            st = self.vio.status
            status.level = {"TRACKING": DiagnosticStatus.OK, "INITIALISING": DiagnosticStatus.WARN}.get(
                st.value, DiagnosticStatus.ERROR)
            last = self.vio.outputs[-1] if self.vio.outputs else None
            status.message = f"{st.value}: {last.reason}" if last is not None else st.value
            values = {**self.counts, **{f"vio_{k}": v for k, v in self.vio.counts.items()},
                      "segments": len(self.vio.segment_log)}
        status.values = [KeyValue(key=k, value=str(v)) for k, v in values.items()]
        msg = DiagnosticArray(status=[status])
        msg.header.stamp = self.get_clock().now().to_msg()
        self.pub_diag.publish(msg)

    # --- services ------------------------------------------------------------------------------------------------
    def on_reset(self, request, response):
        with self._lock:
            if self.vio is not None:
                self.vio.reset()
            self.path.poses.clear()
            self.keyframe_poses.clear()
        self.get_logger().info("reset: re-initialising")
        response.success, response.message = True, "VIO reset; re-initialising"
        return response

    def save(self, path: Path) -> Path:
        """Write ``<path>`` (TUM trajectory of the body) and ``<path stem>_keyframes.txt`` (keyframe camera poses)."""
        with self._lock:
            outputs = list(self.vio.outputs) if self.vio is not None else []
            keyframes = list(self.keyframe_poses)
        write_tum_trajectory(path, outputs_to_pose_samples(outputs))
        write_tum_trajectory(path.with_name(path.stem + "_keyframes.txt"), keyframes)
        return path

    def on_save_map(self, request, response):
        target = Path(request.path or self.trajectory_path or "genie4d_map.txt")
        try:
            response.saved_path = str(self.save(target))
            response.success, response.message = True, "trajectory and keyframe poses (no Gaussian map yet)"
        except OSError as exc:
            response.success, response.message = False, f"cannot write {target}: {exc.strerror or exc}"
        return response

    def close(self) -> None:
        if self.trajectory_path and self.vio is not None:
            try:
                self.save(Path(self.trajectory_path))
                self.get_logger().info(f"trajectory written to {self.trajectory_path}")
            except OSError as exc:
                self.get_logger().error(f"cannot write {self.trajectory_path}: {exc}")


def main(argv: list[str] | None = None) -> int:
    return run_node("vigs_slam", VigsSlamNode, argv)


if __name__ == "__main__":
    sys.exit(main())
