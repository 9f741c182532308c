"""The vigs_slam node alone with a bag replay: odometry (with a positive-definite covariance), pose, TF and keyframes
with the expected types and frames, the Gaussian map on genie4d/map (transient local, expected fields, finite
values), diagnostics with the status, and the ~/save_map (trajectory + PLY) and ~/reset services. The covariance
on its own: tests/core/slam/test_odometry_covariance.py."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from helpers import spin_while_running

pytestmark = pytest.mark.ros

BAG = Path(__file__).resolve().parents[2] / "bags" / "euroc_synth_10s.mcap"


def _start(ros_env, *slam_args: str) -> tuple[subprocess.Popen, subprocess.Popen]:
    """The vigs_slam node (with ``slam_args`` as --ros-args) and a 1x replay of the sample into it."""
    slam = subprocess.Popen([sys.executable, "-m", "genie4d_ros.nodes.vigs_slam", *(("--ros-args", *slam_args)
                                                                                   if slam_args else ())],
                            env=ros_env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    ingest = subprocess.Popen([sys.executable, "-m", "genie4d_ros.nodes.ingest", "--ros-args", "-p",
                               f"path:={BAG}", "-p", "rate:=1.0", "-p", "wait_for_subscribers:=1"],
                              env=ros_env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    return slam, ingest


def _stop(slam: subprocess.Popen, ingest: subprocess.Popen, executor, node) -> str:
    """Terminate both (when still running) and tear down the test node; returns vigs_slam's output."""
    for p in (ingest, slam):
        if p.poll() is None:
            p.terminate()
    slam_out = slam.communicate(timeout=20)[0]
    ingest.communicate(timeout=20)
    executor.shutdown()
    node.destroy_node()
    return slam_out


