"""``vigs_slam`` node: metric visual-inertial odometry (genie4d_core.slam.VioPipeline) on live topics.

Subscribes ``camera/image_raw``, ``camera/camera_info`` and ``imu/data_raw`` (sensor-data QoS: best effort, with
a deep IMU queue), and the camera mount from ``/tf_static`` (``imu_link -> <camera frame>``; identity with a
warning if none has arrived ``mount_timeout_s`` after the first image — counted from the first image, not from the
node's start, so a slow start of the graph does not turn a late but present mount into a wrong one).
Publishes ``genie4d/odometry`` (nav_msgs/Odometry),
``genie4d/pose`` (PoseStamped), ``genie4d/path`` (Path), TF ``odom -> base_link`` stamped with the image stamp,
``genie4d/keyframe`` (genie4d_msgs/Keyframe with ``T_odom_camera``), optionally ``genie4d/odometry_imu`` at IMU
rate, and ``/diagnostics`` (status INITIALISING / TRACKING / LOST with its reason, counts). Services ``~/reset``
(std_srvs/Trigger) and ``~/save_map`` (genie4d_msgs/SaveMap: writes the trajectory and keyframe poses as TUM files,
and ``<stem>.ply`` — the Gaussian map in the 3DGS layout — when a map exists). An image is processed once IMU samples
up to its stamp have arrived (or once images kept coming for ``imu_wait_s`` without IMU: a stall), so
preintegration always spans the frame interval.
The subscription callbacks only convert and queue; a worker thread runs the VIO, so IMU samples never wait in the
DDS reader queue behind a slow frame. When the VIO falls behind, the queued images are thinned (the one whose
neighbours are closest in time is dropped, and counted: :mod:`genie4d_core.slam.backlog`), so a busy machine
lowers the frame rate instead of cutting the tracks with long pauses.

Parameters are declared from :class:`genie4d_core.config.VigsSlamSettings` (descriptions, units, ranges).

Odometry covariance (``odometry_covariance``): :class:`genie4d_core.slam.covariance.OdometryCovariance` — the
smoother's marginals every ``covariance_keyframe_stride``-th keyframe, taken right after that keyframe's odometry is
published (never on a pose's path), IMU-propagated to every image stamp; nav_msgs convention (pose over x y z
rot_x rot_y rot_z in ``odom_frame``, twist in ``base_frame``). Unknown -> -1 on the diagonal
(:data:`genie4d_ros.conversions.UNKNOWN_ODOMETRY_COVARIANCE`).

Gaussian map (``map.*``): every ``map.keyframe_stride``-th keyframe with ``map.min_landmarks`` VIO landmarks in view
goes into a bounded queue (oldest dropped and counted: odometry never waits); a thread feeds it to a niced child
process (its own interpreter: the mapping never holds the VIO's GIL) that runs the core mapping pipeline
(:mod:`genie4d_core.slam.mapping`, depth from the dense BA or the landmarks, ``map.depth``), then refines the map
in its idle time under SCHED_IDLE (``map.background_iters_per_keyframe``). ``genie4d/map``
(PointCloud2, frame ``odom_frame``, transient local) is republished every ``map.publish_period_s`` when it changed.
Loop closure (``loop_closure.*``, off by default): every keyframe with its landmarks goes to a niced child
process (:mod:`genie4d_ros.loop_worker`, behind a bounded drop-oldest queue) running
:class:`genie4d_core.slam.loop.LoopCloser`; the
correction is published as TF ``map -> odom`` beside every ``odom -> base_link`` (REP-105: the odometry, the
keyframes, the Gaussian map and points4d stay in ``odom``, continuous), the corrected keyframes as
``genie4d/map_path`` (Path in ``map``, transient local) and each accepted loop on ``genie4d/loop_closures``
(DiagnosticArray); counts in ``/diagnostics``. After a lost segment the new one is matched to the map without
guidance and re-joins it; ``~/save_map`` also writes the place map (``<stem>_places/``), and
``loop_closure.map_path`` localises a new run in a saved one.
Readiness and counters go to ``genie4d/node_state`` (:mod:`genie4d_ros.health`).
"""
from __future__ import annotations

import sys
import threading
import time
from collections import deque
from pathlib import Path

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from genie4d_msgs.msg import Keyframe
from genie4d_msgs.srv import SaveMap
from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import Odometry
from nav_msgs.msg import Path as PathMsg
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from sensor_msgs.msg import CameraInfo, Image, Imu, PointCloud2
from std_srvs.srv import Trigger
from tf2_msgs.msg import TFMessage

