"""Multi-client capture load on loopback: 1, 2 and 4 concurrent clients, each at the seed's capture settings
(1180x2556 JPEG at 60 fps, IMU at 400 Hz), against one capture server in its own process (JPEG decode + delivery to
a sink that measures latency). Every client is its own process streaming pre-encoded frames, so the server is what
is measured.

Per setting: frames sent / published / dropped (backpressure) per client, IMU samples sent / published (target: 0
lost), end-to-end latency from the client's send stamp to delivery by the server (frames and IMU, p50 / p95 / max;
one host clock), server CPU and RSS over time. Saves JSON + PNG under ``out/bench_capture_load/``. Usage:
``python benchmarks/bench_capture_load.py [--clients 1,2,4] [--duration 30] [--fps 60] [--imu-hz 400]``
"""
from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_capture import proc_stats  # noqa: E402  (the single-client benchmark's /proc reader)

TOKEN = "bench-load-token-0123456789"


def percentiles_ms(lat_ns: list[int]) -> dict:
    if not lat_ns:
        return {"n": 0}
    a = np.asarray(lat_ns, float) * 1e-6
    return {"n": int(a.size), "p50_ms": round(float(np.percentile(a, 50)), 2),
            "p95_ms": round(float(np.percentile(a, 95)), 2), "max_ms": round(float(a.max()), 2)}


def server_proc(port_q, stop_ev, result_q, n_clients: int, depth: int) -> None:
    from genie4d_core.capture.config import CaptureConfig
    from genie4d_core.capture.server import CaptureServer
    from genie4d_core.capture.session import CollectingSink

    class LatencySink(CollectingSink):
        """Counts, and the delay from the client's send stamp (device stamps = its time.time_ns) to delivery."""

        def __init__(self) -> None:
            super().__init__(keep=False)
            self.frame_lat: dict[str, list[int]] = {}
            self.imu_lat: dict[str, list[int]] = {}

        def imu(self, info, samples) -> None:
            super().imu(info, samples)
            if samples:  # the newest sample of the batch was sent with the frame after it: its delay
                self.imu_lat.setdefault(info.session_id, []).append(time.time_ns() - samples[-1].t_ns)

        def frame(self, info, frame) -> None:
            super().frame(info, frame)
            self.frame_lat.setdefault(info.session_id, []).append(time.time_ns() - frame.t_ns)

    sink = LatencySink()
    srv = CaptureServer(CaptureConfig(host="127.0.0.1", port=0, token=TOKEN, frame_queue_depth=depth,
                                      max_sessions=n_clients, max_frame_bytes=16 * 1024 * 1024), sink,
                        stamp_mode="device").start()
    port_q.put(srv.port)
    stop_ev.wait()
    srv.wait_sessions_ended(n_clients, 60)
    result_q.put({"finished": list(srv.finished), "rejected": dict(srv.rejected),
                  "frame_latency": {k: percentiles_ms(v) for k, v in sink.frame_lat.items()},
                  "imu_latency": {k: percentiles_ms(v) for k, v in sink.imu_lat.items()}})
    srv.stop()


