"""genie4d_msgs and tf2_msgs over real DDS between two processes: publish here, a child process echoes,
the echo must equal what was sent (so both serialisation directions and type support work)."""
from __future__ import annotations

import subprocess
import sys
import time
import uuid
from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.ros

PEER = Path(__file__).with_name("echo_peer.py")


def make_action_token():
    from genie4d_msgs.msg import ActionToken

    msg = ActionToken(action=5, codebook_size=8, probabilities=[0.05, 0.05, 0.1, 0.1, 0.1, 0.5, 0.05, 0.05],
                      source=ActionToken.SOURCE_PLANNER, horizon=12)
    msg.header.stamp.sec, msg.header.stamp.nanosec = 1_700_000_000, 123_456_789
    msg.header.frame_id = "odom"
    return msg


def make_keyframe():
    from genie4d_msgs.msg import Keyframe

    rng = np.random.default_rng(7)
    height, width = 48, 64
    msg = Keyframe(keyframe_id=2**40 + 3)
    msg.header.stamp.sec, msg.header.frame_id = 42, "odom"
    msg.image.height, msg.image.width, msg.image.encoding, msg.image.step = height, width, "rgb8", 3 * width
    msg.image.data = rng.integers(0, 256, size=height * width * 3, dtype=np.uint8).tobytes()
    depth_m = rng.uniform(0.3, 8.0, size=(height, width)).astype(np.float32)
    msg.depth.height, msg.depth.width, msg.depth.encoding, msg.depth.step = height, width, "32FC1", 4 * width
    msg.depth.data = depth_m.tobytes()
    info = msg.camera_info
    info.height, info.width, info.distortion_model = height, width, "plumb_bob"
    info.d = [-0.28, 0.07, 0.0002, 0.00002, 0.0]
    info.k = [45.8, 0.0, 32.0, 0.0, 45.9, 24.0, 0.0, 0.0, 1.0]
    info.r = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
    info.p = [45.8, 0.0, 32.0, 0.0, 0.0, 45.9, 24.0, 0.0, 0.0, 0.0, 1.0, 0.0]
    msg.pose.header.frame_id = "odom"
    msg.pose.pose.position.x, msg.pose.pose.position.y, msg.pose.pose.position.z = 1.5, -0.25, 0.75
    msg.pose.pose.orientation.x, msg.pose.pose.orientation.w = 0.6, 0.8
    return msg


def make_tf_message():
    from geometry_msgs.msg import TransformStamped
    from tf2_msgs.msg import TFMessage

    transforms = []
    for parent, child, x in (("odom", "base_link", 1.0), ("base_link", "camera_optical_frame", 0.1)):
        t = TransformStamped()
        t.header.frame_id, t.child_frame_id = parent, child
        t.header.stamp.sec = 10
        t.transform.translation.x = x
        t.transform.rotation.z, t.transform.rotation.w = 0.6, 0.8
        transforms.append(t)
    return TFMessage(transforms=transforms)


CASES = [
    ("genie4d_msgs/msg/ActionToken", make_action_token),
    ("genie4d_msgs/msg/Keyframe", make_keyframe),
    ("tf2_msgs/msg/TFMessage", make_tf_message),
]


def test_round_trip_through_a_second_process(ros_env, rclpy_context) -> None:
    import rclpy
    from rclpy.executors import SingleThreadedExecutor

    prefix = f"/genie4d_test_{uuid.uuid4().hex[:8]}"
    peer = subprocess.Popen([sys.executable, str(PEER), prefix, *[name for name, _ in CASES]], env=ros_env,
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    node = rclpy.create_node("genie4d_test_roundtrip", context=rclpy_context)
    executor = SingleThreadedExecutor(context=rclpy_context)
    executor.add_node(node)
    sent = [make() for _, make in CASES]
    received: dict[int, object] = {}
    publishers = []
    for i, msg in enumerate(sent):
        publishers.append(node.create_publisher(type(msg), f"{prefix}/in/t{i}", 10))
        node.create_subscription(type(msg), f"{prefix}/out/t{i}", lambda m, i=i: received.setdefault(i, m), 10)
    try:
        assert peer.stdout.readline().strip() == "ready", peer.stderr.read()
        deadline = time.monotonic() + 30.0
        while len(received) < len(sent) and time.monotonic() < deadline:
            for i, (pub, msg) in enumerate(zip(publishers, sent, strict=True)):
                if i not in received:
                    pub.publish(msg)  # re-sent until discovery has matched both ends
            executor.spin_once(timeout_sec=0.1)
    finally:
        peer.stdin.close()
        peer.wait(timeout=10)
        executor.shutdown()
        node.destroy_node()
    assert sorted(received) == list(range(len(sent))), f"echoed only {sorted(received)} of {len(sent)}"
    for (name, _), out, back in zip(CASES, sent, [received[i] for i in range(len(sent))], strict=True):
        assert back == out, f"{name} changed on the round trip"
    assert bytes(received[1].image.data) == bytes(sent[1].image.data)
    assert np.frombuffer(bytes(received[1].depth.data), np.float32).shape == (48 * 64,)


def test_action_token_constants_and_defaults() -> None:
    from genie4d_msgs.msg import ActionToken

    assert (ActionToken.SOURCE_USER, ActionToken.SOURCE_PLANNER, ActionToken.SOURCE_INFERRED) == (
        "user", "planner", "inferred")
    msg = ActionToken()
    assert msg.horizon == 0 and list(msg.probabilities) == []


def test_tf_message_has_the_upstream_type_name() -> None:
    """Wire compatibility with a real ROS install needs the upstream type name and field."""
    from rclpy.type_support import check_for_type_support
    from tf2_msgs.msg import TFMessage

    check_for_type_support(TFMessage)
    assert TFMessage.__module__.startswith("tf2_msgs.msg")
    assert list(TFMessage.get_fields_and_field_types()) == ["transforms"]
    assert TFMessage.get_fields_and_field_types()["transforms"] == "sequence<geometry_msgs/TransformStamped>"
