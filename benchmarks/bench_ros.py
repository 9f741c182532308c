"""ROS-layer benchmark: conversion throughput, and end-to-end latency image -> pose through the real node graph.

    .venv/bin/python benchmarks/bench_ros.py [--bag bags/euroc_synth_10s.mcap] [--rate 1.0] [--out out/bench_ros]

1. Conversions: a 640x480 rgb8 Image and a 300k-point PointCloud2 (x y z t track_id label confidence rgb) packed and
   unpacked by genie4d_ros.conversions, against a naive per-point Python loop and a plain numpy copy of the same
   bytes (the memory-bandwidth limit). Also the former path (``msg.data = array.tobytes()`` on a message built
   without ``check_fields``: the setter copies the bytes a second time into a new array.array) for comparison.
2. Latency: ingest + vigs_slam as separate processes on real DDS (localhost, private domain); this process
   subscribes to camera/image_raw and genie4d/odometry and matches them by stamp: latency = receive time of the
   pose - receive time of its image (p50/p99), plus the achieved replay rate. With ``--full-graph`` the
   semantic4d and world_model nodes run too (each in its own session, as the launcher starts them) and the
   latency image -> genie4d/points4d (matched by the keyframe's image stamp) is measured beside it.
Writes results.json and latency.png into --out.
"""
from __future__ import annotations

import argparse
import json
import os
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def best_of(fn, repeats: int = 5) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def bench_conversions() -> dict:
    from genie4d_core.types import ImageFrame
    from genie4d_ros import conversions as conv

    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, (480, 640, 3), dtype=np.uint8)
    frame = ImageFrame(1, img, "rgb8", "cam0", "cam")
    msg = conv.image_to_msg(frame)
    out = {"image_640x480_rgb8": {
        "to_msg_ms": 1e3 * best_of(lambda: conv.image_to_msg(frame)),
        "from_msg_ms": 1e3 * best_of(lambda: conv.msg_to_image(msg)),
        "numpy_copy_ms": 1e3 * best_of(lambda: img.copy()),
    }}
    n = 300_000
    dtype = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("t", "<f4"), ("track_id", "<u4"), ("label", "<u2"),
                      ("confidence", "<f4"), ("rgb", "<u4")])
    pts = np.zeros(n, dtype)
    for name in dtype.names:
        pts[name] = rng.random(n) * 100
    cloud = conv.structured_to_cloud(pts, "odom", 0)
    nbytes = pts.nbytes

    def naive() -> bytes:
        fmt = struct.Struct("<ffffIHfI")
        buf = bytearray()
        for p in pts.tolist():
            buf += fmt.pack(*p)
        return bytes(buf)

    raw = pts.view(np.uint8)  # the same bytes as a flat buffer: what a memcpy of the payload costs

    def bytes_path() -> object:  # the former packing: tobytes() + the default setter's array.array('B', bytes) copy
        from sensor_msgs.msg import PointCloud2

        m = PointCloud2(height=1, width=n, point_step=pts.dtype.itemsize, row_step=pts.nbytes)
        m.data = np.ascontiguousarray(pts).tobytes()
        return m

    pack_s = best_of(lambda: conv.structured_to_cloud(pts, "odom", 0), repeats=20)
    copy_s = best_of(lambda: raw.copy(), repeats=20)
    bytes_path_s = best_of(bytes_path, repeats=20)
    out["pointcloud2_300k"] = {
        "bytes": nbytes,
        "pack_ms": 1e3 * pack_s, "unpack_ms": 1e3 * best_of(lambda: conv.cloud_to_structured(cloud)),
        "naive_python_loop_pack_ms": 1e3 * best_of(naive, repeats=1),
        "numpy_copy_ms": 1e3 * copy_s,
        "pack_bandwidth_fraction_of_copy": copy_s / pack_s,
        "former_bytes_setter_pack_ms": 1e3 * bytes_path_s,
        "former_bandwidth_fraction_of_copy": copy_s / bytes_path_s,
    }
    return out


def _percentiles(lat_ms: np.ndarray, prefix: str) -> dict:
    return {f"{prefix}_p50": float(np.percentile(lat_ms, 50)) if lat_ms.size else None,
            f"{prefix}_p99": float(np.percentile(lat_ms, 99)) if lat_ms.size else None,
            f"{prefix}_max": float(lat_ms.max()) if lat_ms.size else None}