from genie4d_core.config import MapSettings, VigsSlamSettings
from genie4d_core.errors import Genie4DError
from genie4d_core.geometry import matrix_to_quat_xyzw
from genie4d_core.io.errors import SourceError
from genie4d_core.io.groundtruth import write_tum_trajectory
from genie4d_core.slam.backlog import thinning_drop_index
from genie4d_core.slam.covariance import OdometryCovariance
from genie4d_core.slam.vio import TrajectoryLog, VioPipeline
from genie4d_core.types import CameraModel, ImuNoise
from genie4d_ros import conversions as conv
from genie4d_ros.child_process import ChildProcess, idle_priority, requests_until_stop
from genie4d_ros.health import HealthCounts, NodeHealth
from genie4d_ros.inbox import DropOldestInbox
from genie4d_ros.loop_worker import LoopWorker, check_place_map, load_vocabulary
from genie4d_ros.nodes._main import run_node
from genie4d_ros.params import declare_settings, settings_summary


def _pose_fields(msg_pose, T: np.ndarray) -> None:
    q = matrix_to_quat_xyzw(T[:3, :3])
    msg_pose.position.x, msg_pose.position.y, msg_pose.position.z = (float(x) for x in T[:3, 3])
    msg_pose.orientation.x, msg_pose.orientation.y, msg_pose.orientation.z, msg_pose.orientation.w = (
        float(x) for x in q)


def _mapping_process(settings: MapSettings, requests, results) -> None:
    """Child process of :class:`MapWorker`: the core mapping pipeline (:mod:`genie4d_core.slam.mapping`) on each
    keyframe it is sent.

    Imports torch and the mapper first (seconds, while the node waits for its calibration), then takes the
    CameraModel as the first request. Sends back ``("ready", None)`` once set up, then per keyframe
    ``("mapped", payload)``, ``("pending", None)``
    (waiting for a second keyframe), ``("rejected", message)`` or ``("error", message)``. Between keyframes it runs
    the background steps (``map.background_iters_per_keyframe``) while no request waits, and once they are all
    done sends ``("refined", payload)`` unasked: the refined map."""
    import os
    import time

    requests_in = requests_until_stop(requests)

    try:
        os.nice(10)  # the VIO keeps priority on a busy machine (19 starves the mapper under load)
    except OSError:
        pass
    try:
        import cv2
        import torch

        from genie4d_core.slam.gaussians import to_pointcloud_array
        from genie4d_core.slam.mapping import KeyframeMapping, online_mapping_config

        torch.set_num_threads(settings.threads)
        cv2.setNumThreads(settings.threads)  # the dense BA's optical flow: as many threads, not every core
        camera = next(requests_in, None)
        if camera is None:
            return
        mapping = KeyframeMapping(camera, online_mapping_config(settings))
    except Exception as exc:
        results.put(("error", f"cannot start the mapper: {type(exc).__name__}: {exc}"))
        return
    results.put(("ready", None))

    def snapshot(t_ns: int, seconds: float) -> tuple:
        static = mapping.mapper.static_model()  # what is published leaves transient Gaussians out
        raw = {k: v.numpy().copy() for k, v in static.detached().items()}
        return (t_ns, to_pointcloud_array(static), raw, seconds)

    for item in requests_in:
        t_ns, image, T_wc, p_cam_m = item
        t0 = time.perf_counter()
        try:
            done = mapping.add_keyframe(t_ns, mapping.undistort(image), T_wc, landmarks_cam_m=p_cam_m)
            errors = [kf.error for kf in done if kf.error]
            ok = [kf for kf in done if not kf.error]
            if not ok:
                results.put(("rejected", f"keyframe {t_ns}: {errors[0]}") if errors else ("pending", None))
                continue
            results.put(("mapped", snapshot(ok[-1].t_ns, time.perf_counter() - t0)))
            t1 = time.perf_counter()
            with idle_priority():  # what no other process wants of the CPU, nothing more
                mapping.background(stop=lambda: not requests.empty())  # until done or the next keyframe is there
            if not mapping.background_pending and mapping.config.background_iters_per_keyframe:
                results.put(("refined", snapshot(ok[-1].t_ns, time.perf_counter() - t1)))
        except Genie4DError as exc:
            results.put(("rejected", f"keyframe {t_ns}: {exc}"))
        except Exception as exc:  # keep mapping later keyframes; reported, counted
            results.put(("error", f"keyframe {t_ns}: {type(exc).__name__}: {exc}"))


