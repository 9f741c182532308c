"""``ingest`` node: replays any recording genie4d reads (EuRoC/TUM bags and folders, rosbag2, MCAP) as ROS 2 topics.

Publishes ``camera/image_raw`` + ``camera/camera_info``, ``camera/depth/image_raw`` (when the source has depth),
``ground_truth/transform`` (TransformStamped ``<parent> -> <child>_gt``, when the source has ground truth),
``imu/data_raw`` (REP-145 covariances), ``/clock`` (for ``use_sim_time`` consumers), ``/tf_static`` with the sensor
mounts (``base_link -> imu_link``: identity, the body is the IMU; ``imu_link -> <camera frame>`` from calibration)
and ``/diagnostics``. Pacing: ``rate`` x real time from the source stamps. Backpressure: IMU samples are published
by the replay thread itself; images go through a bounded queue to a second thread, and when it falls behind the
oldest queued image is dropped (counted) — the IMU is never held behind images.

Readiness: with ``wait_for_ready_nodes`` (``genie4d run`` and ``genie4d launch`` set it to the graph's nodes) a
recording is replayed only once each named node reports ``ready`` on ``genie4d/node_state``; a node that is not ready
after ``ready_timeout_s`` stops the node with exit status 2 and an error naming it. After the replay it waits (up to
``drain_timeout_s``) until those nodes have processed what they received, then exits.

Source ``capture`` runs the live capture server instead (:mod:`genie4d_ros.capture_server`): phones (web client on
``/``) and desktop clients (``genie4d capture``) stream over WebSocket (``/ws``, ``docs/capture_protocol.md``); the
same topics are published, CameraInfo from the locked intrinsics of each session's hello, stamps on the host clock
(``capture_stamps:=host``, aligned device->host) or the device's own (``device``). Private by default: binds
127.0.0.1, needs the pairing token it prints, records nothing unless ``capture_record_dir`` is set.

Parameters (declared from :class:`genie4d_core.config.IngestSettings`, with descriptions and ranges): ``source``
(``bag`` | ``camera`` | ``capture``), ``path`` (camera: ``/dev/videoN`` or a video file; images only, intrinsics
from ``camera_calibration`` or an assumed pinhole of ``camera_hfov_deg``), ``rate`` (> 0), ``loop`` (restart at
the end, stamps shifted forward so they keep increasing), ``start_offset_s``, ``publish_clock``,
``image_queue_depth``, ``exit_when_done``, frame names, and the ``capture_*`` parameters of the capture server.
"""
from __future__ import annotations

import queue
import sys
import threading
import time
from dataclasses import replace

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import TransformStamped
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import CameraInfo, Image, Imu
from tf2_msgs.msg import TFMessage

from genie4d_core.config import IngestSettings
from genie4d_core.errors import Genie4DError
from genie4d_core.geometry import make_T, quat_xyzw_to_matrix
from genie4d_core.io import open_source
from genie4d_core.types import ImageFrame, ImuSample, PoseSample
from genie4d_ros import conversions as conv
from genie4d_ros.health import HealthCounts, NodeHealth, StateWatcher
from genie4d_ros.nodes._main import run_node, stopped_by_shutdown
from genie4d_ros.params import declare_settings

SOURCES = ("bag", "capture")


IMU_HISTORY = 2000
"""Writer history of imu/data_raw (10 s at 200 Hz): a reliable subscriber that stalls for a moment still gets every
sample (KEEP_LAST would otherwise overwrite what it has not acknowledged)."""


