"""Capture load run on loopback: one client at the seed's capture settings (1180x2556 JPEG at 60 fps, IMU 400 Hz)
for ``--duration`` s against a capture server in its own process (JPEG decode + delivery to a counting sink).

Reports achieved frame rate, IMU samples lost (target 0), frames dropped, server CPU and RSS over time (target:
flat). Prints and saves JSON under ``out/bench_capture/``. Usage:
``python benchmarks/bench_capture.py [--duration 60] [--fps 60] [--imu-hz 400] [--width 1180 --height 2556]``
"""
from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import time
from pathlib import Path

import cv2
import numpy as np

TOKEN = "bench-token-0123456789"


def server_proc(port_q, stop_ev, result_q, depth: int) -> None:
    from genie4d_core.capture.config import CaptureConfig
    from genie4d_core.capture.server import CaptureServer
    from genie4d_core.capture.session import CollectingSink

    sink = CollectingSink(keep=False)
    srv = CaptureServer(CaptureConfig(host="127.0.0.1", port=0, token=TOKEN, frame_queue_depth=depth,
                                      max_frame_bytes=16 * 1024 * 1024), sink, stamp_mode="host").start()
    port_q.put(srv.port)
    stop_ev.wait()
    srv.wait_sessions_ended(1, 30)
    result_q.put(srv.finished[0] if srv.finished else {})
    srv.stop()


def proc_stats(pid: int) -> tuple[float, int]:
    """(user+system CPU seconds, RSS bytes) of a process, from /proc."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    cpu = (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    with open(f"/proc/{pid}/statm") as f:
        rss = int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    return cpu, rss


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--fps", type=float, default=60.0)
    ap.add_argument("--imu-hz", type=float, default=400.0)
    ap.add_argument("--width", type=int, default=1180)
    ap.add_argument("--height", type=int, default=2556)
    ap.add_argument("--quality", type=int, default=85)
    ap.add_argument("--queue-depth", type=int, default=4)
    ap.add_argument("--out", default="out/bench_capture")
    args = ap.parse_args()

    from genie4d_core.capture.client import CaptureClient, default_intrinsics
    from genie4d_core.types import ImuSample

    rng = np.random.default_rng(0)
    jpegs = []  # a few pre-encoded textured frames: the client must not be the bottleneck
    base = cv2.resize(rng.integers(0, 255, (args.height // 8, args.width // 8, 3), dtype=np.uint8),
                      (args.width, args.height), interpolation=cv2.INTER_CUBIC)
    for k in range(4):
        img = np.roll(base, 37 * k, axis=1)
        jpegs.append(cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, args.quality])[1].tobytes())

    ctx = mp.get_context("spawn")
    port_q, result_q, stop_ev = ctx.Queue(), ctx.Queue(), ctx.Event()
    p = ctx.Process(target=server_proc, args=(port_q, stop_ev, result_q, args.queue_depth), daemon=True)
    p.start()
    port = port_q.get(timeout=30)
    client = CaptureClient(f"ws://127.0.0.1:{port}/ws", TOKEN, default_intrinsics(args.width, args.height),
                           imu_rate_hz=args.imu_hz, frame_encoding="jpeg")
    client.connect()
    t0 = time.monotonic()
    t0_ns = time.time_ns()
    next_frame, next_imu, imu_k, frame_k = t0, t0, 0, 0
    samples_over_time = []
    cpu0, _ = proc_stats(p.pid)
    last_sample = t0
    pending = []
    while True:
        now = time.monotonic()
        if now - t0 >= args.duration:
            break
        while next_imu <= now:
            pending.append(ImuSample(t0_ns + int((next_imu - t0) * 1e9), np.array([0.01, 0.02, 0.03]),
                                     np.array([0.0, 9.81, 0.0])))
            imu_k += 1
            next_imu = t0 + imu_k / args.imu_hz
        if next_frame <= now:
            client.send_imu(pending)
            pending = []
            client.send_frame(t0_ns + int((now - t0) * 1e9), jpegs[frame_k % len(jpegs)], args.width, args.height)
            frame_k += 1
            next_frame = t0 + frame_k / args.fps
        if now - last_sample >= 1.0:
            cpu, rss = proc_stats(p.pid)
            samples_over_time.append({"t_s": round(now - t0, 1), "server_cpu_s": round(cpu - cpu0, 2),
                                      "server_rss_mb": round(rss / 2**20, 1),
                                      "published": client.result.last_stats.get("frames_published", 0)})
            last_sample = now
        time.sleep(max(0.0, min(next_frame, next_imu) - time.monotonic()))
    client.send_imu(pending)
    wall = time.monotonic() - t0
    cpu_end, rss_end = proc_stats(p.pid)
    with open(f"/proc/{p.pid}/status") as f:
        peak = next(int(line.split()[1]) * 1024 for line in f if line.startswith("VmHWM"))
    res = client.close(timeout=60)
    stop_ev.set()
    summary = result_q.get(timeout=60)
    p.join(30)
    rss = [s["server_rss_mb"] for s in samples_over_time]
    half = len(rss) // 2
    out = {
        "settings": {"width": args.width, "height": args.height, "fps": args.fps, "imu_hz": args.imu_hz,
                     "duration_s": args.duration, "jpeg_quality": args.quality, "jpeg_bytes": len(jpegs[0]),
                     "frame_queue_depth": args.queue_depth, "transport": "ws://127.0.0.1 (loopback)"},
        "frames_sent": res.frames_sent, "frames_published": summary.get("frames_published", 0),
        "frames_dropped_backpressure": summary.get("frames_dropped_backpressure", 0),
        "achieved_send_fps": round(res.frames_sent / wall, 2),
        "achieved_publish_fps": round(summary.get("frames_published", 0) / wall, 2),
        "imu_sent": res.imu_sent, "imu_published": summary.get("imu_published", 0),
        "imu_lost": res.imu_sent - summary.get("imu_published", 0),
        "server_cpu_percent_of_one_core": round(100 * (cpu_end - cpu0) / wall, 1),
        "server_peak_rss_mb": round(peak / 2**20, 1), "server_final_rss_mb": round(rss_end / 2**20, 1),
        "server_rss_mb_first_half_max": max(rss[:half]) if half else None,
        "server_rss_mb_second_half_max": max(rss[half:]) if rss else None,
        "cpu_count": os.cpu_count(), "over_time": samples_over_time,
    }
    Path(args.out).mkdir(parents=True, exist_ok=True)
    path = Path(args.out) / f"bench_capture_{time.strftime('%Y%m%dT%H%M%S')}.json"
    path.write_text(json.dumps(out, indent=1))
    print(json.dumps({k: v for k, v in out.items() if k != "over_time"}, indent=1))
    print(f"saved {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