def client_proc(port: int, args: dict, go_ev, result_q, idx: int) -> None:
    import cv2

    from genie4d_core.capture.client import CaptureClient, default_intrinsics
    from genie4d_core.types import ImuSample

    rng = np.random.default_rng(idx)
    w, h = args["width"], args["height"]
    base = cv2.resize(rng.integers(0, 255, (h // 8, w // 8, 3), dtype=np.uint8), (w, h),
                      interpolation=cv2.INTER_CUBIC)
    jpegs = [cv2.imencode(".jpg", np.roll(base, 37 * k, axis=1), [cv2.IMWRITE_JPEG_QUALITY, args["quality"]])[1]
             .tobytes() for k in range(4)]
    client = CaptureClient(f"ws://127.0.0.1:{port}/ws", TOKEN, default_intrinsics(w, h), imu_rate_hz=args["imu_hz"],
                           frame_encoding="jpeg", device=f"bench-client-{idx}")
    client.connect()
    go_ev.wait()
    t0, t0_ns = time.monotonic(), time.time_ns()  # one fixed mapping: stamps strictly increase, as on a phone
    next_frame = next_imu = t0
    imu_k = frame_k = late = 0
    pending: list = []
    while True:
        now = time.monotonic()
        if now - t0 >= args["duration"]:
            break
        while next_imu <= now:
            pending.append(ImuSample(t0_ns + int((next_imu - t0) * 1e9), np.array([0.01, 0.02, 0.03]),
                                     np.array([0.0, 9.81, 0.0])))
            imu_k += 1
            next_imu = t0 + imu_k / args["imu_hz"]
        if next_frame <= now:
            if now - next_frame > 1.0 / args["fps"]:
                late += 1  # the client itself fell behind its schedule (the socket pushed back)
            client.send_imu(pending)
            pending = []
            client.send_frame(t0_ns + int((time.monotonic() - t0) * 1e9), jpegs[frame_k % len(jpegs)], w, h)
            frame_k += 1
            next_frame = t0 + frame_k / args["fps"]
        time.sleep(max(0.0, min(next_frame, next_imu) - time.monotonic()))
    client.send_imu(pending)
    wall = time.monotonic() - t0
    res = client.close(timeout=120)
    result_q.put({"idx": idx, "frames_sent": res.frames_sent, "imu_sent": res.imu_sent, "wall_s": round(wall, 2),
                  "frames_sent_late": late, "jpeg_bytes": len(jpegs[0]), "summary": res.summary})


def run_setting(n: int, args: argparse.Namespace) -> dict:
    ctx = mp.get_context("spawn")
    port_q, result_q, stop_ev, go_ev = ctx.Queue(), ctx.Queue(), ctx.Event(), ctx.Event()
    srv = ctx.Process(target=server_proc, args=(port_q, stop_ev, result_q, n, args.queue_depth), daemon=True)
    srv.start()
    port = port_q.get(timeout=60)
    cargs = {k: getattr(args, k) for k in ("width", "height", "fps", "imu_hz", "duration", "quality")}
    client_q = ctx.Queue()
    clients = [ctx.Process(target=client_proc, args=(port, cargs, go_ev, client_q, i), daemon=True) for i in range(n)]
    for c in clients:
        c.start()
    time.sleep(3.0 + 1.5 * n)  # clients encode their frames and connect
    cpu0, _ = proc_stats(srv.pid)
    t0 = time.monotonic()
    go_ev.set()
    over_time = []
    while any(c.is_alive() for c in clients) and time.monotonic() - t0 < args.duration + 150:
        time.sleep(1.0)
        cpu, rss = proc_stats(srv.pid)
        over_time.append({"t_s": round(time.monotonic() - t0, 1), "server_cpu_s": round(cpu - cpu0, 2),
                          "server_rss_mb": round(rss / 2**20, 1)})
    client_results = sorted((client_q.get(timeout=120) for _ in clients), key=lambda r: r["idx"])
    cpu_end, _ = proc_stats(srv.pid)
    with open(f"/proc/{srv.pid}/status") as f:
        peak = next(int(line.split()[1]) * 1024 for line in f if line.startswith("VmHWM"))
    stop_ev.set()
    server = result_q.get(timeout=120)
    srv.join(30)
    for c in clients:
        c.join(10)
    per_client = []
    for cr in client_results:
        s = cr["summary"] or {}
        sid = s.get("session")
        per_client.append({
            "client": cr["idx"], "session": sid, "frames_sent": cr["frames_sent"],
            "frames_sent_late": cr["frames_sent_late"],
            "frames_published": s.get("frames_published", 0),
            "frames_dropped_backpressure": s.get("frames_dropped_backpressure", 0),
            "send_fps": round(cr["frames_sent"] / cr["wall_s"], 2),
            "publish_fps": round(s.get("frames_published", 0) / cr["wall_s"], 2),
            "imu_sent": cr["imu_sent"], "imu_published": s.get("imu_published", 0),
            "imu_lost": cr["imu_sent"] - s.get("imu_published", 0),
            "frame_latency": server["frame_latency"].get(sid, {}), "imu_latency": server["imu_latency"].get(sid, {}),
        })
    wall = max(cr["wall_s"] for cr in client_results)
    rss = [s["server_rss_mb"] for s in over_time]
    return {
        "clients": n, "duration_s": args.duration, "jpeg_bytes": client_results[0]["jpeg_bytes"],
        "total_publish_fps": round(sum(c["publish_fps"] for c in per_client), 2),
        "total_frames_sent": sum(c["frames_sent"] for c in per_client),
        "total_frames_published": sum(c["frames_published"] for c in per_client),
        "total_frames_dropped_backpressure": sum(c["frames_dropped_backpressure"] for c in per_client),
        "total_imu_sent": sum(c["imu_sent"] for c in per_client),
        "total_imu_lost": sum(c["imu_lost"] for c in per_client),
        "server_cpu_percent_of_one_core": round(100 * (cpu_end - cpu0) / wall, 1),
        "server_peak_rss_mb": round(peak / 2**20, 1),
        "server_rss_mb_first_half_max": max(rss[: len(rss) // 2]) if len(rss) > 1 else None,
        "server_rss_mb_second_half_max": max(rss[len(rss) // 2:]) if rss else None,
        "rejected": server["rejected"], "per_client": per_client, "over_time": over_time,
    }


def plot(result: dict, png: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs = result["runs"]
    labels = [str(r["clients"]) for r in runs]
    fig, axes = plt.subplots(2, 2, figsize=(11, 7))
    ax = axes[0][0]
    sent = [r["total_frames_sent"] / r["duration_s"] for r in runs]
    pub = [r["total_publish_fps"] for r in runs]
    x = np.arange(len(runs))
    ax.bar(x - 0.2, sent, 0.4, label="sent")
    ax.bar(x + 0.2, pub, 0.4, label="published")
    ax.set_xticks(x, labels)
    ax.set_xlabel("concurrent clients")
    ax.set_ylabel("frames/s (all clients)")
    ax.legend()
    ax = axes[0][1]
    for r in runs:
        p50 = [c["frame_latency"].get("p50_ms", np.nan) for c in r["per_client"]]
        p95 = [c["frame_latency"].get("p95_ms", np.nan) for c in r["per_client"]]
        ax.scatter([r["clients"]] * len(p50), p50, marker="o", color="C0")
        ax.scatter([r["clients"]] * len(p95), p95, marker="^", color="C1")
    ax.scatter([], [], marker="o", color="C0", label="frame p50")
    ax.scatter([], [], marker="^", color="C1", label="frame p95")
    ax.set_yscale("log")
    ax.set_xlabel("concurrent clients")
    ax.set_ylabel("send -> delivery latency [ms]")
    ax.legend()
    ax = axes[1][0]
    ax.bar(x - 0.2, [r["total_frames_dropped_backpressure"] for r in runs], 0.4, label="frames dropped")
    ax.bar(x + 0.2, [r["total_imu_lost"] for r in runs], 0.4, label="IMU samples lost")
    ax.set_xticks(x, labels)
    ax.set_xlabel("concurrent clients")
    ax.set_ylabel("count")
    ax.legend()
    ax = axes[1][1]
    for r in runs:
        ax.plot([s["t_s"] for s in r["over_time"]], [s["server_rss_mb"] for s in r["over_time"]],
                label=f"{r['clients']} client(s)")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("server RSS [MB]")
    ax.legend()
    s = result["settings"]
    fig.suptitle(f"capture load, loopback: {s['width']}x{s['height']} JPEG at {s['fps']:.0f} fps + IMU "
                 f"{s['imu_hz']:.0f} Hz per client, {s['duration_s']:.0f} s per setting ({result['machine']})",
                 fontsize=9)
    fig.tight_layout()
    fig.savefig(png, dpi=90)
    plt.close(fig)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clients", default="1,2,4")
    ap.add_argument("--duration", type=float, default=30.0)
    ap.add_argument("--fps", type=float, default=60.0)
    ap.add_argument("--imu-hz", type=float, default=400.0)
    ap.add_argument("--width", type=int, default=1180)
    ap.add_argument("--height", type=int, default=2556)
    ap.add_argument("--quality", type=int, default=85)
    ap.add_argument("--queue-depth", type=int, default=4)
    ap.add_argument("--out", default=str(REPO / "out" / "bench_capture_load"))
    args = ap.parse_args()
    runs = []
    for n in (int(v) for v in args.clients.split(",")):
        load0 = os.getloadavg()[0]
        r = run_setting(n, args)
        r["loadavg_1min_before"] = round(load0, 2)
        runs.append(r)
        print(json.dumps({k: v for k, v in r.items() if k not in ("over_time", "per_client")}), flush=True)
        for c in r["per_client"]:
            print("   ", json.dumps(c), flush=True)
    result = {"settings": {"width": args.width, "height": args.height, "fps": args.fps, "imu_hz": args.imu_hz,
                           "duration_s": args.duration, "jpeg_quality": args.quality,
                           "frame_queue_depth": args.queue_depth, "transport": "ws://127.0.0.1 (loopback)",
                           "stamps": "device (client time.time_ns, same host clock: latency is end to end)"},
              "machine": f"{os.cpu_count()}-core CPU, shared with other jobs",
              "command": " ".join(["python benchmarks/bench_capture_load.py", *sys.argv[1:]]), "runs": runs}
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "capture_load.json").write_text(json.dumps(result, indent=1))
    plot(result, out / "capture_load.png")
    print(f"saved {out / 'capture_load.json'} and {out / 'capture_load.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
