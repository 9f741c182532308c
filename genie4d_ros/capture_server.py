"""The ROS side of live capture: a :class:`~genie4d_core.capture.session.CaptureSink` that publishes what the
capture server receives exactly as the ``ingest`` node publishes a replay (``camera/image_raw``,
``camera/camera_info`` from the locked intrinsics, ``imu/data_raw``, ``/tf_static`` with the camera mount).

The ``ingest`` node owns the publishers (``source:=capture``); this module holds the sink, the mapping from ROS
parameters to :class:`~genie4d_core.capture.config.CaptureConfig` and the location of the web client.
"""
from __future__ import annotations

import threading
from pathlib import Path

import numpy as np
from tf2_msgs.msg import TFMessage

from genie4d_core.capture.config import CaptureConfig, RecordingConfig, RetentionPolicy, TlsConfig
from genie4d_core.capture.session import SessionInfo
from genie4d_core.types import ImageFrame, ImuSample
from genie4d_ros import conversions as conv


def web_client_dir() -> Path:
    """The phone web client shipped with the capture server (``genie4d_core/capture/web``)."""
    from genie4d_core.capture import WEB_CLIENT_DIR

    return WEB_CLIENT_DIR


class RosCaptureSink:
    """Publishes every session's data on the node's publishers; counts into ``node.counts``."""

    def __init__(self, node, pub_image, pub_info, pub_imu, pub_tf_static, *, base_frame: str = "base_link",
                 imu_frame: str = "imu_link", camera_frame: str = "camera_optical_frame", pub_clock=None):
        self.node = node
        self.pub_image, self.pub_info, self.pub_imu, self.pub_tf_static = pub_image, pub_info, pub_imu, pub_tf_static
        self.pub_clock = pub_clock
        self.base_frame, self.imu_frame, self.camera_frame = base_frame, imu_frame, camera_frame
        self.counts = node.counts
        self._lock = threading.Lock()
        self.vision_only_sessions: set[str] = set()

    def session_started(self, info: SessionInfo) -> None:
        stamp_ns = self.node.get_clock().now().nanoseconds
        transforms = [conv.matrix_to_transform(np.eye(4), self.base_frame, self.imu_frame, stamp_ns),
                      conv.matrix_to_transform(np.asarray(info.camera.T_body_cam, float), self.imu_frame,
                                               self.camera_frame, stamp_ns)]
        self.pub_tf_static.publish(TFMessage(transforms=transforms))
        with self._lock:
            self.counts["sessions"] += 1
            if info.vision_only:
                self.vision_only_sessions.add(info.session_id)
        mode = "vision-only (no IMU)" if info.vision_only else f"IMU {info.imu_rate_hz:.0f} Hz"
        self.node.get_logger().info(f"capture session {info.session_id} from {info.peer}: {info.device}, "
                                    f"{info.camera.width}x{info.camera.height}, {mode}")

    def imu(self, info: SessionInfo, samples: list[ImuSample]) -> None:
        for s in samples:
            self.pub_imu.publish(conv.imu_to_msg(s, self.imu_frame))
        if self.pub_clock is not None and samples:
            from rosgraph_msgs.msg import Clock

            self.pub_clock.publish(Clock(clock=conv.time_from_ns(samples[-1].t_ns)))
        with self._lock:
            self.counts["imu"] += len(samples)

    def frame(self, info: SessionInfo, frame: ImageFrame) -> None:
        self.pub_image.publish(conv.image_to_msg(frame, self.camera_frame))
        self.pub_info.publish(conv.camera_to_info(info.camera, frame.t_ns, self.camera_frame))
        with self._lock:
            self.counts["images"] += 1

    def session_ended(self, info: SessionInfo, counters: dict[str, int]) -> None:
        with self._lock:
            self.vision_only_sessions.discard(info.session_id)
            for k in ("frames_dropped_backpressure", "frames_dropped_out_of_order", "frames_dropped_duplicate",
                      "imu_dropped_out_of_order", "imu_dropped_duplicate", "messages_rejected"):
                key = f"capture_{k}"
                self.counts[key] = self.counts.get(key, 0) + counters.get(k, 0)
        self.node.get_logger().info(f"capture session {info.session_id} ended: {counters}")


def capture_config_from_params(get) -> CaptureConfig:
    """``get(name)`` -> parameter value (``capture_*`` parameters of the ingest node)."""
    token = get("capture_token") or None
    tls = None
    if get("capture_tls"):
        cert, key = get("capture_cert"), get("capture_key")
        if not cert or not key:
            from genie4d_core.capture.tls import generate_self_signed_cert

            out = Path(get("capture_tls_dir") or "out/capture_tls")
            hosts = sorted({"localhost", "127.0.0.1", get("capture_host")})
            cert, key = generate_self_signed_cert(out / "cert.pem", out / "key.pem", hosts)
        tls = TlsConfig(Path(cert), Path(key))
    record_dir = get("capture_record_dir") or None
    max_age = float(get("capture_retention_max_age_s"))
    max_bytes = int(get("capture_retention_max_bytes"))
    recording = RecordingConfig(Path(record_dir) if record_dir else None,
                                RetentionPolicy(max_age if max_age > 0 else None, max_bytes if max_bytes > 0 else None))
    return CaptureConfig(host=get("capture_host"), port=int(get("capture_port")), token=token, tls=tls,
                         max_sessions=int(get("capture_max_sessions")),
                         max_frame_bytes=int(get("capture_max_frame_bytes")),
                         frame_queue_depth=int(get("image_queue_depth")), blur_faces=bool(get("capture_blur_faces")),
                         recording=recording, static_dir=web_client_dir())
