"""The ingest node replays a bag over real DDS: every image, CameraInfo, IMU sample and /clock tick arrives, with
the source's stamps and values, REP-145 covariances, and the camera mount on /tf_static."""
from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from helpers import run_node_collecting, write_bag, write_video

pytestmark = pytest.mark.ros


def test_ingest_replays_every_message(ros_env, rclpy_context, tmp_path) -> None:
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import CameraInfo, Image, Imu
    from tf2_msgs.msg import TFMessage

    from genie4d_ros import conversions as conv

    cam, imu, images = write_bag(tmp_path / "in.mcap", bad_imu_at=7)
    node = rclpy.create_node("ingest_test_listener", context=rclpy_context)
    got: dict[str, list] = {k: [] for k in ("image", "info", "depth", "imu", "clock", "tf")}
    reliable = QoSProfile(depth=500, reliability=ReliabilityPolicy.RELIABLE)
    node.create_subscription(Image, "camera/image_raw", got["image"].append, reliable)
    node.create_subscription(CameraInfo, "camera/camera_info", got["info"].append, reliable)
    node.create_subscription(Image, "camera/depth/image_raw", got["depth"].append, reliable)
    node.create_subscription(Imu, "imu/data_raw", got["imu"].append, reliable)
    node.create_subscription(Clock, "/clock", got["clock"].append, reliable)
    node.create_subscription(TFMessage, "/tf_static", got["tf"].append,
                             QoSProfile(depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL,
                                        reliability=ReliabilityPolicy.RELIABLE))
    executor = SingleThreadedExecutor(context=rclpy_context)
    executor.add_node(node)
    # wait_for_subscribers: the replay starts once discovery has matched our IMU and image subscriptions
    code, out = run_node_collecting(executor, node, ["genie4d_ros.nodes.ingest", "--ros-args",
                                                     "-p", f"path:={tmp_path / 'in.mcap'}", "-p", "rate:=0.5",
                                                     "-p", "wait_for_subscribers:=1"], ros_env)
    assert code == 0, out
    if not got["imu"] or conv.ns_from_time(got["imu"][0].header.stamp) != imu[0].t_ns:
        pytest.fail(f"replay started before discovery matched: {len(got['imu'])} IMU messages\n{out}")
    assert len(got["imu"]) == len(imu), out
    assert [conv.ns_from_time(m.header.stamp) for m in got["imu"]] == [s.t_ns for s in imu]
    back = conv.msg_to_imu(got["imu"][3])
    assert np.allclose(back.gyro_radps, imu[3].gyro_radps) and np.allclose(back.accel_mps2, imu[3].accel_mps2)
    assert got["imu"][0].orientation_covariance[0] == -1.0 and got["imu"][0].header.frame_id == "imu_link"
    assert len(got["image"]) == len(images) and len(got["info"]) == len(images) and len(got["depth"]) == len(images)
    frame = conv.msg_to_image(got["image"][2])
    assert np.array_equal(frame.image, images[2].image) and frame.t_ns == images[2].t_ns
    assert got["info"][0].k[0] == cam.fx and got["info"][0].header.frame_id == "camera_optical_frame"
    assert len(got["clock"]) == len(imu)
    tf = {t.child_frame_id: t for t in got["tf"][-1].transforms}
    assert set(tf) == {"imu_link", "camera_optical_frame"}
    assert np.allclose(conv.transform_to_matrix(tf["camera_optical_frame"]), cam.T_body_cam, atol=1e-9)
    assert "non_finite" in out, "the dropped NaN sample is logged"


def test_ingest_refuses_unknown_source_and_missing_path(ros_env) -> None:
    for args, message in ((["-p", "source:=webcam", "-p", "path:=x"], "source: 'webcam' is not available"),
                          ([], "parameter 'path' is required"),
                          (["-p", "path:=/no/such.mcap"], "no such file"),
                          (["-p", "source:=camera", "-p", "path:=/no/such.mp4"], "no such video file"),
                          (["-p", "source:=camera", "-p", "path:=/dev/video0", "-p", "rate:=2.0"],
                           "plays at rate 1.0")):
        proc = subprocess.run([sys.executable, "-m", "genie4d_ros.nodes.ingest", "--ros-args", *args], env=ros_env,
                              capture_output=True, text=True, timeout=60)
        assert proc.returncode == 2 and message in proc.stderr, proc.stderr


