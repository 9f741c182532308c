"""Soak run of the whole node graph on a looping replay: every node of ``config/graph.yaml`` (whatever it lists) runs
as its own process under the pip-path launcher, ingest replays a bag with ``loop:=true`` for ``--minutes``, and
once a minute this script samples the RSS of every process, the message rate of every topic (received here), and
the IMU samples published by ingest against those received by vigs_slam (both from their ``/diagnostics``).

At the end ingest is stopped first; the final IMU counts are its own "replay finished" log line and vigs_slam's
last ``/diagnostics`` once it stops changing, so "IMU lost" is exact at the end (per minute it is an in-flight
difference). Targets: no RSS growth trend, flat rates, zero IMU samples lost. Saves JSON + PNG under ``--out``.

Usage: ``python benchmarks/bench_soak.py --minutes 30 [--bag bags/euroc_synth_10s.mcap] [--rate 1.0]``
"""
from __future__ import annotations

import argparse
import ast
import importlib
import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from collections import defaultdict
from datetime import datetime, timezone
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from genie4d_ros.launcher import Launcher, load_graph, resolve_params_file  # noqa: E402


def rss_bytes(pid: int) -> int | None:
    """Resident set size of a process from /proc (None once it is gone)."""
    try:
        with open(f"/proc/{pid}/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):
        return None


def slope_per_min(xs: list[float], ys: list[float]) -> float | None:
    """Least-squares slope dy/dx (None with fewer than 3 points)."""
    if len(xs) < 3:
        return None
    mx, my = sum(xs) / len(xs), sum(ys) / len(ys)
    den = sum((x - mx) ** 2 for x in xs)
    return sum((x - mx) * (y - my) for x, y in zip(xs, ys, strict=True)) / den if den else None


class Monitor:
    """An rclpy node that counts messages on every topic (raw, not decoded) and keeps the last diagnostics."""

    def __init__(self) -> None:
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.qos import qos_profile_sensor_data

        rclpy.init()
        self.rclpy, self.qos = rclpy, qos_profile_sensor_data
        self.node = rclpy.create_node("genie4d_soak_monitor")
        self.counts: dict[str, int] = defaultdict(int)
        self.diag: dict[str, dict[str, str]] = {}
        self.diag_t: dict[str, float] = {}
        self.lock = threading.Lock()
        self.subscribed: set[str] = {"/diagnostics"}
        self.node.create_subscription(DiagnosticArray, "/diagnostics", self._on_diag, 50)
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._spin, daemon=True)
        self.thread.start()

    def _spin(self) -> None:
        while not self._stop.is_set() and self.rclpy.ok():
            self.rclpy.spin_once(self.node, timeout_sec=0.1)

    def _on_diag(self, msg) -> None:
        with self.lock:
            self.counts["/diagnostics"] += 1
            for status in msg.status:
                self.diag[status.name] = {kv.key: kv.value for kv in status.values}
                self.diag_t[status.name] = time.monotonic()

    def discover(self) -> None:
        """Subscribe to every topic not yet counted (types imported from their Python packages)."""
        for topic, types in self.node.get_topic_names_and_types():
            if topic in self.subscribed or not types or topic.startswith("/rosout") or topic == "/parameter_events":
                continue
            pkg, _, name = types[0].partition("/msg/")
            try:
                cls = getattr(importlib.import_module(f"{pkg}.msg"), name)
            except (ImportError, AttributeError):
                continue  # a type this process cannot import: not counted (listed in the JSON)
            self.subscribed.add(topic)

            def count(_msg, topic=topic) -> None:
                with self.lock:
                    self.counts[topic] += 1

            self.node.create_subscription(cls, topic, count, self.qos, raw=True)

    def snapshot(self) -> tuple[dict[str, int], dict[str, dict[str, str]]]:
        with self.lock:
            return dict(self.counts), {k: dict(v) for k, v in self.diag.items()}

    def close(self) -> None:
        self._stop.set()
        self.thread.join(timeout=5)
        self.node.destroy_node()
        self.rclpy.try_shutdown()


def final_ingest_counts(log_path: Path) -> dict | None:
    """The last ``replay finished: {...}`` line of the ingest log."""
    text = log_path.read_text(errors="replace") if log_path.exists() else ""
    found = re.findall(r"replay finished: (\{[^}]*\})", text)
    return ast.literal_eval(found[-1]) if found else None


