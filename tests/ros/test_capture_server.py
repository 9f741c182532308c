"""The ingest node's ``capture`` source over real DDS: the desktop client streams the bundled bag through the
capture protocol and the node publishes every frame and IMU sample, with consistent stamps, CameraInfo from the
locked intrinsics and the camera mount on /tf_static — while a client with a wrong token is turned away."""
from __future__ import annotations

import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from helpers import spin_while_running

from genie4d_core.capture.client import (
    CaptureClient,
    CaptureClientError,
    RecordingClock,
    first_stamp_ns,
    intrinsics_from_camera,
    recording_samples,
    stream_samples,
)
from genie4d_core.io import open_source
from genie4d_core.types import ImageFrame, ImuSample

pytestmark = pytest.mark.ros
BAG = Path(__file__).resolve().parents[2] / "bags" / "euroc_synth_10s.mcap"
TOKEN = "test-token-0123456789"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def connect_when_up(url: str, make, timeout: float = 20.0) -> CaptureClient:
    deadline = time.monotonic() + timeout
    while True:
        client = make()
        try:
            client.connect()
            return client
        except CaptureClientError as exc:
            if "refused the session" in str(exc) or time.monotonic() > deadline:
                raise
            time.sleep(0.2)


def test_capture_server_publishes_the_streamed_bag(ros_env, rclpy_context, tmp_path) -> None:
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import CameraInfo, Image, Imu
    from tf2_msgs.msg import TFMessage

    from genie4d_ros import conversions as conv

    source = open_source(BAG)
    cam = source.cameras["cam0"]
    bag_imu = [s for s in source if isinstance(s, ImuSample)]
    source = open_source(BAG)
    bag_frames = [s for s in source if isinstance(s, ImageFrame) and s.sensor == "cam0"]

    node = __import__("rclpy").create_node("capture_test_listener", context=rclpy_context)
    got: dict[str, list] = {k: [] for k in ("image", "info", "imu", "tf")}
    reliable = QoSProfile(depth=3000, reliability=ReliabilityPolicy.RELIABLE)
    node.create_subscription(Image, "camera/image_raw", got["image"].append, reliable)
    node.create_subscription(CameraInfo, "camera/camera_info", got["info"].append, reliable)
    node.create_subscription(Imu, "imu/data_raw", got["imu"].append, reliable)
    node.create_subscription(TFMessage, "/tf_static", got["tf"].append,
                             QoSProfile(depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL,
                                        reliability=ReliabilityPolicy.RELIABLE))
    executor = SingleThreadedExecutor(context=rclpy_context)
    executor.add_node(node)
    port = free_port()
    proc = subprocess.Popen([sys.executable, "-m", "genie4d_ros.nodes.ingest", "--ros-args",
                             "-p", "source:=capture", "-p", f"capture_port:={port}", "-p", f"capture_token:={TOKEN}",
                             "-p", "capture_exit_after_sessions:=1",
                             # a 4x replay runs its "device clock" 4x fast: keep the recording's stamps
                             "-p", "capture_stamps:=device", "-p", "image_queue_depth:=100"],
                            env=ros_env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    url = f"ws://127.0.0.1:{port}/ws"
    try:
        # wait until the node's publishers are matched with our subscriptions (discovery), then stream
        deadline = time.monotonic() + 20.0
        while time.monotonic() < deadline and node.count_publishers("imu/data_raw") == 0:
            executor.spin_once(timeout_sec=0.05)
        end = time.monotonic() + 1.0
        while time.monotonic() < end:
            executor.spin_once(timeout_sec=0.05)
        _, rate_hz, samples = recording_samples(BAG)
        client = connect_when_up(url, lambda: CaptureClient(url, TOKEN, intrinsics_from_camera(cam),
                                                            imu_rate_hz=rate_hz, frame_encoding="mono8",
                                                            device_clock_ns=RecordingClock(first_stamp_ns(BAG), 4.0)))
        # a wrong token is refused while the good session streams (max_sessions 1 is not what stops it)
        with pytest.raises(CaptureClientError, match="bad_token"):
            CaptureClient(url, "wrong-token-xxxxxxxx", intrinsics_from_camera(cam)).connect()
        stream_samples(client, samples, rate=4.0)
        result = client.close()
        assert result.summary is not None, "the server sends a summary after delivering everything"
        spin_while_running(executor, proc, 30.0, linger_s=1.0)
    finally:
        if proc.poll() is None:
            proc.terminate()
        out = proc.communicate(timeout=10)[0]
    assert proc.returncode == 0, out
    # The session's end is accounted without an error (its counters reach the node's counts and its log).
    assert "Traceback" not in out and "KeyError" not in out, out
    assert "capture session" in out and "ended:" in out, out
    assert result.frames_sent == len(bag_frames) and result.imu_sent == len(bag_imu)
    assert result.summary["frames_published"] == len(bag_frames), result.summary
    assert len(got["image"]) == len(bag_frames), out
    assert len(got["info"]) == len(bag_frames)
    assert len(got["imu"]) == len(bag_imu), out

    # stamps: the recording's own, in order, for both streams (host alignment is tested in tests/core/capture)
    img_t = [conv.ns_from_time(m.header.stamp) for m in got["image"]]
    imu_t = [conv.ns_from_time(m.header.stamp) for m in got["imu"]]
    assert img_t == [f.t_ns for f in bag_frames]
    assert imu_t == [s.t_ns for s in bag_imu]
    # content: pixels and IMU values survive the protocol, CameraInfo carries the locked intrinsics
    np.testing.assert_array_equal(conv.msg_to_image(got["image"][17]).image, bag_frames[17].image)
    np.testing.assert_allclose(conv.msg_to_imu(got["imu"][100]).accel_mps2, bag_imu[100].accel_mps2, rtol=1e-6)
    info = got["info"][0]
    assert (info.width, info.height) == (cam.width, cam.height)
    np.testing.assert_allclose([info.k[0], info.k[4], info.k[2], info.k[5]], [cam.fx, cam.fy, cam.cx, cam.cy])
    assert info.distortion_model == "plumb_bob"
    assert got["image"][0].header.frame_id == "camera_optical_frame" and got["imu"][0].header.frame_id == "imu_link"
    tf = {t.child_frame_id: conv.transform_to_matrix(t) for m in got["tf"] for t in m.transforms}
    np.testing.assert_allclose(tf["camera_optical_frame"], cam.T_body_cam, atol=1e-6)
    assert "rejected" in out or "bad_token" in out


def test_capture_server_command_ends_a_recorded_session(ros_env, tmp_path) -> None:
    """The standalone commands, as a user runs them: `genie4d capture-server --record-dir D` and `genie4d capture
    --bag`. The session ends cleanly (its counters in the log, nothing dropped), the server exits 0 after it, and
    the session's MCAP opens with every frame."""
    import ast

    port = free_port()
    record_dir = tmp_path / "sessions"
    server = subprocess.Popen([sys.executable, "-m", "genie4d_ros.cli", "capture-server", "--port", str(port),
                               "--token", TOKEN, "--record-dir", str(record_dir), "--exit-after-sessions", "1",
                               "--stamps", "device"], env=ros_env, stdout=subprocess.PIPE,
                              stderr=subprocess.STDOUT, text=True)
    try:
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            with socket.socket() as s:
                if s.connect_ex(("127.0.0.1", port)) == 0:
                    break
            time.sleep(0.2)
        client = subprocess.run([sys.executable, "-m", "genie4d_ros.cli", "capture", "--bag", str(BAG), "--server",
                                 f"ws://127.0.0.1:{port}", "--token", TOKEN, "--rate", "4"], env=ros_env,
                                capture_output=True, text=True, timeout=120)
        out = server.communicate(timeout=60)[0]
    finally:
        if server.poll() is None:
            server.kill()
            server.communicate()
    assert client.returncode == 0, client.stdout + client.stderr
    assert server.returncode == 0, out
    assert "Traceback" not in out and "KeyError" not in out, out
    ended = [ln for ln in out.splitlines() if "capture session" in ln and "ended:" in ln]
    assert len(ended) == 1, out
    counters = ast.literal_eval(ended[0].split("ended: ", 1)[1])
    n_frames = sum(isinstance(s, ImageFrame) and s.sensor == "cam0" for s in open_source(BAG))
    assert counters["frames_published"] == n_frames, counters
    assert all(v == 0 for k, v in counters.items() if "dropped" in k or k == "messages_rejected"), counters
    recordings = sorted(record_dir.rglob("*.mcap"))
    assert len(recordings) == 1, list(record_dir.rglob("*"))
    with open_source(recordings[0], require_calibration=False) as src:
        assert sum(isinstance(s, ImageFrame) for s in src) == n_frames