class IngestNode(Node):
    def __init__(self, **kwargs):
        super().__init__("ingest", **kwargs)
        # every parameter, its descriptor and range come from the one schema (genie4d_core.config.IngestSettings)
        self.settings = declare_settings(self, IngestSettings)
        g = self.get_parameter
        source_kind = self.settings.source  # one of SOURCES (the schema's choices)
        self.source_kind = source_kind
        self.base_frame, self.imu_frame = g("base_frame").value, g("imu_frame").value
        self.camera_frame = g("camera_frame").value
        if source_kind == "capture":
            self._init_capture()
            return
        path = g("path").value
        if not path:
            hint = " (a device such as /dev/video0, or a video file)" if source_kind == "camera" else ""
            raise Genie4DError(f"ingest: parameter 'path' is required for source '{source_kind}'{hint}")
        self.rate = float(g("rate").value)
        self.loop = bool(g("loop").value)
        self.start_offset_ns = int(float(g("start_offset_s").value) * 1e9)
        self.publish_clock = bool(g("publish_clock").value)
        self.exit_when_done = bool(g("exit_when_done").value)
        self.wait_for_subscribers = int(g("wait_for_subscribers").value)
        self.wait_timeout_s = float(g("wait_timeout_s").value)
        self.wait_for_recorded = [t.strip() for t in self.settings.wait_for_recorded_topics.split(",") if t.strip()]
        self.wait_for_ready = [n.strip() for n in self.settings.wait_for_ready_nodes.split(",") if n.strip()]
        self.failure: str | None = None  # set when the replay could not start (the node exits 2 with it)
        if source_kind == "camera":
            from genie4d_core.io.camera import is_device_spec, open_camera

            if is_device_spec(path) and (self.rate != 1.0 or self.loop or self.start_offset_ns):
                raise Genie4DError("ingest: a live camera device plays at rate 1.0, without loop or start_offset_s "
                                   "(those apply to recordings and video files)")
            self.source = open_camera(path, hfov_deg=self.settings.camera_hfov_deg,
                                      calibration=self.settings.camera_calibration or None)
        else:
            self.source = open_source(path)
        self.camera = self.source.cameras.get("cam0")
        self.get_logger().info(f"replaying {self.source.describe()}")

        reliable = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        self.pub_image = self.create_publisher(Image, "camera/image_raw", reliable)
        self.pub_info = self.create_publisher(CameraInfo, "camera/camera_info", reliable)
        self.pub_depth = self.create_publisher(Image, "camera/depth/image_raw", reliable)
        self.pub_imu = self.create_publisher(Imu, "imu/data_raw", QoSProfile(depth=IMU_HISTORY))
        self.pub_clock = self.create_publisher(Clock, "/clock", QoSProfile(depth=10))
        latched = QoSProfile(depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL,
                             reliability=ReliabilityPolicy.RELIABLE)
        self.pub_tf_static = self.create_publisher(TFMessage, "/tf_static", latched)
        self.pub_diag = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        # ground truth of the recording, on its own topic (never /tf: it must not become a second parent of the
        # body frame once odometry publishes odom -> base_link)
        self.pub_gt = self.create_publisher(TransformStamped, "ground_truth/transform", reliable)

        self.counts = {"images": 0, "depth": 0, "imu": 0, "ground_truth": 0, "images_dropped_backpressure": 0,
                       "loops": 0}
        self.done = threading.Event()
        self._stop = threading.Event()
        self._images: queue.Queue = queue.Queue(maxsize=int(g("image_queue_depth").value))
        self.states = StateWatcher(self) if self.wait_for_ready else None
        self.health = NodeHealth(self, self._health)
        self._publish_static_tf()
        self.create_timer(1.0, self._publish_diagnostics)
        self._image_thread = threading.Thread(target=self._image_worker, name="ingest-images", daemon=True)
        self._replay_thread = threading.Thread(target=self._replay, name="ingest-replay", daemon=True)
        self._image_thread.start()
        self._replay_thread.start()
        self.health.ready()

    def _health(self) -> HealthCounts:
        c = self.counts
        out = c["images"] + c["depth"] + c["imu"] + c["ground_truth"]
        dropped = c["images_dropped_backpressure"] + sum(self.source.skips.values())
        return HealthCounts(out + self._images.qsize() + dropped, out, dropped, self._images.qsize())

    def _init_capture(self) -> None:
        from genie4d_core.capture.server import CaptureServer
        from genie4d_ros.capture_server import RosCaptureSink, capture_config_from_params

        g = self.get_parameter
        self.exit_when_done = True
        self.exit_after_sessions = int(g("capture_exit_after_sessions").value)
        stamps = g("capture_stamps").value
        if stamps not in ("host", "device"):
            raise Genie4DError(f"ingest: capture_stamps must be 'host' or 'device', got {stamps!r}")
        config = capture_config_from_params(lambda name: g(name).value)
        reliable = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        self.pub_image = self.create_publisher(Image, "camera/image_raw", reliable)
        self.pub_info = self.create_publisher(CameraInfo, "camera/camera_info", reliable)
        self.pub_imu = self.create_publisher(Imu, "imu/data_raw", QoSProfile(depth=IMU_HISTORY))
        latched = QoSProfile(depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL,
                             reliability=ReliabilityPolicy.RELIABLE)
        self.pub_tf_static = self.create_publisher(TFMessage, "/tf_static", latched)
        self.pub_diag = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        pub_clock = None
        if stamps == "device" and bool(g("publish_clock").value):
            pub_clock = self.create_publisher(Clock, "/clock", QoSProfile(depth=10))
        self.counts = {"images": 0, "imu": 0, "sessions": 0}
        self.done = threading.Event()
        self._stop = threading.Event()
        self.capture_sink = RosCaptureSink(self, self.pub_image, self.pub_info, self.pub_imu, self.pub_tf_static,
                                           base_frame=self.base_frame, imu_frame=self.imu_frame,
                                           camera_frame=self.camera_frame, pub_clock=pub_clock)
        self.capture = CaptureServer(config, self.capture_sink, stamp_mode=stamps,
                                     imu_frame=self.imu_frame, camera_frame=self.camera_frame)
        self.capture.start()
        self.get_logger().info(f"capture server on {self.capture.ws_url}; pair with {self.capture.url}")
        self.create_timer(1.0, self._publish_diagnostics)
        self.create_timer(0.1, self._capture_session_ended)

    def _capture_session_ended(self) -> None:
        if self.exit_after_sessions and len(self.capture.finished) >= self.exit_after_sessions:
            self.done.set()

    # --- publishing --------------------------------------------------------------------------------------------
    def _publish_static_tf(self) -> None:
        stamp_ns = self.get_clock().now().nanoseconds
        transforms = [conv.matrix_to_transform(np.eye(4), self.base_frame, self.imu_frame, stamp_ns)]
        if self.camera is not None:
            transforms.append(conv.matrix_to_transform(np.asarray(self.camera.T_body_cam, float), self.imu_frame,
                                                       self.camera_frame, stamp_ns))
        self.pub_tf_static.publish(TFMessage(transforms=transforms))

    def _image_worker(self) -> None:
        while not self._stop.is_set():
            try:
                frame = self._images.get(timeout=0.1)
            except queue.Empty:
                continue
            if frame is None:
                return
            try:
                self._publish_image(frame)
            except Exception as exc:
                if stopped_by_shutdown(self, exc):
                    return
                raise

    def _publish_image(self, frame: ImageFrame) -> None:
        if frame.sensor == "depth":
            self.pub_depth.publish(conv.image_to_msg(frame, self.camera_frame))
            self.counts["depth"] += 1
        else:
            self.pub_image.publish(conv.image_to_msg(frame, self.camera_frame))
            if self.camera is not None:
                self.pub_info.publish(conv.camera_to_info(self.camera, frame.t_ns, self.camera_frame))
            self.counts["images"] += 1

    def _enqueue_image(self, frame: ImageFrame) -> None:
        while True:
            try:
                self._images.put_nowait(frame)
                return
            except queue.Full:
                try:
                    self._images.get_nowait()  # drop the oldest image, never the IMU
                    self.counts["images_dropped_backpressure"] += 1
                except queue.Empty:
                    pass

    def _not_recorded(self) -> list[str]:
        """Topics of ``wait_for_recorded_topics`` the recorder does not subscribe to yet."""
        return [t for t in self.wait_for_recorded
                if not any(i.node_name == "recorder" for i in self.get_subscriptions_info_by_topic(t))]

    def _wait_for_subscribers(self) -> None:
        deadline = time.monotonic() + self.wait_timeout_s
        while not self._stop.is_set() and time.monotonic() < deadline:
            if min(self.pub_imu.get_subscription_count(),
                   self.pub_image.get_subscription_count()) >= self.wait_for_subscribers and not self._not_recorded():
                return
            self._stop.wait(0.05)
        n = min(self.pub_imu.get_subscription_count(), self.pub_image.get_subscription_count())
        missing = self._not_recorded()
        self.get_logger().warning(f"replaying after {self.wait_timeout_s:.0f} s with {n} of "
                                  f"{self.wait_for_subscribers} subscribers"
                                  + (f"; the recorder does not record {', '.join(missing)} yet" if missing else ""))

    def _wait_until_ready(self) -> bool:
        """Wait until every node of wait_for_ready_nodes is ready; False (and ``failure`` set) on timeout."""
        t0 = time.monotonic()
        deadline = t0 + self.settings.ready_timeout_s
        while not self._stop.is_set():
            waiting = self.states.not_ready(self.wait_for_ready)
            if not waiting:
                self.get_logger().info(f"graph ready after {time.monotonic() - t0:.1f} s: "
                                       f"{', '.join(self.wait_for_ready)}")
                return True
            if time.monotonic() > deadline:
                self.failure = (f"not replaying: node(s) not ready after {self.settings.ready_timeout_s:.0f} s: "
                                + ", ".join(f"{n} ({st})" for n, st in waiting.items()))
                self.get_logger().error(self.failure)
                return False
            self._stop.wait(0.05)
        return False

    def _drain_graph(self) -> None:
        """After the replay: wait until the graph has processed what it received (bounded by drain_timeout_s)."""
        if self.states is None or self.settings.drain_timeout_s <= 0 or self._stop.is_set():
            return
        t0 = time.monotonic()
        names = [n for n in self.wait_for_ready if n != "recorder"]
        busy = names
        while not self._stop.is_set() and time.monotonic() - t0 < self.settings.drain_timeout_s:
            busy = self.states.busy(names, quiet_s=1.0)
            if not busy:
                self.get_logger().info(f"graph idle {time.monotonic() - t0:.1f} s after the replay")
                return
            self._stop.wait(0.1)
        if busy:
            self.get_logger().warning(f"still busy {self.settings.drain_timeout_s:.0f} s after the replay: "
                                      f"{', '.join(busy)}; exiting with their last inputs unprocessed")

    def _replay(self) -> None:
        shift_ns = 0
        if self.wait_for_ready and not self._wait_until_ready():
            self.done.set()
            return
        if self.wait_for_subscribers or self.wait_for_recorded:
            self._wait_for_subscribers()
        try:
            while not self._stop.is_set():
                t_first = t_last = None
                wall0 = time.monotonic()
                for sample in self.source:
                    if self._stop.is_set():
                        return
                    if t_first is None:
                        t_first = sample.t_ns
                    if sample.t_ns < t_first + self.start_offset_ns:
                        continue
                    t_first_play = t_first + self.start_offset_ns
                    due = wall0 + (sample.t_ns - t_first_play) * 1e-9 / self.rate
                    delay = due - time.monotonic()
                    if delay > 0:
                        self._stop.wait(delay)
                    t_ns = sample.t_ns + shift_ns
                    t_last = sample.t_ns
                    if isinstance(sample, ImuSample):
                        self.pub_imu.publish(conv.imu_to_msg(replace(sample, t_ns=t_ns), self.imu_frame))
                        self.counts["imu"] += 1
                        if self.publish_clock:
                            self.pub_clock.publish(Clock(clock=conv.time_from_ns(t_ns)))
                    elif isinstance(sample, ImageFrame) and sample.sensor in ("cam0", "depth"):
                        self._enqueue_image(replace(sample, t_ns=t_ns))
                    elif isinstance(sample, PoseSample) and np.isfinite(sample.quat_xyzw).all():
                        T = make_T(quat_xyzw_to_matrix(sample.quat_xyzw), sample.p_parent_m)
                        self.pub_gt.publish(conv.matrix_to_transform(T, sample.parent_frame,
                                                                     f"{sample.child_frame}_gt", t_ns))
                        self.counts["ground_truth"] += 1
                if not self.loop or t_first is None:
                    break
                shift_ns += (t_last - t_first) + 50_000_000  # next loop starts after the last stamp
                self.counts["loops"] += 1
                self.get_logger().info(f"replay loop {self.counts['loops']} finished, restarting")
        except Genie4DError as exc:
            self.get_logger().error(f"replay stopped: {exc}")
        except Exception as exc:
            if not stopped_by_shutdown(self, exc):
                raise
        finally:
            self._images.put(None)
            self._image_thread.join(timeout=5.0)
            self.get_logger().info(f"replay finished: {self.counts}, dropped input messages: "
                                   f"{dict(self.source.skips)}")
            self._drain_graph()
            self.done.set()

    def _publish_diagnostics(self) -> None:
        if self.source_kind == "capture":
            self._publish_capture_diagnostics()
            return
        status = DiagnosticStatus(level=DiagnosticStatus.OK, name="genie4d/ingest", hardware_id=str(self.source.path),
                                  message="replaying" if not self.done.is_set() else "finished")
        values = {**self.counts, **{f"input_dropped_{k}": v for k, v in self.source.skips.items()}}
        status.values = [KeyValue(key=k, value=str(v)) for k, v in values.items()]
        if self.counts["images_dropped_backpressure"] or self.source.skips:
            status.level = DiagnosticStatus.WARN
        msg = DiagnosticArray(status=[status])
        msg.header.stamp = self.get_clock().now().to_msg()
        self.pub_diag.publish(msg)

    def _publish_capture_diagnostics(self) -> None:
        active = {sid: s.snapshot() for sid, s in list(self.capture.sessions.items()) if s is not None}
        status = DiagnosticStatus(level=DiagnosticStatus.OK, name="genie4d/ingest", hardware_id=self.capture.ws_url,
                                  message=f"capture: {len(active)} session(s) streaming")
        values = {**self.counts, "sessions_ended": len(self.capture.finished),
                  **{f"rejected_{k}": v for k, v in self.capture.rejected.items()}}
        for sid, snap in active.items():
            values.update({f"{sid}.{k}": v for k, v in snap.items()})
            if sid in self.capture_sink.vision_only_sessions:
                values[f"{sid}.vision_only"] = True
        status.values = [KeyValue(key=k, value=str(v)) for k, v in values.items()]
        if any(snap.get("frames_dropped_backpressure") for snap in active.values()):
            status.level = DiagnosticStatus.WARN
        msg = DiagnosticArray(status=[status])
        msg.header.stamp = self.get_clock().now().to_msg()
        self.pub_diag.publish(msg)

    def close(self) -> None:
        self._stop.set()
        if self.source_kind == "capture":
            self.capture.stop()
            return
        self._replay_thread.join(timeout=5.0)
        self.source.close()



def _spin_until_done(node: IngestNode, executor) -> None:
    import rclpy

    executor.add_node(node)
    while rclpy.ok() and not (node.exit_when_done and node.done.is_set()):
        executor.spin_once(timeout_sec=0.1)
    if getattr(node, "failure", None):
        raise Genie4DError(node.failure)
    if node.done.is_set():
        node._publish_diagnostics()
        time.sleep(0.5)  # let reliable subscribers take the last messages


def main(argv: list[str] | None = None) -> int:
    return run_node("ingest", IngestNode, argv, spin=_spin_until_done)


if __name__ == "__main__":
    sys.exit(main())
