"""``semantic4d`` node: semantically labelled 4D points from keyframes (genie4d_core.semantic4d.infer).

Subscribes ``genie4d/keyframe`` (genie4d_msgs/Keyframe: image, optional depth, camera_info, ``T_odom_camera``).
Publishes ``genie4d/points4d`` (sensor_msgs/PointCloud2, frame ``odom``, fields ``x y z t track_id label confidence
rgb``: see ``POINTS4D_DTYPE`` in genie4d_core.semantic4d.infer — x y z float32 [m], t float32 [s] relative to the
header stamp (the newest keyframe's stamp; <= 0), track_id uint32, label uint8 class id, confidence float32 label
probability, rgb float32 packed 0x00RRGGBB), ``genie4d/labels`` (std_msgs/String, JSON
``{"field": "label", "labels": [{"id": 0, "name": "sky"}, ...]}``, transient local = latched) and ``/diagnostics``.

Inference runs on a worker thread behind a bounded queue (``queue_size``, default 1): when it is full the OLDEST
waiting keyframe is dropped (counted, logged), so the executor never blocks, a node that falls behind works on the
newest keyframe, and a slow machine gets fewer points4d, never none. The whole process lowers its CPU priority first
(``nice``, default 5, applied before torch is imported) so that the odometry process wins the CPU over the 4D
inference. Readiness and counters go to ``genie4d/node_state`` (:mod:`genie4d_ros.health`): ``loading`` before
torch is imported, ``ready`` once the models are loaded.
"""
from __future__ import annotations

import json
import os
import sys
import threading

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from genie4d_msgs.msg import Keyframe
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import String

from genie4d_core.config import Semantic4DSettings
from genie4d_core.errors import Genie4DError
from genie4d_core.geometry import make_T, quat_xyzw_to_matrix
from genie4d_ros import conversions as conv
from genie4d_ros.health import HealthCounts, NodeHealth
from genie4d_ros.inbox import DropOldestInbox
from genie4d_ros.nodes._main import run_node, stopped_by_shutdown
from genie4d_ros.params import declare_settings


def keyframe_to_input(msg: Keyframe):
    """genie4d_msgs/Keyframe -> infer.KeyframeInput. Raises Genie4DError (bad image / intrinsics) or ValueError."""
    from genie4d_core.semantic4d.infer import KeyframeError, KeyframeInput

    frame = conv.msg_to_image(msg.image, "cam0", "genie4d/keyframe")
    img = frame.image
    if img.dtype == np.uint16:  # mono16: keep the high byte
        img = (img >> 8).astype(np.uint8)
    if img.ndim == 3 and img.shape[2] == 4:
        img = np.ascontiguousarray(img[:, :, :3])
    if img.dtype != np.uint8:
        raise KeyframeError(f"keyframe image encoding {frame.encoding} is not an 8-bit colour/mono image")
    depth = None
    if msg.depth.width > 0 and msg.depth.height > 0:
        d = conv.msg_to_image(msg.depth, "depth", "genie4d/keyframe depth")
        depth = d.image.astype(np.float32) * (1e-3 if d.encoding == "16UC1" else 1.0)
    K = np.asarray(msg.camera_info.k, float).reshape(3, 3)
    if msg.camera_info.width and (msg.camera_info.width, msg.camera_info.height) != (img.shape[1], img.shape[0]):
        raise KeyframeError(f"camera_info is {msg.camera_info.width}x{msg.camera_info.height} but the image is "
                            f"{img.shape[1]}x{img.shape[0]}")
    p, q = msg.pose.pose.position, msg.pose.pose.orientation
    quat = np.array([q.x, q.y, q.z, q.w], float)
    if not np.isfinite(quat).all() or abs(np.linalg.norm(quat) - 1.0) > 1e-3:
        raise KeyframeError(f"keyframe {msg.keyframe_id}: pose orientation is not a unit quaternion")
    T = make_T(quat_xyzw_to_matrix(quat), np.array([p.x, p.y, p.z], float))
    return KeyframeInput(conv.ns_from_time(msg.header.stamp), int(msg.keyframe_id), img, K, T, depth)


def lower_priority(increment: int, logger) -> int:
    """Add ``increment`` to this process's niceness (POSIX); returns the new niceness (a warning if refused)."""
    try:
        niceness = os.nice(increment) if increment else os.nice(0)
    except (AttributeError, OSError) as exc:
        logger.warning(f"cannot lower the process priority: {exc}")
        return 0
    _lower_autogroup(niceness, logger)
    return niceness


def _lower_autogroup(niceness: int, logger) -> None:
    """With Linux autogroup scheduling, CPU time is shared between sessions first, so a process's own niceness does not
    yield to processes of other sessions (the launcher starts every node in a session of its own). When this process
    leads its session, give the session's autogroup the same niceness; otherwise leave it (it is the caller's group)."""
    group = "/proc/self/autogroup"
    if not niceness or not os.path.exists(group) or os.getsid(0) != os.getpid():
        return
    try:
        with open(group, "w") as fh:
            fh.write(str(niceness))
    except OSError as exc:
        logger.warning(f"cannot lower the autogroup priority: {exc}")


