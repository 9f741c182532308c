"""The semantic4d node alone: keyframes of a synthetic sequence in, labelled 4D points out (field layout, frame,
finite values, stable track ids, times relative to the stamp), latched label names, a malformed keyframe dropped and
counted in /diagnostics while the node keeps running."""
from __future__ import annotations

import json
import subprocess
import sys
import time

import numpy as np
import pytest

pytestmark = pytest.mark.ros


def keyframes(n: int, bad_at: int):
    from genie4d_msgs.msg import Keyframe

    from genie4d_core.geometry import matrix_to_quat_xyzw
    from genie4d_core.synth import generate
    from genie4d_core.types import CameraModel, ImageFrame
    from genie4d_ros import conversions as conv

    seq = generate("tum-dynamic", 1000, 2.0, resolution_scale=0.25, distort=False)
    c = seq.camera
    cam = CameraModel("cam0", c.width, c.height, c.fx, c.fy, c.cx, c.cy)
    out = []
    for k in range(n):
        f = seq.render_frame(3 * k)
        kf = Keyframe(keyframe_id=k)
        kf.header.stamp = conv.time_from_ns(f.t_ns)
        kf.header.frame_id = "odom"
        kf.image = conv.image_to_msg(ImageFrame(f.t_ns, f.image, "rgb8", "cam0", "camera_optical_frame"))
        kf.camera_info = conv.camera_to_info(cam, f.t_ns)
        kf.pose.header = kf.header
        T = f.T_world_cam
        q = matrix_to_quat_xyzw(T[:3, :3])
        kf.pose.pose.position.x, kf.pose.pose.position.y, kf.pose.pose.position.z = (float(x) for x in T[:3, 3])
        o = kf.pose.pose.orientation
        o.x, o.y, o.z, o.w = (float(x) for x in q)
        if k == bad_at:
            kf.image.step = 3  # truncated rows: the node must drop it
        out.append(kf)
    return out