def test_vigs_slam_node(ros_env, rclpy_context, tmp_path) -> None:
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from genie4d_msgs.msg import Keyframe
    from genie4d_msgs.srv import SaveMap
    from nav_msgs.msg import Odometry
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import PointCloud2
    from std_srvs.srv import Trigger
    from tf2_msgs.msg import TFMessage

    node = rclpy.create_node("vigs_slam_test", context=rclpy_context)
    got: dict[str, list] = {"odom": [], "kf": [], "tf": [], "diag": [], "map": []}
    node.create_subscription(Odometry, "genie4d/odometry", got["odom"].append, 100)
    node.create_subscription(Keyframe, "genie4d/keyframe", got["kf"].append, 50)
    node.create_subscription(TFMessage, "/tf", got["tf"].append, 100)
    node.create_subscription(PointCloud2, "genie4d/map", got["map"].append, QoSProfile(
        depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL, reliability=ReliabilityPolicy.RELIABLE))
    node.create_subscription(DiagnosticArray, "/diagnostics",
                             lambda m: got["diag"].extend(s for s in m.status if s.name == "genie4d/vigs_slam"), 10)
    executor = SingleThreadedExecutor(context=rclpy_context)
    executor.add_node(node)
    slam, ingest = _start(ros_env)
    try:
        spin_while_running(executor, ingest, 90, linger_s=2.0)
        save = node.create_client(SaveMap, "/vigs_slam/save_map")
        reset = node.create_client(Trigger, "/vigs_slam/reset")
        if not (save.wait_for_service(timeout_sec=10) and reset.wait_for_service(timeout_sec=10)):
            slam.terminate()
            pytest.fail(f"services missing; vigs_slam (exit {slam.wait(20)}) said:\n{slam.communicate()[0][-4000:]}")
        future = save.call_async(SaveMap.Request(path=str(tmp_path / "map.txt")))
        executor.spin_until_future_complete(future, timeout_sec=20)
        saved = future.result()
        future = reset.call_async(Trigger.Request())
        executor.spin_until_future_complete(future, timeout_sec=20)
        was_reset = future.result()
    finally:
        slam_out = _stop(slam, ingest, executor, node)
    from genie4d_core.slam.gaussians import POINTCLOUD_DTYPE
    from genie4d_ros import conversions as conv

    assert slam.returncode == 0, slam_out
    assert len(got["odom"]) > 50, slam_out
    odom = got["odom"][-1]
    assert odom.header.frame_id == "odom" and odom.child_frame_id == "base_link"
    assert np.isfinite([odom.pose.pose.position.x, odom.pose.pose.orientation.w]).all()
    assert any(t.header.frame_id == "odom" and t.child_frame_id == "base_link" for m in got["tf"] for t in m.transforms)
    stamps = [(o.header.stamp.sec, o.header.stamp.nanosec) for o in got["odom"]]
    # the bag spans 1403636579.76 .. 1403636589.76 s: odometry carries those sensor stamps, never now()
    assert stamps == sorted(stamps) and all(1403636579 <= sec <= 1403636590 for sec, _ in stamps)
    assert len(got["kf"]) > 5 and got["kf"][0].image.width == 376 and got["kf"][0].camera_info.k[0] > 0
    ids = [k.keyframe_id for k in got["kf"]]  # the first ones may precede our subscription's discovery
    assert ids == list(range(ids[0], ids[0] + len(ids))), "consecutive keyframe ids"
    assert any(d.message.startswith("TRACKING") for d in got["diag"])
    last = {kv.key: kv.value for kv in got["diag"][-1].values}
    for key in ("vio_frames", "vio_estimator_optimiser_failures", "vio_estimator_keyframes"):
        assert key in last, sorted(last)  # the back-end's counts reach /diagnostics
    # covariance: positive definite from the marginals, or exactly the documented 'unknown' marker (a keyframe after
    # an IMU dropout has no motion constraint, so no marginal) — most poses of a normal replay have one
    known = 0
    for o in got["odom"]:
        for flat in (o.pose.covariance, o.twist.covariance):
            if list(flat) == conv.UNKNOWN_ODOMETRY_COVARIANCE:
                continue
            P = np.array(flat).reshape(6, 6)
            assert np.allclose(P, P.T) and np.linalg.eigvalsh(P).min() > 0, P
            known += 1
    assert known >= len(got["odom"]), (known, len(got["odom"]), slam_out)  # at least half of pose + twist known
    # the Gaussian map: at least one PointCloud2 with the documented layout and finite values; the background
    # refinement's count is on /diagnostics (how many finish depends on idle CPU: benchmarks/bench_map_node.py)
    assert got["map"], slam_out
    assert any(kv.key == "map_keyframes_refined" for d in got["diag"] for kv in d.values), slam_out

    cloud = got["map"][-1]
    assert cloud.header.frame_id == "odom" and [f.name for f in cloud.fields] == list(POINTCLOUD_DTYPE.names)
    pts = conv.cloud_to_structured(cloud)
    assert len(pts) > 100
    for name in POINTCLOUD_DTYPE.names:
        if name != "rgb":  # rgb: packed 0x00RRGGBB bits in a float32
            assert np.isfinite(pts[name]).all(), name
    assert ((pts["opacity"] >= 0) & (pts["opacity"] <= 1)).all() and (pts["scale_x"] > 0).all()
    q = np.stack([pts[f"rot_{c}"] for c in "wxyz"], 1)
    assert np.allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-4)
    assert saved.success and Path(saved.saved_path).is_file()
    assert "Gaussian map" in saved.message and (tmp_path / "map.ply").is_file(), saved.message
    from genie4d_core.slam.gaussians import read_ply

    assert len(read_ply(tmp_path / "map.ply")) > 100
    assert len(Path(saved.saved_path).read_text().splitlines()) > 50
    assert (tmp_path / "map_keyframes.txt").is_file()
    assert was_reset.success