class Semantic4DNode(Node):
    def __init__(self, **kwargs):
        super().__init__("semantic4d", **kwargs)

        cfg = self.settings = declare_settings(self, Semantic4DSettings)  # cheap: no torch yet
        self.niceness = lower_priority(cfg.nice, self.get_logger())
        # Subscribe BEFORE importing torch and loading the models (a few seconds): keyframes published meanwhile wait
        # in the reliable reader's history (depth 5) instead of being lost at start-up.
        self.counts = {"keyframes": 0, "bad_keyframes": 0, "dropped_queue_full": 0, "published": 0, "points": 0,
                       "inference_errors": 0}
        self.last: dict = {}
        self._lock = threading.Lock()
        self._inbox: DropOldestInbox = DropOldestInbox(cfg.queue_size)
        self._stop = threading.Event()
        self.health = NodeHealth(self, self._health)  # 'loading' now, before torch
        self.create_subscription(Keyframe, "genie4d/keyframe", self.on_keyframe,
                                 QoSProfile(depth=5, reliability=ReliabilityPolicy.RELIABLE))

        from genie4d_core.semantic4d.infer import Semantic4DRunner

        self.odom_frame = cfg.odom_frame
        self.runner = Semantic4DRunner(cfg)  # the settings are a RunnerConfig; ConfigError -> exit 2
        where = (f"({cfg.onnx_dir or 'graphs exported to the cache at the first keyframe of each size'})"
                 if cfg.backend == "onnxruntime" else f"on {self.runner.device}")
        self.get_logger().info(f"semantic4d ready: backend {cfg.backend} {where}; {self.runner.refiner_status}; "
                               f"labels {', '.join(self.runner.label_names)}")
        latched = QoSProfile(depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL,
                             reliability=ReliabilityPolicy.RELIABLE)
        self.pub_points = self.create_publisher(PointCloud2, "genie4d/points4d",
                                                QoSProfile(depth=5, reliability=ReliabilityPolicy.RELIABLE))
        self.pub_labels = self.create_publisher(String, "genie4d/labels", latched)
        self.pub_diag = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self.pub_labels.publish(String(data=json.dumps(
            {"field": "label", "labels": [{"id": i, "name": n} for i, n in enumerate(self.runner.label_names)]})))
        self.create_timer(1.0, self.publish_diagnostics)
        self._worker = threading.Thread(target=self._work, name="semantic4d-infer", daemon=True)
        self._worker.start()
        self.health.ready()

    def _health(self) -> HealthCounts:
        with self._lock:
            c = self.counts
            return HealthCounts(c["keyframes"], c["published"],
                                c["bad_keyframes"] + c["dropped_queue_full"] + c["inference_errors"],
                                self._inbox.pending)

    def _count(self, key: str, n: int = 1) -> None:
        with self._lock:
            self.counts[key] += n

    def on_keyframe(self, msg: Keyframe) -> None:
        self._count("keyframes")
        try:
            kf = keyframe_to_input(msg)
        except (Genie4DError, ValueError) as exc:
            self._count("bad_keyframes")
            self.get_logger().warning(f"dropped keyframe {msg.keyframe_id}: {exc}", throttle_duration_sec=5.0)
            return
        old = self._inbox.put(kf)
        if old is not None:
            self._count("dropped_queue_full")
            self.get_logger().warning(f"inference busy: dropped keyframe {old.keyframe_id} (queue full, "
                                      f"{self.counts['dropped_queue_full']} so far)", throttle_duration_sec=5.0)

    def _work(self) -> None:
        while not self._stop.is_set():
            kf = self._inbox.get(timeout_s=0.2)
            if kf is None:
                continue
            try:
                self._infer(kf)
            finally:
                self._inbox.done()

    def _infer(self, kf) -> None:
        from genie4d_core.semantic4d.infer import KeyframeError

        try:
            res = self.runner.process(kf)
        except KeyframeError as exc:
            self._count("bad_keyframes")
            self.get_logger().warning(f"dropped keyframe {kf.keyframe_id}: {exc}", throttle_duration_sec=5.0)
            return
        except Exception as exc:  # a failed inference must not kill the node
            self._count("inference_errors")
            self.get_logger().error(f"inference failed on keyframe {kf.keyframe_id}: {type(exc).__name__}: "
                                    f"{exc}", throttle_duration_sec=5.0)
            return
        if self._stop.is_set():
            return
        try:
            self.pub_points.publish(conv.structured_to_cloud(res.to_structured(), self.odom_frame, res.t_ns))
        except Exception as exc:
            if stopped_by_shutdown(self, exc):
                return
            raise
        with self._lock:
            self.counts["published"] += 1
            self.counts["points"] += len(res)
            self.last = {"scale": round(res.scale, 4), "scale_source": res.scale_source,
                         "infer_ms": round(res.infer_ms, 1), "reference_id": res.reference_id,
                         "points_last": len(res)}

    def publish_diagnostics(self) -> None:
        with self._lock:
            values = {**self.counts, **self.last, "queued": len(self._inbox), "niceness": self.niceness,
                      **{f"runner_{k}": v for k, v in self.runner.counts.items()},
                      "refiner": self.runner.refiner_status}
        status = DiagnosticStatus(name="genie4d/semantic4d", hardware_id="semantic4d")
        if values["published"] == 0:
            status.level, status.message = DiagnosticStatus.WARN, "waiting for keyframes"
        elif values["dropped_queue_full"] or values["inference_errors"]:
            status.level, status.message = DiagnosticStatus.WARN, "running; keyframes dropped (see counts)"
        else:
            status.level, status.message = DiagnosticStatus.OK, "running"
        status.values = [KeyValue(key=k, value=str(v)) for k, v in values.items()]
        msg = DiagnosticArray(status=[status])
        msg.header.stamp = self.get_clock().now().to_msg()
        self.pub_diag.publish(msg)

    def close(self) -> None:
        self._stop.set()
        self._inbox.close()
        self._worker.join(timeout=1.0)  # an inference in flight is abandoned (daemon thread): stop within 2 s


def main(argv: list[str] | None = None) -> int:
    return run_node("semantic4d", Semantic4DNode, argv)


if __name__ == "__main__":
    sys.exit(main())