def _start_node(node, rclpy_context, ros_env, params: list[str]):
    """(executor spinning the test's ``node``, the semantic4d node's process, spin_until(cond, timeout_s))."""
    from rclpy.executors import SingleThreadedExecutor

    executor = SingleThreadedExecutor(context=rclpy_context)
    executor.add_node(node)
    proc = subprocess.Popen([sys.executable, "-m", "genie4d_ros.nodes.semantic4d", "--ros-args", *params],
                            env=ros_env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)

    def spin_until(cond, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while not cond() and time.monotonic() < deadline and proc.poll() is None:
            executor.spin_once(timeout_sec=0.05)

    return executor, proc, spin_until


def test_semantic4d_node(ros_env, rclpy_context) -> None:
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
    from genie4d_msgs.msg import Keyframe
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import PointCloud2, PointField
    from std_msgs.msg import String

    from genie4d_core.semantic4d.infer import DYNAMIC_LABELS
    from genie4d_ros import conversions as conv
    from genie4d_ros.health import STATE_TOPIC, WATCH_QOS, state_values

    n, bad_at = 6, 2
    msgs = keyframes(n, bad_at)
    node = rclpy.create_node("semantic4d_test", context=rclpy_context)
    got: dict[str, list] = {"points": [], "labels": [], "diag": []}
    node.create_subscription(PointCloud2, "genie4d/points4d", got["points"].append, 20)
    latched = QoSProfile(depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL, reliability=ReliabilityPolicy.RELIABLE)
    node.create_subscription(String, "genie4d/labels", got["labels"].append, latched)
    node.create_subscription(DiagnosticArray, "/diagnostics",
                             lambda m: got["diag"].extend(s for s in m.status if s.name == "genie4d/semantic4d"), 10)
    got["state"] = []
    node.create_subscription(DiagnosticStatus, STATE_TOPIC, got["state"].append, WATCH_QOS)
    pub = node.create_publisher(Keyframe, "genie4d/keyframe",
                                QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE))
    executor, proc, spin_until = _start_node(node, rclpy_context, ros_env, [
        "-p", "max_points:=2000", "-p", "clip_window:=2", "-p", "reanchor_every:=4"])

    try:
        spin_until(lambda: pub.get_subscription_count() > 0 and got["labels"], 40)
        for m in msgs:  # spaced so that the bounded queue never overflows: every good keyframe gives a message
            pub.publish(m)
            spin_until(lambda: False, 0.4)
        spin_until(lambda: len(got["points"]) >= n - 1 and any(_value(d, "published") == str(n - 1)
                                                            for d in got["diag"]), 30)
        spin_until(lambda: got["state"] and state_values(got["state"][-1])["messages_out"] == str(n - 1), 5)
        alive = proc.poll() is None
    finally:
        proc.terminate()
        out = proc.communicate(timeout=20)[0]
        executor.shutdown()
        node.destroy_node()
    assert alive and proc.returncode == 0, out
    names = json.loads(got["labels"][0].data)
    assert names["field"] == "label" and names["labels"][7] == {"id": 7, "name": "cyclist"}
    assert len(got["points"]) == n - 1, out
    first = got["points"][0]
    assert [(f.name, f.datatype) for f in first.fields] == [
        ("x", PointField.FLOAT32), ("y", PointField.FLOAT32), ("z", PointField.FLOAT32), ("t", PointField.FLOAT32),
        ("track_id", PointField.UINT32), ("label", PointField.UINT8), ("confidence", PointField.FLOAT32),
        ("rgb", PointField.FLOAT32)]
    assert first.header.frame_id == "odom" and first.point_step == 32
    good = [m for k, m in enumerate(msgs) if k != bad_at]
    assert [p.header.stamp for p in got["points"]] == [m.header.stamp for m in good]
    clouds = [conv.cloud_to_structured(p) for p in got["points"]]
    for c in clouds:
        surface_dynamic = (c["track_id"] == 0) & np.isin(c["label"], DYNAMIC_LABELS)
        assert 0 < len(c) - surface_dynamic.sum() <= 2000  # max_points, plus the surface's dynamic pixels
        for f in ("x", "y", "z", "t", "confidence"):
            assert np.isfinite(c[f]).all(), f
        assert (c["t"] <= 0).all() and (c["label"] < 9).all()
        assert ((c["confidence"] >= 0) & (c["confidence"] <= 1)).all()
        assert np.abs(np.stack([c["x"], c["y"], c["z"]])).max() < 200.0
    # the second message holds the newest slice (t = 0) and the previous keyframe's (t < 0), same tracks, and the
    # newest keyframe's own surface (t = 0, track_id 0)
    tracks = [c[c["track_id"] != 0] for c in clouds]
    assert all(((c["track_id"] == 0) & (c["t"] == 0)).sum() == (c["track_id"] == 0).sum() > 0 for c in clouds)
    newest, older = tracks[1][tracks[1]["t"] == 0], tracks[1][tracks[1]["t"] < 0]
    assert len(older) and set(older["track_id"]) == set(newest["track_id"]) == set(tracks[0]["track_id"])
    # re-anchored after 4 keyframes: new track ids
    assert not set(tracks[4]["track_id"][tracks[4]["t"] == 0]) & set(tracks[0]["track_id"])
    last = [d for d in got["diag"] if d.values][-1]
    assert _value(last, "bad_keyframes") == "1" and _value(last, "published") == str(n - 1)
    assert _value(last, "niceness") == "5"  # the inference process yields the CPU to the odometry
    # readiness and health on genie4d/node_state: ready before the first keyframe, then the counters
    states = [state_values(m) for m in got["state"] if m.name == "semantic4d"]
    ready = [k for k, st in enumerate(states) if st["state"] == "ready"]
    assert ready and all(st["state"] == "loading" for st in states[:ready[0]]), states[:3]
    assert float(states[ready[0]]["ready_after_s"]) > 0 and states[ready[0]]["messages_in"] == "0"
    final = states[-1]
    assert (final["messages_in"], final["messages_out"], final["dropped"], final["pending"]) == (
        str(n), str(n - 1), "1", "0"), final
    assert _value(last, "scale_source") == "prior" or _value(last, "scale_source") == "vio_baseline"