class MapWorker:
    """Background Gaussian mapping: a bounded keyframe queue in this process, drained by one thread into a child
    process ([dense BA ->] mapper; its own interpreter, so no GIL shared with the VIO, and niced) one keyframe at a
    time; the child sends back the ready PointCloud2 array and the raw parameters for the PLY.

    :meth:`start` gets the VIO camera; radtan distortion is removed in the child first (as ``genie4d map`` does)."""

    def __init__(self, settings: MapSettings, logger) -> None:
        self.settings = settings
        self.logger = logger
        self.counts = {"queued": 0, "dropped_queue_full": 0, "skipped_few_landmarks": 0, "mapped": 0, "refined": 0,
                       "rejected": 0, "errors": 0}
        self.seconds: list[float] = []
        self.version = 0
        self.snapshot: tuple[int, np.ndarray, int] | None = None  # (version, POINTCLOUD_DTYPE array, t_ns)
        self.raw_snapshot: dict[str, np.ndarray] | None = None  # GaussianModel parameters for save_map
        self._inbox: DropOldestInbox = DropOldestInbox(settings.queue_depth)
        self._child = ChildProcess(_mapping_process, (settings,), "vigs-slam-mapping")
        self._thread: threading.Thread | None = None

    def start(self, camera: CameraModel) -> None:
        """Hand the camera to the mapping process and start feeding it keyframes."""
        self._child.put(camera)
        self._thread = threading.Thread(target=self._pump, name="vigs-slam-mapping", daemon=True)
        self._thread.start()

    def put(self, t_ns: int, image: np.ndarray, T_world_cam: np.ndarray, p_cam_m: np.ndarray) -> None:
        """Queue a keyframe (image, camera pose, (N, 3) VIO landmarks in the camera frame [m]); never blocks (a full
        queue drops its oldest keyframe, counted)."""
        if self._inbox.put((int(t_ns), np.ascontiguousarray(image), np.array(T_world_cam, float),
                            np.asarray(p_cam_m, float).reshape(-1, 3))) is not None:
            self.counts["dropped_queue_full"] += 1
        self.counts["queued"] += 1

    def _pump(self) -> None:
        first = self._child.reply()
        if first is None or first[0] != "ready":
            if first is not None:
                self.counts["errors"] += 1
                self.logger.error(f"map: {first[1]}; mapping disabled")
            return
        while not self._child.stopping:
            item = self._inbox.get(timeout_s=0.5)
            if item is None:
                self._take(self._child.poll())  # a refined map sent while idle
                continue
            self._child.put(item)
            reply = self._child.reply()
            while reply is not None and reply[0] == "refined":  # sent before this keyframe's own reply
                self._take(reply)
                reply = self._child.reply()
            self._inbox.done()
            if reply is None:
                return
            self._take(reply)
            if not self._child.alive:
                return

    def _take(self, reply: tuple[str, object] | None) -> None:
        if reply is None:
            return
        kind, payload = reply
        if kind in ("mapped", "refined"):
            t_k, arr, raw, seconds = payload
            if kind == "mapped":
                self.counts["mapped"] += 1
                self.seconds.append(seconds)
            else:
                self.counts["refined"] += 1
            self.raw_snapshot = raw
            self.version += 1
            self.snapshot = (self.version, arr, t_k)
        elif kind == "rejected":
            self.counts["rejected"] += 1
            self.logger.warning(f"map: {payload}", throttle_duration_sec=5.0)
        elif kind == "error":
            self.counts["errors"] += 1
            self.logger.error(f"map: {payload}", throttle_duration_sec=5.0)

    def close(self) -> None:
        self._child.stop()
        self._inbox.close()
        if self._thread is not None:
            self._thread.join(timeout=0.5)
        self._child.join(0.7)  # a keyframe being mapped may still finish (the node must stop within 2 s)


VIO_OUTPUTS_KEPT = 1000
"""VIO outputs kept in memory (the whole trajectory is kept compactly in ``VigsSlamNode.trajectory``)."""

IMU_BACKLOG = 60_000
"""IMU samples the worker may lag behind (5 min at 200 Hz) before the oldest are dropped (counted)."""

IMAGE_QUEUE = 8
"""Images kept in the inbox, and again waiting for IMU coverage; beyond it a queue is thinned
(:func:`genie4d_core.slam.backlog.thinning_drop_index`)."""