def test_ingest_camera_source_publishes_a_video_file(ros_env, rclpy_context, tmp_path) -> None:
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import CameraInfo, Image, Imu

    from genie4d_ros import conversions as conv

    write_video(tmp_path / "clip.avi", frames=10)
    node = rclpy.create_node("ingest_camera_listener", context=rclpy_context)
    got: dict[str, list] = {"image": [], "info": []}
    reliable = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
    node.create_subscription(Image, "camera/image_raw", got["image"].append, reliable)
    node.create_subscription(CameraInfo, "camera/camera_info", got["info"].append, reliable)
    node.create_subscription(Imu, "imu/data_raw", lambda m: None, reliable)  # wait_for_subscribers counts both
    executor = SingleThreadedExecutor(context=rclpy_context)
    executor.add_node(node)
    code, out = run_node_collecting(executor, node, ["genie4d_ros.nodes.ingest", "--ros-args", "-p", "source:=camera",
                                                     "-p", f"path:={tmp_path / 'clip.avi'}",
                                                     "-p", "camera_hfov_deg:=90.0", "-p", "wait_for_subscribers:=1"],
                                    ros_env)
    assert code == 0, out
    assert len(got["image"]) == 10 and len(got["info"]) == 10, out
    frame = conv.msg_to_image(got["image"][3])
    assert frame.encoding == "rgb8" and frame.image.shape == (64, 96, 3)
    assert got["info"][0].k[0] == pytest.approx(48.0) and "assuming a pinhole" in out
    stamps = [conv.ns_from_time(m.header.stamp) for m in got["image"]]
    assert np.all(np.diff(stamps) > 0)


def test_ingest_waits_for_the_recorder_then_replays_anyway_with_a_warning(ros_env, tmp_path) -> None:
    """``wait_for_recorded_topics``: no node named 'recorder' subscribes to the topic, so the replay starts after
    ``wait_timeout_s`` and says which topic was not recorded (it never hangs)."""
    write_bag(tmp_path / "in.mcap")
    proc = subprocess.run([sys.executable, "-m", "genie4d_ros.nodes.ingest", "--ros-args", "-p",
                           f"path:={tmp_path / 'in.mcap'}", "-p", "wait_for_recorded_topics:=/genie4d/odometry",
                           "-p", "wait_timeout_s:=1.0"], env=ros_env, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    log = proc.stdout + proc.stderr
    assert "the recorder does not record /genie4d/odometry yet" in log, log
    assert "replay finished" in log, log


def test_replay_waits_for_ready_nodes_and_names_the_one_that_never_is(ros_env, rclpy_context, tmp_path) -> None:
    """wait_for_ready_nodes: a node that is ready lets the replay start; one that never reports ready (here: no such
    node) ends the replay before it starts, exit status 2 and an error naming it, nothing published."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import Image, Imu

    from genie4d_ros.health import HealthCounts, NodeHealth

    _, imu, _ = write_bag(tmp_path / "in.mcap")
    got: list = []

    def replay_beside_a_ready_peer(*params: str) -> tuple[int, str]:
        node = rclpy.create_node("ready_peer", context=rclpy_context)
        node.create_subscription(Imu, "imu/data_raw", got.append, QoSProfile(depth=500,
                                                                             reliability=ReliabilityPolicy.RELIABLE))
        node.create_subscription(Image, "camera/image_raw", lambda m: None, 10)  # wait_for_subscribers counts both
        NodeHealth(node, HealthCounts).ready()
        executor = SingleThreadedExecutor(context=rclpy_context)
        executor.add_node(node)
        args = ["genie4d_ros.nodes.ingest", "--ros-args", "-p", f"path:={tmp_path / 'in.mcap'}"]
        for p in params:
            args += ["-p", p]
        return run_node_collecting(executor, node, args, ros_env)

    # 6 s: on a loaded CI machine DDS discovery of the ready peer's latched state has taken more than 2 s
    code, out = replay_beside_a_ready_peer("ready_timeout_s:=6.0", "wait_for_ready_nodes:=ready_peer,ghost")
    assert code == 2, out
    assert "not ready after 6 s: ghost (never seen)" in out and "ready_peer" not in out.split("not ready")[1], out
    assert not got, "nothing replayed"

    code, out = replay_beside_a_ready_peer("wait_for_ready_nodes:=ready_peer", "wait_for_subscribers:=1")
    assert code == 0, out
    assert "graph ready after" in out and len(got) == len(imu), out
