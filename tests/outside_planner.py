"""An outside planner, written without genie4d's code: a plain rclpy node that subscribes by topic name with default
QoS to ``genie4d/points4d``, ``genie4d/latent_action``, ``genie4d/rollout``, ``genie4d/odometry`` and ``/tf``, parses
PointCloud2 by its field names with numpy, and sends an ``ActionToken`` every ``--token-period-s`` while odometry
flows and the world model's subscription is matched (a planner acts on a live state: tokens go out during the
replay, none before the graph runs, none into a subscription DDS has not matched yet). On SIGINT or
SIGTERM it writes what it got to ``--out`` (JSON) and exits 0.

Only the message definitions (sensor_msgs, nav_msgs, tf2_msgs, genie4d_msgs) are shared with the graph: this is what a
robot integrator's planner sees. Used by the end-to-end test and ``benchmarks/bench_graph_load.py``::

    python tests/outside_planner.py --out planner.json   # beside `genie4d run`, same ROS_DOMAIN_ID
"""
from __future__ import annotations

import argparse
import json
import signal
import sys
import time
from pathlib import Path

import numpy as np

_POINT_TYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}  # sensor_msgs/PointField


def cloud_fields(msg) -> np.ndarray:
    """PointCloud2 -> structured array of every field, by name and offset (no genie4d code)."""
    endian = ">" if msg.is_bigendian else "<"
    dtype = np.dtype({"names": [f.name for f in msg.fields],
                      "formats": [endian + _POINT_TYPES[f.datatype] for f in msg.fields],
                      "offsets": [f.offset for f in msg.fields], "itemsize": msg.point_step})
    return np.frombuffer(bytes(msg.data), dtype=dtype, count=msg.width * msg.height)


def run_beside(cmd: list[str], env: dict, workdir: Path, timeout_s: float) -> tuple[int, str, dict]:
    """Run ``cmd`` (e.g. a `genie4d run`) with this planner beside it in the same environment (ROS_DOMAIN_ID).
    Returns (exit code of ``cmd``, its output, what the planner got)."""
    import subprocess

    workdir.mkdir(parents=True, exist_ok=True)
    planner_json, log = workdir / "planner.json", workdir / "cmd.log"
    planner = subprocess.Popen([sys.executable, str(Path(__file__).resolve()), "--out", str(planner_json)], env=env,
                               stdout=subprocess.DEVNULL, stderr=open(workdir / "planner.log", "w"))
    try:
        with open(log, "w") as fh:
            code = subprocess.run(cmd, env=env, stdout=fh, stderr=subprocess.STDOUT, timeout=timeout_s).returncode
    finally:
        planner.send_signal(signal.SIGINT)
        try:
            planner.wait(timeout=20)
        except subprocess.TimeoutExpired:
            planner.kill()
            planner.wait()
    got = json.loads(planner_json.read_text()) if planner_json.exists() else {}
    return code, log.read_text(), got


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", required=True, help="JSON written on exit")
    parser.add_argument("--token-period-s", type=float, default=1.0)
    parser.add_argument("--action", type=int, default=2, help="the planner's action (0..7)")
    parser.add_argument("--horizon", type=int, default=5)
    args = parser.parse_args(argv)

    import rclpy
    from genie4d_msgs.msg import ActionToken
    from nav_msgs.msg import Odometry
    from sensor_msgs.msg import PointCloud2
    from tf2_msgs.msg import TFMessage

    stop = {"now": False}

    def on_signal(signum, frame):
        stop["now"] = True

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    rclpy.init(args=[], signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
    node = rclpy.create_node("outside_planner")
    got = {"points4d": 0, "points4d_points": 0, "points4d_nonfinite": 0, "points4d_frames": [],
           "points4d_fields": [], "latent_action": 0, "rollout": 0, "rollout_points": 0, "odometry": 0,
           "odometry_frames": [], "tf_pairs": [], "tokens_sent": 0, "token_to_rollout_s": []}
    sent_at: list[float] = []  # monotonic send times of tokens not yet followed by a rollout
    last_odom = {"t": None}

    def on_points(msg) -> None:
        pts = cloud_fields(msg)
        got["points4d"] += 1
        got["points4d_points"] += len(pts)
        got["points4d_nonfinite"] += int(sum((~np.isfinite(pts[c].astype(float))).sum() for c in ("x", "y", "z")))
        got["points4d_fields"] = [f.name for f in msg.fields]
        if msg.header.frame_id not in got["points4d_frames"]:
            got["points4d_frames"].append(msg.header.frame_id)

    def on_rollout(msg) -> None:
        got["rollout"] += 1
        got["rollout_points"] += msg.width * msg.height
        if sent_at:  # taken as the answer to the newest unanswered token (a lost token must not shift the rest)
            got["token_to_rollout_s"].append(round(time.monotonic() - sent_at.pop(), 3))

    def on_odom(msg) -> None:
        got["odometry"] += 1
        last_odom["t"] = time.monotonic()
        pair = f"{msg.header.frame_id}->{msg.child_frame_id}"
        if pair not in got["odometry_frames"]:
            got["odometry_frames"].append(pair)

    def on_tf(msg) -> None:
        for t in msg.transforms:
            pair = f"{t.header.frame_id}->{t.child_frame_id}"
            if pair not in got["tf_pairs"]:
                got["tf_pairs"].append(pair)

    def on_latent(msg) -> None:
        got["latent_action"] += 1

    node.create_subscription(PointCloud2, "genie4d/points4d", on_points, 10)
    node.create_subscription(PointCloud2, "genie4d/rollout", on_rollout, 10)
    node.create_subscription(ActionToken, "genie4d/latent_action", on_latent, 10)
    node.create_subscription(Odometry, "genie4d/odometry", on_odom, 10)
    node.create_subscription(TFMessage, "/tf", on_tf, 10)
    pub = node.create_publisher(ActionToken, "genie4d/action_cmd", 10)

    def send() -> None:
        tok = ActionToken(action=args.action, codebook_size=8, source=ActionToken.SOURCE_PLANNER, horizon=args.horizon)
        tok.header.stamp = node.get_clock().now().to_msg()
        tok.header.frame_id = "odom"
        got["tokens_sent"] += 1
        pub.publish(tok)
        sent_at.append(time.monotonic())

    def matched() -> bool:
        """Every subscriber the graph shows on the token topic is matched to our publisher (a token published
        before the match is lost: volatile QoS), and one of them is the world model."""
        subs = node.get_subscriptions_info_by_topic("genie4d/action_cmd")
        return any(i.node_name == "world_model" for i in subs) and pub.get_subscription_count() >= len(subs)

    next_token = time.monotonic()
    try:
        while not stop["now"]:
            rclpy.spin_once(node, timeout_sec=0.05)
            odometry_flows = last_odom["t"] is not None and time.monotonic() - last_odom["t"] < 2.0
            if odometry_flows and time.monotonic() >= next_token and matched():
                send()
                next_token = time.monotonic() + args.token_period_s
    finally:
        Path(args.out).write_text(json.dumps(got, indent=2))
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