def bench_latency(bag: Path, rate: float, slam_args: list[str] | None = None, full_graph: bool = False) -> dict:
    import rclpy
    from nav_msgs.msg import Odometry
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import Image, PointCloud2

    env = {**os.environ, "ROS_DOMAIN_ID": str(150 + os.getpid() % 50), "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST"}
    os.environ.update({k: env[k] for k in ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE")})
    ctx = Context()
    rclpy.init(context=ctx)
    node = rclpy.create_node("bench_latency", context=ctx)
    image_rx: dict[tuple[int, int], float] = {}
    pose_rx: dict[tuple[int, int], float] = {}
    qos = QoSProfile(depth=100, reliability=ReliabilityPolicy.BEST_EFFORT)
    node.create_subscription(Image, "camera/image_raw",
                             lambda m: image_rx.setdefault((m.header.stamp.sec, m.header.stamp.nanosec),
                                                           time.monotonic()), qos)
    node.create_subscription(Odometry, "genie4d/odometry",
                             lambda m: pose_rx.setdefault((m.header.stamp.sec, m.header.stamp.nanosec),
                                                          time.monotonic()), 100)
    points_rx: dict[tuple[int, int], float] = {}
    node.create_subscription(PointCloud2, "genie4d/points4d",
                             lambda m: points_rx.setdefault((m.header.stamp.sec, m.header.stamp.nanosec),
                                                            time.monotonic()), 10)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    learned = [subprocess.Popen([sys.executable, "-m", f"genie4d_ros.nodes.{name}"], env=env, start_new_session=True,
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
               for name in (("semantic4d", "world_model") if full_graph else ())]
    slam = subprocess.Popen([sys.executable, "-m", "genie4d_ros.nodes.vigs_slam", "--ros-args", *(slam_args or [])],
                            env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    t0 = time.monotonic()
    ingest = subprocess.Popen([sys.executable, "-m", "genie4d_ros.nodes.ingest", "--ros-args", "-p", f"path:={bag}",
                               "-p", f"rate:={rate}", "-p", "wait_for_subscribers:=2"], env=env,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        while ingest.poll() is None:
            ex.spin_once(timeout_sec=0.01)
        wall = time.monotonic() - t0
        end = time.monotonic() + 1.0
        while time.monotonic() < end:
            ex.spin_once(timeout_sec=0.01)
    finally:
        for p in (ingest, slam, *learned):
            if p.poll() is None:
                p.terminate()
            p.wait(timeout=20)
        ex.shutdown()
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)
    lat = np.array([pose_rx[k] - image_rx[k] for k in pose_rx if k in image_rx]) * 1e3
    lat_points = np.array([points_rx[k] - image_rx[k] for k in points_rx if k in image_rx]) * 1e3
    stamps = sorted(image_rx)
    span = (stamps[-1][0] + stamps[-1][1] * 1e-9) - (stamps[0][0] + stamps[0][1] * 1e-9) if stamps else 0.0
    rx_span = (image_rx[stamps[-1]] - image_rx[stamps[0]]) if stamps else 0.0  # replay only, not process start-up
    return {"bag": str(bag), "requested_rate": rate, "images_received": len(image_rx), "poses": len(pose_rx),
            **_percentiles(lat, "latency_ms"), "full_graph": full_graph, "points4d_messages": len(points_rx),
            **(_percentiles(lat_points, "points4d_latency_ms") if full_graph else {}),
            "achieved_replay_rate": span / rx_span if rx_span > 0 else None, "wall_s_with_startup": wall,
            "_latencies_ms": lat.tolist()}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--bag", default=str(REPO / "bags" / "euroc_synth_10s.mcap"))
    parser.add_argument("--rate", type=float, default=1.0)
    parser.add_argument("--out", default="out/bench_ros")
    parser.add_argument("--no-map", action="store_true", help="run vigs_slam with map.enable:=false")
    parser.add_argument("--full-graph", action="store_true",
                        help="also run semantic4d + world_model and measure image -> genie4d/points4d")
    args = parser.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    results = {"machine": f"{os.cpu_count()} cores", "conversions": bench_conversions()}
    print(json.dumps(results["conversions"], indent=2))
    latency = bench_latency(Path(args.bag), args.rate, ["-p", "map.enable:=false"] if args.no_map else [],
                            full_graph=args.full_graph)
    latency["map_enabled"] = not args.no_map
    lat = latency.pop("_latencies_ms")
    results["latency_image_to_pose"] = latency
    results["target_p99_below_camera_period_ms"] = 50.0
    print(json.dumps(latency, indent=2))
    (out / "results.json").write_text(json.dumps(results, indent=2))
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.hist(lat, bins=40)
    ax.axvline(50.0, color="r", ls="--", label="one camera period at 20 Hz")
    ax.set_xlabel("image -> genie4d/odometry latency [ms]"), ax.set_ylabel("poses"), ax.legend()
    ax.set_title(f"p50 {latency['latency_ms_p50']:.1f} ms, p99 {latency['latency_ms_p99']:.1f} ms "
                 f"({results['machine']})")
    fig.tight_layout()
    fig.savefig(out / "latency.png", dpi=100)
    return 0


if __name__ == "__main__":
    sys.exit(main())
