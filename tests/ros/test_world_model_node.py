"""The world_model node alone: points4d in -> latent actions (ActionToken, source inferred) out; an ActionToken on
genie4d/action_cmd -> a rollout PointCloud2 (x y z t label, t in the future); bad tokens dropped and counted."""
from __future__ import annotations

import importlib.util
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

WM_CHECKPOINT = Path(__file__).resolve().parents[2] / "genie4d_core" / "worldmodel" / "checkpoints" / "default.pt"
pytestmark = [pytest.mark.ros,
              pytest.mark.skipif(importlib.util.find_spec("genie4d_core.worldmodel.rollout") is None
                                 or not WM_CHECKPOINT.is_file(),
                                 reason="world model not landed (genie4d_core.worldmodel.rollout or its shipped "
                                        "checkpoint missing)")]

T0_NS = 1_403_636_579_763_555_584


def points4d_cloud(k: int, person: bool = True):
    """A static facade (label building) and a pedestrian walking +x at 1 m/s (unless ``person`` is False), in the
    points4d layout."""
    from genie4d_core.semantic4d.infer import POINTS4D_DTYPE
    from genie4d_ros import conversions as conv

    rng = np.random.default_rng(k)
    wall = np.stack([rng.uniform(-5, 5, 300), np.full(300, 6.0), rng.uniform(0, 4, 300)], 1)
    walker = np.stack([rng.normal(-1 + 0.2 * k, 0.15, 80), rng.normal(2.0, 0.15, 80), rng.uniform(0, 1.7, 80)], 1)
    xyz = np.concatenate([wall, walker]) if person else wall
    a = np.zeros(len(xyz), POINTS4D_DTYPE)
    a["x"], a["y"], a["z"] = xyz.T
    a["label"] = np.r_[np.full(300, 4), np.full(80, 8)][:len(xyz)]
    a["track_id"] = 0  # the newest keyframe's own surface (no track), as the semantic4d runner publishes it
    a["confidence"] = 0.9
    return conv.structured_to_cloud(a, "odom", T0_NS + k * 200_000_000)


@pytest.mark.parametrize("backend", ["torch", "onnxruntime"])
def test_world_model_node(ros_env, rclpy_context, backend, tmp_path) -> None:
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from genie4d_msgs.msg import ActionToken
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import PointCloud2

    from genie4d_ros import conversions as conv

    node = rclpy.create_node("world_model_test", context=rclpy_context)
    got: dict[str, list] = {"latent": [], "rollout": [], "diag": []}
    reliable = QoSProfile(depth=20, reliability=ReliabilityPolicy.RELIABLE)
    node.create_subscription(ActionToken, "genie4d/latent_action", got["latent"].append, reliable)
    node.create_subscription(PointCloud2, "genie4d/rollout", got["rollout"].append, reliable)
    node.create_subscription(DiagnosticArray, "/diagnostics",
                             lambda m: got["diag"].extend(s for s in m.status if s.name == "genie4d/world_model"), 10)
    pub_pts = node.create_publisher(PointCloud2, "genie4d/points4d", reliable)
    pub_tok = node.create_publisher(ActionToken, "genie4d/action_cmd", reliable)
    executor = SingleThreadedExecutor(context=rclpy_context)
    executor.add_node(node)
    ros_env = {**ros_env, "XDG_CACHE_HOME": str(tmp_path / "cache")}
    proc = subprocess.Popen([sys.executable, "-m", "genie4d_ros.nodes.world_model", "--ros-args", "-p", "horizon:=2",
                             "-p", f"backend:={backend}"],
                            env=ros_env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)

    def spin_until(cond, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while not cond() and time.monotonic() < deadline and proc.poll() is None:
            executor.spin_once(timeout_sec=0.05)

    def token(action: int, codebook: int, horizon: int) -> ActionToken:
        t = ActionToken(action=action, codebook_size=codebook, source=ActionToken.SOURCE_USER, horizon=horizon)
        t.header.frame_id = "odom"
        return t

    try:
        spin_until(lambda: pub_pts.get_subscription_count() > 0 and pub_tok.get_subscription_count() > 0, 40)
        pub_tok.publish(token(5, 8, 1))  # before any observed state: waits, answered by the first points
        spin_until(lambda: False, 0.3)
        for k in range(4):
            pub_pts.publish(points4d_cloud(k))
            spin_until(lambda: False, 0.3)
        spin_until(lambda: len(got["latent"]) > 0, 10)
        pub_tok.publish(token(9, 8, 1))  # outside the codebook
        pub_tok.publish(token(0, 4, 1))  # wrong codebook size
        pub_tok.publish(token(2, 8, 3))
        pub_tok.publish(token(1, 8, 0))  # horizon 0 -> the parameter (2 steps)
        spin_until(lambda: len(got["rollout"]) >= 3 and any(_value(d, "tokens_dropped") == "2" for d in got["diag"]),
                   20)
        pub_pts.publish(points4d_cloud(4, person=False))  # nothing dynamic in view any more
        spin_until(lambda: False, 0.3)
        pub_tok.publish(token(2, 8, 2))  # answered with an empty rollout, not dropped
        spin_until(lambda: len(got["rollout"]) >= 4, 20)
        alive = proc.poll() is None
    finally:
        proc.terminate()
        out = proc.communicate(timeout=20)[0]
        executor.shutdown()
        node.destroy_node()
    assert alive and proc.returncode == 0, out
    assert f"world model ready: backend {backend}," in out, out
    assert got["latent"], out
    lat = got["latent"][-1]
    assert lat.source == "inferred" and lat.codebook_size == 8 and 0 <= lat.action < 8
    assert len(lat.probabilities) == 8 and abs(sum(lat.probabilities) - 1.0) < 1e-3
    assert len(got["rollout"]) == 4, out
    empty = got["rollout"][3]
    assert empty.width * empty.height == 0 and empty.header.stamp == points4d_cloud(4).header.stamp
    assert [f.name for f in empty.fields] == ["x", "y", "z", "t", "label"]
    stamps = [points4d_cloud(0).header.stamp] + 2 * [points4d_cloud(3).header.stamp]
    for msg, horizon, stamp in zip(got["rollout"][:3], (1, 3, 2), stamps, strict=True):
        assert msg.header.frame_id == "odom" and msg.header.stamp == stamp
        c = conv.cloud_to_structured(msg)
        assert [f.name for f in msg.fields] == ["x", "y", "z", "t", "label"] and len(c)
        assert all(np.isfinite(c[f]).all() for f in ("x", "y", "z", "t"))
        assert len(np.unique(c["t"])) == horizon and (c["t"] > 0).all()
    diag = [d for d in got["diag"] if _value(d, "tokens_dropped") == "2"]
    assert diag and _value(diag[-1], "rollouts") in ("3", "4"), out
    assert float(_value(diag[-1], "token_delay_ms_max")) >= 250.0  # the early token waited for the first points
    # the person was seen 4 times in a row: the 3rd and 4th observations were forecast from the two before them
    assert _value(diag[-1], "one_step_checks") == "2"
    assert float(_value(diag[-1], "one_step_improvement_vs_copy_last")) <= 1.0


def _value(status, key: str) -> str | None:
    return next((v.value for v in status.values if v.key == key), None)