def _value(status, key: str) -> str | None:
    return next((v.value for v in status.values if v.key == key), None)


def _points_from_node(ros_env, rclpy_context, params: list[str], msgs) -> tuple[list, str]:
    """Run the node with ``params``, publish ``msgs`` (spaced: no drops) and return (the clouds it published, its
    log)."""
    import rclpy
    from genie4d_msgs.msg import Keyframe
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import PointCloud2
    from std_msgs.msg import String

    from genie4d_ros import conversions as conv

    node = rclpy.create_node("semantic4d_backend_test", context=rclpy_context)
    points, labels = [], []
    node.create_subscription(PointCloud2, "genie4d/points4d", points.append, 20)
    latched = QoSProfile(depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL, reliability=ReliabilityPolicy.RELIABLE)
    node.create_subscription(String, "genie4d/labels", labels.append, latched)
    pub = node.create_publisher(Keyframe, "genie4d/keyframe", QoSProfile(depth=10,
                                                                         reliability=ReliabilityPolicy.RELIABLE))
    executor, proc, spin_until = _start_node(node, rclpy_context, ros_env,
                                             ["-p", "max_points:=1000", "-p", "clip_window:=1", *params])

    try:
        spin_until(lambda: pub.get_subscription_count() > 0 and labels, 40)
        for k, m in enumerate(msgs, start=1):
            pub.publish(m)
            spin_until(lambda k=k: len(points) >= k, 20)  # one at a time: nothing is dropped
    finally:
        proc.terminate()
        out = proc.communicate(timeout=20)[0]
        executor.shutdown()
        node.destroy_node()
    return [conv.cloud_to_structured(p) for p in points], out


def test_onnxruntime_backend_publishes_the_points_of_torch(ros_env, rclpy_context, tmp_path) -> None:
    """backend:=onnxruntime (graphs exported by the node from the same checkpoints, refiner included) publishes
    what backend torch publishes, within float tolerance."""
    ros_env = {**ros_env, "XDG_CACHE_HOME": str(tmp_path / "cache")}
    msgs = keyframes(3, bad_at=-1)
    torch_pts, log_t = _points_from_node(ros_env, rclpy_context, [], msgs)
    ort_pts, log_o = _points_from_node(ros_env, rclpy_context, ["-p", "backend:=onnxruntime"], msgs)
    assert len(torch_pts) == len(ort_pts) == 3, log_t[-2000:] + log_o[-2000:]
    assert "semantic4d ready: backend onnxruntime" in log_o and "backend torch on cpu" in log_t, log_o[-2000:]
    for a, b in zip(torch_pts, ort_pts, strict=True):
        assert len(a) == len(b) > 0
        assert (a["track_id"] == b["track_id"]).all() and (a["label"] == b["label"]).mean() > 0.99
        for f in ("x", "y", "z"):
            assert np.abs(a[f] - b[f]).max() < 1e-3, f
    assert list((tmp_path / "cache" / "genie4d" / "onnx").glob("*/*/manifest.json"))  # the cache was written


def test_a_bad_backend_setting_is_refused_at_start(ros_env) -> None:
    p = subprocess.run([sys.executable, "-m", "genie4d_ros.nodes.semantic4d", "--ros-args", "-p",
                        "backend:=onnxruntime", "-p", "device:=cuda"], env=ros_env, capture_output=True, text=True,
                       timeout=120)
    assert p.returncode == 2 and "runs on the CPU" in p.stdout + p.stderr, p.stdout[-1500:] + p.stderr[-1500:]
