"""The phone web client in a real headless Chromium (fake camera, injected DeviceMotion) streaming to the ingest
node's capture source: Image, CameraInfo and Imu messages arrive on the ROS topics."""
from __future__ import annotations

import socket
import subprocess
import sys
import time

import numpy as np
import pytest
from helpers import CHROMIUM, close_browser, open_capture_page, start_phone_stream

pytestmark = [pytest.mark.ros, pytest.mark.skipif(CHROMIUM is None, reason="no chromium (apt-get install chromium)")]

TOKEN = "browser-ros-token-123456"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_browser_stream_reaches_the_ros_topics(ros_env, rclpy_context) -> None:
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import CameraInfo, Image, Imu

    from genie4d_ros import conversions as conv

    node = rclpy.create_node("browser_ros_listener", context=rclpy_context)
    got: dict[str, list] = {"image": [], "info": [], "imu": []}
    qos = QoSProfile(depth=500, reliability=ReliabilityPolicy.RELIABLE)
    node.create_subscription(Image, "camera/image_raw", got["image"].append, qos)
    node.create_subscription(CameraInfo, "camera/camera_info", got["info"].append, qos)
    node.create_subscription(Imu, "imu/data_raw", got["imu"].append, qos)
    executor = SingleThreadedExecutor(context=rclpy_context)
    executor.add_node(node)
    port = free_port()
    ingest = subprocess.Popen([sys.executable, "-m", "genie4d_ros.nodes.ingest", "--ros-args", "-p", "source:=capture",
                               "-p", f"capture_port:={port}", "-p", f"capture_token:={TOKEN}",
                               "-p", "capture_exit_after_sessions:=1"],
                              env=ros_env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    browser = profile = None
    try:
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline and node.count_publishers("imu/data_raw") == 0:
            executor.spin_once(timeout_sec=0.05)
        deadline = time.monotonic() + 20
        while True:  # the server comes up with the node
            try:
                browser, profile, cdp = open_capture_page(port, TOKEN)
                break
            except Exception:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.3)
        start_phone_stream(cdp)
        deadline = time.monotonic() + 30
        while (len(got["image"]) < 10 or len(got["imu"]) < 50) and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.05)
        cdp.js("document.getElementById('stop').click(); true")
        end = time.monotonic() + 15
        while ingest.poll() is None and time.monotonic() < end:
            executor.spin_once(timeout_sec=0.05)
        cdp.ws.close()
    finally:
        if browser is not None:
            close_browser(browser, profile)
        if ingest.poll() is None:
            ingest.terminate()
        out = ingest.communicate(timeout=20)[0]
        executor.shutdown()
        node.destroy_node()
    assert len(got["image"]) >= 10 and len(got["imu"]) >= 50, (len(got["image"]), len(got["imu"]), out[-2000:])
    frame = conv.msg_to_image(got["image"][-1])
    info = got["info"][-1]
    assert frame.encoding == "rgb8" and (frame.width, frame.height) == (info.width, info.height) and info.k[0] > 0
    assert frame.image.std() > 0, "the fake camera's picture, not a blank frame"
    imu = conv.msg_to_imu(got["imu"][-1])
    # W3C DeviceMotion: beta is the rate about the device x axis, gamma about y, alpha about z
    assert abs(imu.accel_mps2[1] - 9.7) < 1e-3 and np.allclose(imu.gyro_radps, np.deg2rad([20, 30, 10]), atol=1e-3)
    stamps = [conv.ns_from_time(m.header.stamp) for m in got["imu"]]
    assert stamps == sorted(stamps), "host-aligned stamps increase"