class VigsSlamNode(Node):
    def __init__(self, **kwargs):
        super().__init__("vigs_slam", **kwargs)
        cfg = self.settings = declare_settings(self, VigsSlamSettings)
        self.odom_frame, self.base_frame, self.imu_frame = cfg.odom_frame, cfg.base_frame, cfg.imu_frame
        self.imu_noise = ImuNoise(cfg.gyro_noise_density, cfg.gyro_random_walk, cfg.accel_noise_density,
                                  cfg.accel_random_walk, cfg.imu_rate_hz)
        self.path_length, self.imu_wait_ns = cfg.path_length, int(cfg.imu_wait_s * 1e9)
        self.imu_rate_odometry, self.mount_timeout_s = cfg.imu_rate_odometry, cfg.mount_timeout_s
        self.trajectory_path = cfg.trajectory_path
        self.get_logger().info(f"parameters: {settings_summary(cfg)}")

        self.vio: VioPipeline | None = None
        self.covariance: OdometryCovariance | None = None
        self.mapping: MapWorker | None = None
        self.loop: LoopWorker | None = None
        self.map_frame = cfg.loop_closure.map_frame
        self._map_published = 0
        self._last_gyro: np.ndarray | None = None
        self.info: CameraInfo | None = None
        self.mounts: dict[str, np.ndarray] = {}
        self.first_image_ns: int | None = None  # when the first image was processed (the mount wait starts there)
        self.pending: deque = deque()  # images waiting for IMU coverage (at most IMAGE_QUEUE)
        self.early_imu: deque = deque(maxlen=4000)  # IMU before the VIO exists (no calibration yet)
        self.last_imu_ns = -1
        self.counts = {"images": 0, "imu": 0, "bad_images": 0, "odometry": 0, "keyframes": 0,
                       "images_dropped_waiting": 0,
                       "imu_dropped_backlog": 0, "images_dropped_backlog": 0, "images_dropped_waiting_mount": 0,
                       "worker_errors": 0}
        # Compact logs of the whole run for ~/save_map and trajectory_path (the VIO itself keeps only its newest
        # outputs, so memory stays flat on a long run).
        self.trajectory = TrajectoryLog(self.odom_frame, self.base_frame)
        self.keyframe_poses = TrajectoryLog(self.odom_frame, "camera")
        self.path = PathMsg()
        self.path.header.frame_id = self.odom_frame
        self._lock = threading.Lock()
        # The executor thread only converts and queues; a worker thread runs the VIO, so a slow frame never leaves
        # IMU samples in the DDS reader queue (where KEEP_LAST would overwrite them). Bounded: IMU_BACKLOG samples.
        self._inbox_imu: deque = deque()
        self._inbox_images: deque = deque()
        self._inbox_cv = threading.Condition()
        self._stopping = False
        self._working = False  # the worker holds images taken from the inbox
        self._last_taken_ns: int | None = None  # stamp of the newest image the worker took (thinning's left edge)
        self._imu_arrival_s: float | None = None  # monotonic time the newest IMU sample arrived
        self._image_arrival_s: float | None = None  # ... and the newest image
        self._last_processed_ns: int | None = None  # stamp of the newest image given to the VIO
        self.health = NodeHealth(self, self._health)
        self._worker = threading.Thread(target=self._work, name="vigs-slam-vio", daemon=True)
        self._worker.start()

        imu_qos = QoSProfile(depth=1000, reliability=qos_profile_sensor_data.reliability)
        # 1.5 s of images: a worker holding the GIL through a long solve must not let DDS overwrite them uncounted
        # (the inbox thins what it cannot keep, evenly)
        image_qos = QoSProfile(depth=30, reliability=qos_profile_sensor_data.reliability)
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
        self.vocabulary = load_vocabulary(cfg.loop_closure) if cfg.loop_closure.enable else None
        if cfg.loop_closure.enable and cfg.loop_closure.map_path:  # a bad map stops the node now, with its name
            check_place_map(cfg.loop_closure, self.vocabulary)
        if cfg.loop_closure.enable:
            self.pub_map_path = self.create_publisher(PathMsg, "genie4d/map_path", QoSProfile(
                depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL, reliability=ReliabilityPolicy.RELIABLE))
            self.pub_loops = self.create_publisher(DiagnosticArray, "genie4d/loop_closures", 10)
        self.pub_map = self.create_publisher(PointCloud2, "genie4d/map", QoSProfile(
            depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL, reliability=ReliabilityPolicy.RELIABLE))
        if cfg.map.enable:
            self.mapping = MapWorker(cfg.map, self.get_logger())  # its process starts importing torch now
            self.create_timer(cfg.map.publish_period_s, self.publish_map)
        self.create_service(Trigger, "~/reset", self.on_reset)
        self.create_service(SaveMap, "~/save_map", self.on_save_map)
        self.create_timer(1.0, self.publish_diagnostics)
        self.health.ready()

    def _health(self) -> HealthCounts:
        c = self.counts
        with self._inbox_cv:
            pending = len(self._inbox_images) + len(self._inbox_imu) + int(self._working)
        dropped = (c["bad_images"] + c["images_dropped_waiting"] + c["imu_dropped_backlog"]
                   + c["images_dropped_backlog"] + c["images_dropped_waiting_mount"])
        return HealthCounts(c["images"] + c["imu"], c["odometry"] + c["keyframes"], dropped, pending)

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
            now_ns = self.get_clock().now().nanoseconds
            if self.first_image_ns is None:
                self.first_image_ns = now_ns
            if (now_ns - self.first_image_ns) * 1e-9 < self.mount_timeout_s:
                self.counts["images_dropped_waiting_mount"] += 1
                return False
            self.get_logger().warning(f"no /tf_static mount for {frame_id!r}: assuming camera = IMU frame")
            T = np.eye(4)
        camera = conv.info_to_camera(self.info, "cam0", T)
        self.vio = VioPipeline(camera, self.imu_noise, max_outputs=VIO_OUTPUTS_KEPT)
        if self.settings.odometry_covariance:
            self.covariance = OdometryCovariance(self.vio, self.imu_noise, self.settings.covariance_keyframe_stride)
        if self.mapping is not None:
            self.mapping.start(camera)
        if self.settings.loop_closure.enable:
            self.loop = LoopWorker(camera, self.settings.loop_closure, self.get_logger(), self._on_loop,
                                   self.vocabulary)
        mount = "found" if frame_id in self.mounts else "assumed"
        self.get_logger().info(f"VIO started: {camera.width}x{camera.height} f={camera.fx:.1f} "
                               f"{camera.distortion_model}, mount of {frame_id!r} {mount}")
        for sample in self.early_imu:  # what arrived before the calibration did
            self.vio.add_imu(sample)
            if self.covariance is not None:
                self.covariance.add_imu(sample)
        self.early_imu.clear()
        return True

    def on_imu(self, msg: Imu) -> None:
        sample = conv.msg_to_imu(msg)
        with self._inbox_cv:
            if len(self._inbox_imu) >= IMU_BACKLOG:
                self._inbox_imu.popleft()
                self.counts["imu_dropped_backlog"] += 1
            self._inbox_imu.append(sample)
            self._imu_arrival_s = time.monotonic()
            self._inbox_cv.notify()

    def on_image(self, msg: Image) -> None:
        try:
            frame = conv.msg_to_image(msg, "cam0", "camera/image_raw", self.counts["images"])
        except SourceError as exc:
            self.counts["bad_images"] += 1
            self.get_logger().warning(f"dropped image: {exc}", throttle_duration_sec=5.0)
            return
        with self._inbox_cv:
            if len(self._inbox_images) >= IMAGE_QUEUE:  # the VIO is behind: thin the queue, keep the tracks
                queued = [f.t_ns for f in self._inbox_images]
                del self._inbox_images[thinning_drop_index(queued, self._last_taken_ns)]
                self.counts["images_dropped_backlog"] += 1
            self._inbox_images.append(frame)
            self._image_arrival_s = time.monotonic()
            self._inbox_cv.notify()

    def _work(self) -> None:
        """Worker thread: IMU first (in arrival order), then images, until close() and the inbox is empty."""
        while True:
            with self._inbox_cv:
                while not (self._inbox_imu or self._inbox_images or self._stopping):
                    self._inbox_cv.wait(0.5)
                if self._stopping and not (self._inbox_imu or self._inbox_images):
                    return
                imu, self._inbox_imu = self._inbox_imu, deque()
                images, self._inbox_images = self._inbox_images, deque()
                if images:
                    self._last_taken_ns = images[-1].t_ns
                self._working = True
            try:
                with self._lock:
                    for sample in imu:
                        self._add_imu(sample)
                    for frame in images:
                        self.counts["images"] += 1
                        if len(self.pending) >= IMAGE_QUEUE:  # the IMU is late: thin, never run ahead of it
                            self.counts["images_dropped_waiting"] += 1
                            del self.pending[thinning_drop_index([f.t_ns for f in self.pending],
                                                                 self._last_processed_ns)]
                            lag = (f"the newest IMU stamp is {(frame.t_ns - self.last_imu_ns) * 1e-9:.2f} s behind"
                                   if self.last_imu_ns >= 0 else "no IMU sample yet")
                            self.get_logger().warning(f"images wait for IMU coverage ({lag}): queue thinned",
                                                      throttle_duration_sec=5.0)
                        self.pending.append(frame)
                    self._drain()
            except Exception as exc:  # keep odometry alive; the error is logged and counted
                self.counts["worker_errors"] += 1
                self.get_logger().error(f"VIO worker: {type(exc).__name__}: {exc}", throttle_duration_sec=5.0)
            finally:
                self._working = False

    def _add_imu(self, sample) -> None:
        self.counts["imu"] += 1
        if self.vio is not None:
            self.vio.add_imu(sample)
            if self.covariance is not None:
                self.covariance.add_imu(sample)
            if np.all(np.isfinite(sample.gyro_radps)):
                self._last_gyro = np.asarray(sample.gyro_radps, float)
            if self.imu_rate_odometry:
                T = self.vio.predict(sample.t_ns)
                if T is not None:
                    self.pub_odom_imu.publish(self._odometry(sample.t_ns, T, None))
        else:
            self.early_imu.append(sample)
        self.last_imu_ns = max(self.last_imu_ns, sample.t_ns)

    def _drain(self) -> None:
        """Process queued images once the IMU covers their stamp, or once the IMU stalled (the VIO bridges the gap
        itself). A stall is images arriving for imu_wait_s (clock time) while no IMU sample does; neither the image
        stamps nor the time since the last IMU sample alone say so on a busy machine, where the images queued behind
        a slow frame span more than imu_wait_s and the executor delivers nothing while the worker holds the GIL: an
        image taken before the IMU samples that are only late would make the VIO bridge a dropout that never
        happened. While waiting, the queue is thinned (never run ahead of the IMU)."""
        while self.pending:
            frame = self.pending[0]
            covered = self.last_imu_ns >= frame.t_ns
            if not covered and not self._imu_stalled(frame):
                return
            self.pending.popleft()
            self._last_processed_ns = frame.t_ns
            if not self._ensure_vio(frame.frame_id):
                continue
            out = self.vio.add_image(frame)
            if out is not None:
                self._publish(out, frame)
                if self.covariance is not None:
                    try:
                        self.covariance.refresh()  # the marginal, after the odometry is out
                    except Exception as exc:  # the covariance is extra information: never lose the VIO over it
                        self.covariance.counts["marginal_failures"] += 1
                        self.get_logger().warning(f"covariance marginal: {exc}", throttle_duration_sec=5.0)

    def _imu_stalled(self, frame) -> bool:
        """An image arrived imu_wait_s (clock) after the newest IMU sample did (before any IMU sample: ``frame``
        waited that long behind a newer image's stamp)."""
        imu_s, image_s = self._imu_arrival_s, self._image_arrival_s  # floats written by the executor thread
        if imu_s is None or image_s is None:
            return self.pending[-1].t_ns - frame.t_ns >= self.imu_wait_ns
        return image_s - imu_s >= self.imu_wait_ns * 1e-9

    # --- outputs -------------------------------------------------------------------------------------------------
    def _odometry(self, t_ns: int, T: np.ndarray, out) -> Odometry:
        odom = Odometry(child_frame_id=self.base_frame)
        odom.header.stamp = conv.time_from_ns(t_ns)
        odom.header.frame_id = self.odom_frame
        _pose_fields(odom.pose.pose, T)
        if out is not None and out.v_world_mps is not None:
            v_body = T[:3, :3].T @ out.v_world_mps  # Odometry twist is in the child frame
            odom.twist.twist.linear.x, odom.twist.twist.linear.y, odom.twist.twist.linear.z = (float(x) for x in v_body)
        gyro = self._last_gyro
        if out is not None and gyro is not None and out.gyro_bias_radps is not None:
            w = gyro - out.gyro_bias_radps  # the IMU is the body: bias-corrected rate in the child frame
            odom.twist.twist.angular.x, odom.twist.twist.angular.y, odom.twist.twist.angular.z = (float(x) for x in w)
        cov = None
        if out is not None and self.covariance is not None:
            try:
                cov = self.covariance.for_output(out, gyro)
            except Exception as exc:  # the covariance is extra information: never lose the pose over it
                self.covariance.counts["marginal_failures"] += 1
                self.get_logger().warning(f"covariance unknown: {exc}", throttle_duration_sec=5.0)
        odom.pose.covariance = conv.covariance6_to_msg(None if cov is None else cov[0])
        odom.twist.covariance = conv.covariance6_to_msg(None if cov is None else cov[1])
        return odom

    def _publish(self, out, frame) -> None:
        if out.T_world_body is None:
            return
        T = np.asarray(out.T_world_body, float)
        self.trajectory.append(out.t_ns, T)
        odom = self._odometry(out.t_ns, T, out)
        self.pub_odom.publish(odom)
        self.counts["odometry"] += 1
        pose = PoseStamped()
        pose.header = odom.header
        pose.pose = odom.pose.pose
        self.pub_pose.publish(pose)
        self.path.header.stamp = odom.header.stamp
        self.path.poses.append(pose)
        if len(self.path.poses) > self.path_length:
            del self.path.poses[: len(self.path.poses) - self.path_length]
        self.pub_path.publish(self.path)
        transforms = [conv.matrix_to_transform(T, self.odom_frame, self.base_frame, out.t_ns)]
        if self.loop is not None:  # REP-105: the correction lives in map -> odom, the odometry stays continuous
            transforms.append(conv.matrix_to_transform(self.loop.T_map_odom, self.map_frame, self.odom_frame,
                                                       out.t_ns))
        self.pub_tf.publish(TFMessage(transforms=transforms))
        if out.is_keyframe:
            T_odom_cam = T @ np.asarray(self.vio.camera.T_body_cam, float)
            kf = Keyframe(keyframe_id=self.counts["keyframes"])
            kf.header = odom.header
            kf.image = conv.image_to_msg(frame)
            kf.camera_info = conv.camera_to_info(self.vio.camera, out.t_ns, frame.frame_id)
            kf.pose.header = odom.header
            _pose_fields(kf.pose.pose, T_odom_cam)
            self.pub_keyframe.publish(kf)
            self.keyframe_poses.child_frame = frame.frame_id
            self.keyframe_poses.append(out.t_ns, T_odom_cam)
            if self.mapping is not None and self.counts["keyframes"] % self.settings.map.keyframe_stride == 0:
                lm = self.vio.estimator.landmarks_world  # (M, 3) in the VIO world = odom
                p_cam = (lm - T_odom_cam[:3, 3]) @ T_odom_cam[:3, :3]  # R^T (p - t), row-wise
                if int(np.sum(p_cam[:, 2] > 0.1)) >= self.settings.map.min_landmarks:
                    self.mapping.put(out.t_ns, frame.image, T_odom_cam, p_cam)
                else:
                    self.mapping.counts["skipped_few_landmarks"] += 1
            if self.loop is not None:
                feats = self.vio.last_features
                lm_px, lm_world, lm_ids = self.vio.keyframe_landmarks()
                self.loop.put(out.t_ns, frame.image, T, lm_px, lm_world, track_px=None if feats is None else feats.px,
                              segment=out.segment, lm_ids=lm_ids, window=self.vio.window_estimate())
            self.counts["keyframes"] += 1

    def _on_loop(self, event, keyframes: list[tuple[int, np.ndarray]]) -> None:
        """The loop worker's pump thread, after an accepted loop: the corrected keyframe path and the loop itself."""
        path = PathMsg()
        path.header.frame_id = self.map_frame
        path.header.stamp = conv.time_from_ns(event.t_ns)
        for t_ns, T in keyframes:
            p = PoseStamped()
            p.header.frame_id = self.map_frame
            p.header.stamp = conv.time_from_ns(t_ns)
            _pose_fields(p.pose, T)
            path.poses.append(p)
        self.pub_map_path.publish(path)
        status = DiagnosticStatus(name="genie4d/loop_closure", hardware_id="vio", level=DiagnosticStatus.OK,
                                  message=f"loop closed: keyframe at {event.t_ns} matched {event.match_t_ns}")
        status.values = [KeyValue(key=k, value=str(v)) for k, v in (
            ("query_stamp_ns", event.t_ns), ("match_stamp_ns", event.match_t_ns), ("inliers", event.inliers),
            ("score", f"{event.score:.3f}"), ("correction_m", f"{event.correction_m:.4f}"),
            ("correction_deg", f"{event.correction_deg:.3f}"))]
        msg = DiagnosticArray(status=[status])
        msg.header.stamp = conv.time_from_ns(event.t_ns)
        self.pub_loops.publish(msg)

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
            # dict() copies in one step under the GIL: the worker thread may add a key meanwhile.
            values = {**self.counts, **{f"vio_{k}": v for k, v in dict(self.vio.counts).items()},
                      **{f"vio_estimator_{k}": v for k, v in dict(self.vio.estimator.counts).items()},
                      "segments": len(self.vio.segment_log)}
            if self.covariance is not None:
                values.update({f"covariance_{k}": v for k, v in self.covariance.counts.items()})
                if self.covariance.last_error:
                    values["covariance_last_error"] = self.covariance.last_error
            if self.loop is not None:
                values.update(self.loop.counts())
            if self.mapping is not None:
                m = self.mapping
                values.update({f"map_keyframes_{k}": v for k, v in m.counts.items()})
                values["map_gaussians"] = 0 if m.snapshot is None else len(m.snapshot[1])
                if m.seconds:
                    values["map_seconds_per_keyframe_mean"] = f"{np.mean(m.seconds):.3f}"
        status.values = [KeyValue(key=k, value=str(v)) for k, v in values.items()]
        msg = DiagnosticArray(status=[status])
        msg.header.stamp = self.get_clock().now().to_msg()
        self.pub_diag.publish(msg)

    def publish_map(self) -> None:
        """Publish the latest map snapshot if it changed since the last publication (transient local)."""
        snap = None if self.mapping is None else self.mapping.snapshot
        if snap is None or snap[0] == self._map_published:
            return
        version, arr, t_ns = snap
        self.pub_map.publish(conv.structured_to_cloud(arr, self.odom_frame, t_ns))
        self._map_published = version

    # --- services ------------------------------------------------------------------------------------------------
    def on_reset(self, request, response):
        with self._lock:
            if self.vio is not None:
                self.vio.reset()
            if self.loop is not None:  # the odometry starts again: so does the map
                self.loop.close()
                self.loop = LoopWorker(self.vio.camera, self.settings.loop_closure, self.get_logger(),
                                       self._on_loop, self.vocabulary)
            self.path.poses.clear()
            self.trajectory.clear()
            self.keyframe_poses.clear()
        self.get_logger().info("reset: re-initialising")
        response.success, response.message = True, "VIO reset; re-initialising"
        return response

    def save(self, path: Path, places_timeout_s: float | None = None) -> tuple[Path, Path | None]:
        """Write ``<path>`` (TUM trajectory of the body), ``<path stem>_keyframes.txt`` (keyframe camera poses), with
        loop closure the place map in ``<path stem>_places/`` (what ``loop_closure.map_path`` loads) and, when a
        Gaussian map exists, ``<path stem>.ply`` (3DGS layout). Returns (trajectory, PLY or None)."""
        with self._lock:
            poses = self.trajectory.pose_samples()
            keyframes = self.keyframe_poses.pose_samples()
        write_tum_trajectory(path, poses)
        write_tum_trajectory(path.with_name(path.stem + "_keyframes.txt"), keyframes)
        raw = None if self.mapping is None else self.mapping.raw_snapshot
        ply = None
        if raw is not None:
            from genie4d_core.slam.ply import write_ply_arrays  # no torch in the odometry process

            ply = write_ply_arrays(raw, path.with_suffix(".ply"))
        if self.loop is not None:  # last: what is written above stays written if this fails (OSError)
            n = self.loop.save_map(path.with_name(path.stem + "_places"),
                                   **({} if places_timeout_s is None else {"timeout_s": places_timeout_s}))
            self.get_logger().info(f"place map: {n} keyframes in {path.with_name(path.stem + '_places')}")
        return path, ply

    def on_save_map(self, request, response):
        target = Path(request.path or self.trajectory_path or "genie4d_map.txt")
        try:
            traj, ply = self.save(target)
            response.saved_path = str(traj)
            response.success = True
            places = f", place map ({target.with_name(target.stem + '_places')})" if self.loop is not None else ""
            response.message = (f"trajectory, keyframe poses{places} and Gaussian map ({ply})" if ply is not None
                                 else f"trajectory, keyframe poses{places} (no Gaussian map yet)")
        except OSError as exc:
            response.success, response.message = False, f"cannot write {target}: {exc.strerror or exc}"
        return response

    def close(self) -> None:
        with self._inbox_cv:  # finish what was received (bounded), then stop the worker
            self._stopping = True
            self._inbox_cv.notify()
        self._worker.join(timeout=0.5)  # the node must stop within 2 s of SIGINT/SIGTERM
        if self._worker.is_alive():
            self.get_logger().warning("VIO worker still busy after 0.5 s; saving what is done")
        if self.mapping is not None:
            self.mapping.close()
            self.get_logger().info(f"map: {self.mapping.counts}")
        if self.trajectory_path and self.vio is not None:  # with the loop closer still running: its place map too
            try:
                self.save(Path(self.trajectory_path), places_timeout_s=1.0)
                self.get_logger().info(f"trajectory written to {self.trajectory_path}")
            except OSError as exc:
                self.get_logger().error(f"cannot write {self.trajectory_path}: {exc}")
        if self.loop is not None:
            self.loop.close(timeout_s=0.0)  # keyframes still queued are dropped: the node stops within 2 s
            self.get_logger().info(f"loop closure: {self.loop.counts()}")


def main(argv: list[str] | None = None) -> int:
    return run_node("vigs_slam", VigsSlamNode, argv)


if __name__ == "__main__":
    sys.exit(main())
