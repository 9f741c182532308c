"""Two graphs on one host with different ROS_DOMAIN_IDs do not cross-talk."""
from __future__ import annotations

import subprocess
import sys
import time

import pytest

pytestmark = pytest.mark.ros


def test_two_domains_do_not_cross_talk(ros_env, rclpy_context, tmp_path) -> None:
    import rclpy
    from helpers import write_bag
    from rclpy.executors import SingleThreadedExecutor
    from sensor_msgs.msg import Image, Imu

    write_bag(tmp_path / "in.mcap", n_imu=200)
    mine = int(ros_env["ROS_DOMAIN_ID"])
    other_env = {**ros_env, "ROS_DOMAIN_ID": str(mine % 100 + 101)}  # 101..200: never the same as ours
    node = rclpy.create_node("isolation_listener", context=rclpy_context)
    got: list = []
    node.create_subscription(Imu, "imu/data_raw", got.append, 500)
    node.create_subscription(Image, "camera/image_raw", lambda m: None, 10)  # ingest waits for both kinds
    executor = SingleThreadedExecutor(context=rclpy_context)
    executor.add_node(node)
    args = [sys.executable, "-m", "genie4d_ros.nodes.ingest", "--ros-args", "-p", f"path:={tmp_path / 'in.mcap'}",
            "-p", "rate:=2.0"]
    other = subprocess.Popen([*args, "-p", "wait_for_subscribers:=0"], env=other_env, stdout=subprocess.DEVNULL,
                             stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 30
        while other.poll() is None and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.05)
        assert other.returncode == 0
        assert got == [], "a replay on another domain reached us"
        ours = subprocess.run([*args, "-p", "wait_for_subscribers:=1"], env=ros_env, capture_output=True, timeout=60)
        assert ours.returncode == 0
        end = time.monotonic() + 2
        while time.monotonic() < end:
            executor.spin_once(timeout_sec=0.05)
    finally:
        if other.poll() is None:
            other.kill()
        executor.shutdown()
        node.destroy_node()
    assert len(got) > 150, "our own domain's replay arrives (the listener works)"
