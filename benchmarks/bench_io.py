"""Reader benchmark: genie4d's ``open_source`` against plain rosbags iteration on the same file, and peak memory
against recording length (it must stay flat: the reader streams).

    .venv/bin/python benchmarks/bench_io.py [--duration-s 60] [--format mcap|ros1] [--out out/bench_io]

Writes ``results.json`` and ``reader.png`` into --out. The recording is EuRoC-shaped (752x480 mono8 at 20 Hz,
IMU at 200 Hz, ground truth at 100 Hz), written by genie4d's own writer with textured, slowly moving content.
"""
from __future__ import annotations

import argparse
import json
import platform
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from genie4d_core.io import open_source, open_writer
from genie4d_core.io.calibration import EUROC_IMU_NOISE, euroc_cam0
from genie4d_core.types import ImageFrame, ImuSample, PoseSample

T0_NS = 1_403_636_579_763_555_584


def make_recording(path: Path, duration_s: float, fmt: str) -> None:
    cam = euroc_cam0()
    rng = np.random.default_rng(0)
    base = (rng.random((cam.height + 64, cam.width + 64)) * 255).astype(np.uint8)
    with open_writer(fmt, path, {"cam0": cam}, EUROC_IMU_NOISE, layout="euroc") as w:
        for i in range(int(duration_s * 200)):
            t = T0_NS + i * 5_000_000
            w.write(ImuSample(t, rng.normal(0, 0.1, 3), np.array([9.81, 0, 0]) + rng.normal(0, 0.1, 3), "imu0"))
            if i % 10 == 0:
                k = (i // 10) % 64
                w.write(ImageFrame(t, np.ascontiguousarray(base[k:k + cam.height, k:k + cam.width]), "mono8", "cam0",
                                   "cam0"))
            if i % 2 == 0:
                w.write(PoseSample(t, np.array([i * 1e-3, 0, 1]), np.array([0, 0, 0, 1.0]), "world", "body"))


def time_rosbags(path: Path) -> tuple[float, int]:
    from rosbags.highlevel import AnyReader

    from genie4d_core.io.typestore import ros1_typestore, ros2_typestore

    store = ros1_typestore() if path.suffix == ".bag" else ros2_typestore()
    start, n = time.perf_counter(), 0
    with AnyReader([path], default_typestore=store) as reader:
        conns = [c for c in reader.connections if c.msgtype != "tf2_msgs/msg/TFMessage"]
        for conn, _, raw in reader.messages(connections=conns):
            reader.deserialize(raw, conn.msgtype)
            n += 1
    return time.perf_counter() - start, n


def time_genie4d(path: Path) -> tuple[float, int]:
    start, n = time.perf_counter(), 0
    with open_source(path) as src:
        for _ in src:
            n += 1
    return time.perf_counter() - start, n


def peak_rss_mib(path: Path) -> float:
    """Peak RSS of a fresh process that reads the whole recording (so runs don't share a heap)."""
    code = ("import resource, sys; from genie4d_core.io import open_source\n"
            "src = open_source(sys.argv[1])\nfor _ in src: pass\n"
            "print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)")
    out = subprocess.run([sys.executable, "-c", code, str(path)], capture_output=True, text=True, check=True)
    return int(out.stdout.strip().splitlines()[-1]) / 1024.0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--duration-s", type=float, default=60.0)
    parser.add_argument("--format", choices=("mcap", "ros1"), default="mcap")
    parser.add_argument("--out", default="out/bench_io")
    parser.add_argument("--repeats", type=int, default=2)
    args = parser.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    suffix = ".mcap" if args.format == "mcap" else ".bag"
    results: dict = {"machine": f"{platform.processor() or platform.machine()}, {resource.getpagesize()} B pages, "
                                f"Python {platform.python_version()}", "format": args.format, "runs": {}}
    lengths = sorted({min(15.0, args.duration_s), args.duration_s})
    for duration in lengths:
        path = out / f"rec_{int(duration)}s{suffix}"
        if not path.exists():
            t0 = time.perf_counter()
            make_recording(path, duration, args.format)
            print(f"wrote {path} ({path.stat().st_size / 2**20:.0f} MiB) in {time.perf_counter() - t0:.1f} s")
        size_mb = path.stat().st_size / 1e6
        plain = min(time_rosbags(path)[0] for _ in range(args.repeats))
        ours_t, n = min((time_genie4d(path) for _ in range(args.repeats)), key=lambda r: r[0])
        rss = peak_rss_mib(path)
        run = {"duration_s": duration, "file_mb": round(size_mb, 1), "messages": n,
               "rosbags_s": round(plain, 3), "genie4d_s": round(ours_t, 3), "ratio": round(ours_t / plain, 3),
               "genie4d_msgs_per_s": round(n / ours_t), "genie4d_mb_per_s": round(size_mb / ours_t, 1),
               "rosbags_mb_per_s": round(size_mb / plain, 1), "peak_rss_mib": round(rss, 1)}
        results["runs"][f"{int(duration)}s"] = run
        print(json.dumps(run))
    runs = list(results["runs"].values())
    results["memory_growth_mib"] = round(runs[-1]["peak_rss_mib"] - runs[0]["peak_rss_mib"], 1)
    results["target_ratio_le_1.5"] = all(r["ratio"] <= 1.5 for r in runs)
    (out / "results.json").write_text(json.dumps(results, indent=2))
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, (a, b) = plt.subplots(1, 2, figsize=(9, 3.5))
        labels = [f"{int(r['duration_s'])} s" for r in runs]
        x = np.arange(len(runs))
        a.bar(x - 0.2, [r["rosbags_mb_per_s"] for r in runs], 0.4, label="rosbags AnyReader + deserialize")
        a.bar(x + 0.2, [r["genie4d_mb_per_s"] for r in runs], 0.4, label="genie4d open_source (typed samples)")
        a.set_xticks(x, labels), a.set_ylabel("MB/s"), a.legend(fontsize=7), a.set_title("reader throughput")
        b.plot([r["duration_s"] for r in runs], [r["peak_rss_mib"] for r in runs], "o-")
        b.set_xlabel("recording length [s]"), b.set_ylabel("peak RSS [MiB]"), b.set_title("memory vs length")
        b.set_ylim(0, max(r["peak_rss_mib"] for r in runs) * 1.3)
        fig.suptitle(f"{args.format}: {results['machine']}", fontsize=8)
        fig.tight_layout()
        fig.savefig(out / "reader.png", dpi=110)
    except ImportError:
        print("matplotlib missing: no PNG")
    print(f"results in {out / 'results.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