def test_a_camera_mount_that_arrives_after_the_first_images_is_used(ros_env, rclpy_context) -> None:
    """The graph may start slowly (CI: four processes importing torch): the mount wait runs from the first image, so a
    node that has been up for longer than ``mount_timeout_s`` still uses a /tf_static that comes shortly after it."""
    import time

    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
    from sensor_msgs.msg import CameraInfo, Image, Imu
    from tf2_msgs.msg import TFMessage

    from genie4d_core.io import open_source
    from genie4d_core.types import ImageFrame, ImuSample
    from genie4d_ros import conversions as conv

    with open_source(BAG) as src:
        camera = src.cameras["cam0"]
        samples = []
        for s in src:
            if samples and s.t_ns > samples[0].t_ns + 3_000_000_000:
                break
            if isinstance(s, ImuSample) or (isinstance(s, ImageFrame) and s.sensor == "cam0"):
                samples.append(s)
    node = rclpy.create_node("late_mount_test", context=rclpy_context)
    diag: list = []
    node.create_subscription(DiagnosticArray, "/diagnostics",
                             lambda m: diag.extend(s for s in m.status if s.name == "genie4d/vigs_slam"), 10)
    sensor_qos = QoSProfile(depth=1000, reliability=qos_profile_sensor_data.reliability)
    pub_imu = node.create_publisher(Imu, "imu/data_raw", sensor_qos)
    pub_image = node.create_publisher(Image, "camera/image_raw", sensor_qos)
    pub_info = node.create_publisher(CameraInfo, "camera/camera_info", sensor_qos)
    pub_tf = node.create_publisher(TFMessage, "/tf_static", QoSProfile(
        depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL, reliability=ReliabilityPolicy.RELIABLE))
    executor = SingleThreadedExecutor(context=rclpy_context)
    executor.add_node(node)
    timeout_s = 1.0
    slam = subprocess.Popen([sys.executable, "-m", "genie4d_ros.nodes.vigs_slam", "--ros-args", "-p",
                             f"mount_timeout_s:={timeout_s}", "-p", "map.enable:=false"],
                            env=ros_env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        deadline = time.monotonic() + 60
        while not diag and time.monotonic() < deadline and slam.poll() is None:
            executor.spin_once(timeout_sec=0.1)
        assert diag, "the node never came up"
        up = time.monotonic()
        while time.monotonic() - up < 1.5 * timeout_s:  # the node has now been up longer than the mount timeout
            executor.spin_once(timeout_sec=0.05)
        wall0, t0, mount_sent = time.monotonic(), samples[0].t_ns, False
        for s in samples:
            while time.monotonic() - wall0 < (s.t_ns - t0) * 1e-9:
                executor.spin_once(timeout_sec=0.002)
            if not mount_sent and (s.t_ns - t0) * 1e-9 > 0.3 * timeout_s:  # images flow, then the mount comes
                pub_tf.publish(TFMessage(transforms=[conv.matrix_to_transform(
                    np.asarray(camera.T_body_cam, float), "imu_link", "camera_optical_frame", s.t_ns)]))
                mount_sent = True
            if isinstance(s, ImuSample):
                pub_imu.publish(conv.imu_to_msg(s, "imu_link"))
            else:
                pub_image.publish(conv.image_to_msg(s, "camera_optical_frame"))
                pub_info.publish(conv.camera_to_info(camera, s.t_ns, "camera_optical_frame"))
        for _ in range(20):
            executor.spin_once(timeout_sec=0.05)
    finally:
        slam.terminate()
        out = slam.communicate(timeout=30)[0]
        executor.shutdown()
        node.destroy_node()
    assert "mount of 'camera_optical_frame' found" in out, out[-3000:]
    assert "assuming camera = IMU frame" not in out, out[-3000:]


def test_vigs_slam_node_loop_closure(ros_env, rclpy_context) -> None:
    """loop_closure.enable: map -> odom is published beside every odom -> base_link (REP-105); odom -> base_link stays
    the odometry itself (no correction in it); every keyframe reaches the loop worker and its counts reach
    /diagnostics; a loop accepted on the short sample comes with genie4d/map_path in map and a
    genie4d/loop_closures status. (That loops close and remove drift: tests/core/slam/test_loop_closure.py and
    test_slam_eval_cli.py, through the same LoopCloser.)"""
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from nav_msgs.msg import Odometry
    from nav_msgs.msg import Path as PathMsg
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from tf2_msgs.msg import TFMessage

    node = rclpy.create_node("vigs_slam_loop_test", context=rclpy_context)
    got: dict[str, list] = {"tf": [], "diag": [], "path": [], "loops": [], "odom": []}
    node.create_subscription(TFMessage, "/tf", got["tf"].append, 200)
    node.create_subscription(Odometry, "genie4d/odometry", got["odom"].append, 200)
    node.create_subscription(PathMsg, "genie4d/map_path", got["path"].append, QoSProfile(
        depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL, reliability=ReliabilityPolicy.RELIABLE))
    node.create_subscription(DiagnosticArray, "genie4d/loop_closures", got["loops"].append, 10)
    node.create_subscription(DiagnosticArray, "/diagnostics",
                             lambda m: got["diag"].extend(s for s in m.status if s.name == "genie4d/vigs_slam"), 10)
    executor = SingleThreadedExecutor(context=rclpy_context)
    executor.add_node(node)
    slam, ingest = _start(ros_env, "-p", "map.enable:=false", "-p", "loop_closure.enable:=true",
                          "-p", "loop_closure.min_age_s:=3.0")
    try:
        spin_while_running(executor, ingest, 90, linger_s=3.0)
    finally:
        slam_out = _stop(slam, ingest, executor, node)
    from genie4d_ros import conversions as conv

    assert slam.returncode == 0, slam_out
    pairs = [(t.header.frame_id, t.child_frame_id) for m in got["tf"] for t in m.transforms]
    n_odom = pairs.count(("odom", "base_link"))
    assert n_odom > 50 and pairs.count(("map", "odom")) == n_odom, slam_out
    # The corrections live in map -> odom only: odom -> base_link is the odometry itself, pose for pose.
    tf_odom = {conv.ns_from_time(t.header.stamp): conv.transform_to_matrix(t)[:3, 3]
               for m in got["tf"] for t in m.transforms if t.header.frame_id == "odom"}
    odometry = {conv.ns_from_time(o.header.stamp): np.array([o.pose.pose.position.x, o.pose.pose.position.y,
                                                             o.pose.pose.position.z]) for o in got["odom"]}
    common = sorted(set(tf_odom) & set(odometry))
    assert len(common) > 50 and max(np.abs(tf_odom[t] - odometry[t]).max() for t in common) < 1e-9
    last = {kv.key: kv.value for kv in got["diag"][-1].values}
    assert "loop_keyframes" in last and int(last["loop_keyframes"]) > 5, sorted(last)
    assert int(last["loop_queries"]) > 0 and int(last["loop_errors"]) == 0, last
    assert len(got["loops"]) >= int(last["loop_closures"]), (last, len(got["loops"]))  # a later loop: after the diag
    if got["loops"]:
        path = got["path"][-1]
        assert path.header.frame_id == "map" and len(path.poses) > 5
        loop = {kv.key: kv.value for kv in got["loops"][0].status[0].values}
        assert int(loop["inliers"]) >= 20 and int(loop["match_stamp_ns"]) < int(loop["query_stamp_ns"])


def test_vigs_slam_node_refuses_an_unreadable_vocabulary(ros_env, tmp_path) -> None:
    """A loop_closure.vocabulary that is not a vocabulary stops the node at start-up with a message naming the
    parameter (not its worker thread later, mid-run)."""
    bad = tmp_path / "vocab.npz"
    bad.write_bytes(b"not a vocabulary")
    proc = subprocess.run([sys.executable, "-m", "genie4d_ros.nodes.vigs_slam", "--ros-args", "-p",
                           "loop_closure.enable:=true", "-p", f"loop_closure.vocabulary:={bad}"],
                          env=ros_env, capture_output=True, text=True, timeout=60)
    assert proc.returncode != 0
    assert "loop_closure.vocabulary" in proc.stderr + proc.stdout and "not a genie4d place vocabulary" in \
        proc.stderr + proc.stdout, proc.stderr[-2000:]


def _replay_with_diagnostics(ros_env, rclpy_context, *slam_args: str) -> tuple[subprocess.Popen, str, list, list]:
    """One replay of the sample into vigs_slam (``slam_args``): (the node's process, its output, its /diagnostics
    statuses, the /tf messages)."""
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.executors import SingleThreadedExecutor
    from tf2_msgs.msg import TFMessage

    node = rclpy.create_node("vigs_slam_place_map_test", context=rclpy_context)
    diag, tf = [], []
    node.create_subscription(DiagnosticArray, "/diagnostics",
                             lambda m: diag.extend(s for s in m.status if s.name == "genie4d/vigs_slam"), 10)
    node.create_subscription(TFMessage, "/tf", tf.append, 200)
    executor = SingleThreadedExecutor(context=rclpy_context)
    executor.add_node(node)
    slam, ingest = _start(ros_env, *slam_args)
    try:
        spin_while_running(executor, ingest, 90, linger_s=3.0)
    finally:
        out = _stop(slam, ingest, executor, node)
    return slam, out, diag, tf


def test_vigs_slam_node_saves_a_place_map_and_localises_in_it(ros_env, rclpy_context, tmp_path) -> None:
    """With loop closure the node's saved map (trajectory_path at shutdown, as ~/save_map) includes the place map
    ``<stem>_places/``; a second run with loop_closure.map_path loads it and localises in it (loop_localised), with
    map -> odom beside every odom -> base_link. (How fast and how well on a later run through the same place:
    ``genie4d eval vio --load-map``, benchmarks/bench_loop_closure.py.)"""
    from genie4d_core.slam.loop.place_map import read_place_map

    first = tmp_path / "run1.txt"
    slam, out, _diag, _tf = _replay_with_diagnostics(
        ros_env, rclpy_context, "-p", "map.enable:=false", "-p", "loop_closure.enable:=true",
        "-p", f"trajectory_path:={first}")
    assert slam.returncode == 0, out[-3000:]
    saved = read_place_map(tmp_path / "run1_places")
    assert len(saved.keyframes) > 5 and sum(len(k.lm_desc) for k in saved.keyframes) > 100
    slam, out, diag, tf = _replay_with_diagnostics(
        ros_env, rclpy_context, "-p", "map.enable:=false", "-p", "loop_closure.enable:=true",
        "-p", f"loop_closure.map_path:={tmp_path / 'run1_places'}")
    assert slam.returncode == 0, out[-3000:]
    last = {kv.key: kv.value for kv in diag[-1].values}
    assert int(last["loop_map_keyframes"]) == len(saved.keyframes), last
    assert last["loop_localised"] == "True" and int(last["loop_joins"]) >= 1, last
    pairs = [(t.header.frame_id, t.child_frame_id) for m in tf for t in m.transforms]
    assert pairs.count(("odom", "base_link")) > 50 and pairs.count(("map", "odom")) == pairs.count(
        ("odom", "base_link"))


def test_vigs_slam_node_refuses_a_bad_place_map(ros_env, tmp_path) -> None:
    """A loop_closure.map_path that is not a place map stops the node at start-up, naming the parameter."""
    (tmp_path / "places.json").write_text('{"format": "something else"}')
    proc = subprocess.run([sys.executable, "-m", "genie4d_ros.nodes.vigs_slam", "--ros-args", "-p",
                           "loop_closure.enable:=true", "-p", f"loop_closure.map_path:={tmp_path}"],
                          env=ros_env, capture_output=True, text=True, timeout=60)
    assert proc.returncode != 0
    text = proc.stderr + proc.stdout
    assert "loop_closure.map_path" in text and "not a genie4d-place-map" in text, text[-2000:]