def plot(result: dict, png: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    samples = result["samples"]
    t = [s["t_min"] for s in samples]
    fig, axes = plt.subplots(3, 1, figsize=(9, 10), sharex=True)
    for name in result["nodes"] + ["soak_monitor"]:
        axes[0].plot(t, [(s["rss_mb"].get(name) or float("nan")) for s in samples], marker=".", label=name)
    axes[0].set_ylabel("RSS [MB]")
    axes[0].legend(fontsize=7)
    topics = sorted({k for s in samples for k in s["rates_hz"]})
    for topic in topics:
        axes[1].plot(t, [s["rates_hz"].get(topic, float("nan")) for s in samples], marker=".", label=topic)
    axes[1].set_ylabel("received rate [Hz]")
    axes[1].set_yscale("symlog")
    axes[1].legend(fontsize=6, ncol=2)
    axes[2].plot(t, [s.get("imu_published_by_ingest", 0) for s in samples], label="published by ingest")
    axes[2].plot(t, [s.get("imu_received_by_vio", 0) for s in samples], label="received by vigs_slam")
    axes[2].set_ylabel("IMU samples (cumulative)")
    axes[2].set_xlabel("minutes")
    axes[2].legend(fontsize=7)
    fin = result.get("final", {})
    fig.suptitle(f"genie4d soak: {result['minutes']} min at {result['rate']}x, looping {Path(result['bag']).name}; "
                 f"IMU lost at end: {fin.get('imu_lost')}\n({result['machine']})", fontsize=9)
    fig.tight_layout()
    fig.savefig(png, dpi=90)
    plt.close(fig)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=30.0)
    ap.add_argument("--bag", default=str(REPO / "bags" / "euroc_synth_10s.mcap"))
    ap.add_argument("--rate", type=float, default=1.0)
    ap.add_argument("--config", default="euroc")
    ap.add_argument("--graph", help="graph description (default: config/graph.yaml)")
    ap.add_argument("--sample-s", type=float, default=60.0, help="sampling period [s]")
    ap.add_argument("--out", default=str(REPO / "out" / "bench_soak"))
    ap.add_argument("--domain-id", type=int, default=100 + os.getpid() % 100)
    args = ap.parse_args()

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    os.environ["ROS_DOMAIN_ID"] = str(args.domain_id)  # private: other runs on this machine never see ours
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    os.environ.setdefault("ROS_LOG_DIR", str(out / "ros_log"))
    specs = load_graph(args.graph)
    names = [s.name for s in specs]
    consumers = 1 + ("vigs_slam" in names)  # this monitor and the VIO listen to the IMU and image topics
    overrides = {"ingest": [f"path:={args.bag}", f"rate:={args.rate}", "loop:=true",
                            f"wait_for_subscribers:={consumers}", "wait_timeout_s:=60.0"]}
    log_dir = out / "logs"
    for old in log_dir.glob("*.log"):
        old.unlink()
    monitor = Monitor()
    launcher = Launcher(specs, resolve_params_file(args.config), overrides, log_dir=log_dir)
    launcher.start()
    t0 = time.monotonic()
    started = datetime.now(timezone.utc).isoformat(timespec="seconds")
    samples: list[dict] = []
    prev_counts: dict[str, int] = {}
    prev_t = t0
    next_sample = t0 + args.sample_s
    stopped_early = None
    interrupted = threading.Event()  # SIGINT / SIGTERM: end the soak early, results still saved
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda signum, frame: interrupted.set())
    try:
        while time.monotonic() - t0 < args.minutes * 60.0:
            if interrupted.is_set():
                stopped_early = "interrupted (SIGINT/SIGTERM)"
                break
            if not launcher.poll():
                stopped_early = "a required node stopped"
                break
            monitor.discover()
            now = time.monotonic()
            if now >= next_sample:
                next_sample += args.sample_s
                counts, diag = monitor.snapshot()
                dt = now - prev_t
                rates = {k: round((v - prev_counts.get(k, 0)) / dt, 2) for k, v in counts.items()}
                prev_counts, prev_t = counts, now
                ingest, vio = diag.get("genie4d/ingest", {}), diag.get("genie4d/vigs_slam", {})
                s = {"t_min": round((now - t0) / 60.0, 2),
                     "rss_mb": {r.spec.name: (lambda b: round(b / 2**20, 1) if b else None)(rss_bytes(r.proc.pid))
                                for r in launcher.running.values()},
                     "rates_hz": rates, "loadavg_1min": round(os.getloadavg()[0], 2),
                     "imu_published_by_ingest": int(ingest.get("imu", 0)),
                     "imu_received_by_vio": int(vio.get("imu", 0)),
                     "ingest_loops": int(ingest.get("loops", 0)),
                     "images_dropped_backpressure": int(ingest.get("images_dropped_backpressure", 0)),
                     "vio_keyframes": int(vio.get("keyframes", 0)),
                     "vio_images_dropped_waiting": int(vio.get("images_dropped_waiting", 0))}
                s["rss_mb"]["soak_monitor"] = round((rss_bytes(os.getpid()) or 0) / 2**20, 1)
                samples.append(s)
                print(json.dumps(s), flush=True)
            time.sleep(0.5)
        # stop ingest first, then wait until the VIO's IMU count stops changing
        ingest_run = launcher.running.get("ingest")
        if ingest_run is not None and ingest_run.proc.poll() is None:
            ingest_run.proc.send_signal(signal.SIGINT)
            try:
                ingest_run.proc.wait(timeout=20)
            except subprocess.TimeoutExpired:  # stop() below escalates
                pass
        stable_since, last_vio = time.monotonic(), None
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline and time.monotonic() - stable_since < 3.5:
            _, diag = monitor.snapshot()
            vio_imu = diag.get("genie4d/vigs_slam", {}).get("imu")
            if vio_imu != last_vio:
                last_vio, stable_since = vio_imu, time.monotonic()
            time.sleep(0.25)
    finally:
        launcher.stop()
        counts, diag = monitor.snapshot()
        monitor.close()

    ingest_final = final_ingest_counts(log_dir / "ingest.log")
    vio = diag.get("genie4d/vigs_slam", {})
    restarts = [e for e in launcher.events if "crashed" in e]
    final = {"ingest_counts": ingest_final, "vio_diagnostics": vio, "all_diagnostics": diag,
             "imu_published_by_ingest": ingest_final.get("imu") if ingest_final else None,
             "imu_received_by_vio": int(vio["imu"]) if "imu" in vio else None}
    if final["imu_published_by_ingest"] is not None and final["imu_received_by_vio"] is not None:
        final["imu_lost"] = final["imu_published_by_ingest"] - final["imu_received_by_vio"]
    trends = {}
    for name in [*names, "soak_monitor"]:
        pts = [(s["t_min"], s["rss_mb"].get(name)) for s in samples if s["rss_mb"].get(name)]
        # skip the first two minutes (imports, first allocations, caches warming)
        late = [(x, y) for x, y in pts if x >= 2.0]
        slope = slope_per_min([x for x, _ in late], [y for _, y in late])
        trends[name] = {"rss_first_mb": pts[0][1] if pts else None, "rss_last_mb": pts[-1][1] if pts else None,
                        "rss_slope_mb_per_min_after_2min": round(slope, 3) if slope is not None else None}
    rate_spread = {}
    for topic in sorted({k for s in samples for k in s["rates_hz"]}):
        vals = [s["rates_hz"][topic] for s in samples[1:] if topic in s["rates_hz"]]  # minute 1 includes startup
        if vals:
            rate_spread[topic] = {"min_hz": min(vals), "max_hz": max(vals), "mean_hz": round(sum(vals) / len(vals), 2)}
    result = {
        "minutes": args.minutes, "bag": args.bag, "rate": args.rate, "nodes": names, "started_utc": started,
        "wall_s": round(time.monotonic() - t0, 1), "stopped_early": stopped_early,
        "machine": f"{os.cpu_count()}-core CPU (other load: see loadavg_1min of the samples)",
        "command": " ".join(["python benchmarks/bench_soak.py", *sys.argv[1:]]),
        "final": final, "rss_trend": trends, "rates_after_minute_1": rate_spread,
        "launcher_events": launcher.events, "restarts": restarts, "topics_counted": sorted(counts),
        "samples": samples,
    }
    (out / "soak.json").write_text(json.dumps(result, indent=2))
    try:
        plot(result, out / "soak.png")
    except ImportError:
        pass
    print(json.dumps({k: result[k] for k in ("minutes", "nodes", "final", "rss_trend", "restarts")}, indent=2))
    print(f"saved {out / 'soak.json'} and {out / 'soak.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
