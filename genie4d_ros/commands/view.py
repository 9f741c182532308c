"""``genie4d view``: serve the running graph's topics to Foxglove (app or web app) over a local WebSocket.

Images, camera calibration, odometry / pose / path, TF, ground truth, and (when their nodes run) the Gaussian map,
4D points and world-model rollouts, in Foxglove's own schemas, via the ``foxglove-sdk`` server. Binds 127.0.0.1 by
default; ``--host 0.0.0.0`` exposes it to the network (no authentication: only on a trusted network). Open it in
Foxglove with "Open connection -> Foxglove WebSocket" and load ``config/foxglove_layout.json``.
"""
from __future__ import annotations

import argparse
import sys
import time


def run_view(args: argparse.Namespace) -> int:
    import rclpy
    from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor

    from genie4d_core.errors import ConfigError
    from genie4d_ros.foxglove_bridge import TOPICS, FoxgloveBridge

    try:
        import foxglove  # noqa: F401
    except ImportError as exc:
        raise ConfigError("genie4d view needs the foxglove-sdk package: pip install foxglove-sdk") from exc
    topics = TOPICS
    if args.topics:
        wanted = {t.strip() for t in args.topics.split(",")}
        topics = tuple(t for t in TOPICS if t.ros_topic in wanted or "/" + t.ros_topic.lstrip("/") in wanted)
        if not topics:
            raise ConfigError(f"--topics matches none of {', '.join(t.ros_topic for t in TOPICS)}")
    rclpy.init(args=[a for a in sys.argv if a.startswith("--ros-args")] or None)
    node = rclpy.create_node("genie4d_view")
    try:
        bridge = FoxgloveBridge(node, args.host, args.port, topics, stamp_time=not args.arrival_time)
    except RuntimeError as exc:  # port in use, bad host
        node.destroy_node()
        rclpy.try_shutdown()
        raise ConfigError(f"could not start the Foxglove server on {args.host}:{args.port}: {exc}") from exc
    print(f"Foxglove WebSocket server on {bridge.url()} ({len(topics)} topics); open it in the Foxglove app "
          f"(Open connection -> Foxglove WebSocket) or {bridge.app_url()}; layout: config/foxglove_layout.json",
          flush=True)
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    start = last = time.monotonic()
    try:
        while rclpy.ok():
            executor.spin_once(timeout_sec=0.1)
            if args.stats and time.monotonic() - last > args.stats:
                last = time.monotonic()
                print("  " + ", ".join(f"{k} {v}" for k, v in bridge.counts.items() if v), flush=True)
            if args.duration and time.monotonic() - start > args.duration:
                break
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        bridge.close()
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


def register(parser: argparse.ArgumentParser) -> None:
    parser.description = (__doc__ or "").split("\n\n")[1]
    parser.add_argument("--host", default="127.0.0.1", help="address to bind (default loopback only)")
    parser.add_argument("--port", type=int, default=8765, help="WebSocket port (0: any free port)")
    parser.add_argument("--topics", help="comma-separated subset of the bridged ROS topics")
    parser.add_argument("--arrival-time", action="store_true", help="log with arrival time instead of header stamps")
    parser.add_argument("--stats", type=float, default=0.0, help="print message counts every N seconds")
    parser.add_argument("--duration", type=float, default=0.0, help="stop after N seconds (0: until Ctrl-C)")
    parser.set_defaults(func=run_view)
