"""The node graph under CPU load: `genie4d run` on the bundled sample beside N CPU-bound processes (each in its own
session, as separate services are) and an outside planner (tests/outside_planner.py: default QoS, PointCloud2
parsed by field names, an ActionToken every second while odometry flows).

    .venv/bin/python benchmarks/bench_graph_load.py --loads 0,1,2 --repeats 2 --out benchmarks/results/graph_load

Per run: keyframes -> points4d ratio, the Gaussian map's keyframes (queued, mapped, dropped; from the node's
``/diagnostics``), rollouts per planner token (and the token -> rollout delay the planner saw),
odometry ATE (SE(3), against the bag's ground truth), image -> odometry latency p50/p99 (receive times of the
recorder: the image and the odometry with the same stamp), the slowest node's ready and stop times, escalations past
SIGINT, and the run's exit status (3 = an expected output stayed empty). Writes ``graph_load.json`` (every run, the
summaries, the targets), ``graph_load.md`` and ``graph_load.png``.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))
from cpu_load import busy_processes  # noqa: E402

DEFAULT_BAG = ROOT / "bags" / "euroc_synth_10s.mcap"
TARGETS = {"idle_points4d_ratio": 0.9, "idle_rollouts_per_token": 1.0, "idle_map_ratio": 0.8,
           "loaded_points4d_ratio": 0.5, "loaded_rollouts_per_token": 1 / 3, "loaded_map_ratio": 0.5,
           "loaded_ate_vs_idle": 1.5, "stop_s": 2.0, "escalations": 0}
"""N = 0: >= 90 % of keyframes give points4d, every token gets a rollout, >= 80 % of the keyframes queued for the
Gaussian map are mapped (the dense BA maps one behind: the last waits for the end); N = 2: >= 50 % points4d, >= 1
rollout per 3 tokens, >= 50 % mapped, ATE <= 1.5 x the idle figure; every node stops within 2 s; no escalation past
SIGINT; never an empty output."""


def image_to_odometry_latency_ms(recording: Path) -> list[float]:
    """Receive time of genie4d/odometry minus that of the camera image with the same stamp [ms], per pose."""
    from rosbags.highlevel import AnyReader

    from genie4d_core.io.typestore import ros2_typestore

    images, odom = {}, {}
    with AnyReader([recording], default_typestore=ros2_typestore()) as reader:
        conns = [c for c in reader.connections if c.topic in ("/camera/image_raw", "/genie4d/odometry")]
        for conn, log_ns, raw in reader.messages(connections=conns):
            msg = reader.deserialize(raw, conn.msgtype)
            stamp = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
            (images if conn.topic == "/camera/image_raw" else odom)[stamp] = log_ns
    return [(t - images[s]) * 1e-6 for s, t in odom.items() if s in images]


def map_counts(recording: Path) -> dict[str, int]:
    """The ``vigs_slam`` Gaussian map's keyframe counts (``map_keyframes_*`` of its last ``/diagnostics`` entry:
    queued, mapped, refined, dropped_queue_full, ...) and ``messages``: how many ``genie4d/map`` clouds went out."""
    from rosbags.highlevel import AnyReader

    from genie4d_core.io.typestore import ros2_typestore

    counts: dict[str, int] = {"messages": 0}
    with AnyReader([recording], default_typestore=ros2_typestore()) as reader:
        conns = [c for c in reader.connections if c.topic in ("/diagnostics", "/genie4d/map")]
        for conn, _, raw in reader.messages(connections=conns):
            if conn.topic == "/genie4d/map":
                counts["messages"] += 1
                continue
            for status in reader.deserialize(raw, conn.msgtype).status:
                if status.name == "genie4d/vigs_slam":
                    counts.update({kv.key.removeprefix("map_keyframes_"): int(kv.value) for kv in status.values
                                   if kv.key.startswith("map_keyframes_")})
    return counts


def _round(x, digits: int):
    return None if x is None else round(float(x), digits)


def loop_closure_config(work: Path) -> Path:
    """The euroc preset with ``vigs_slam.loop_closure.enable`` (written to ``work``)."""
    import yaml

    data = yaml.safe_load((ROOT / "config" / "euroc.yaml").read_text())
    data.setdefault("vigs_slam", {}).setdefault("ros__parameters", {})["loop_closure"] = {"enable": True}
    path = work / "euroc_loop_closure.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def one_run(n_load: int, repeat: int, bag: Path, rate: float, work: Path, domain: int,
            config: Path | None = None) -> dict:
    from tests.outside_planner import run_beside

    env = {**os.environ, "ROS_DOMAIN_ID": str(domain), "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST",
           "ROS_LOG_DIR": str(work / "ros_log")}
    out = work / f"run_n{n_load}_r{repeat}"
    t0 = time.monotonic()
    with busy_processes(n_load):
        code, output, planner = run_beside([sys.executable, "-m", "genie4d_ros.cli", "run", "--bag", str(bag),
                                            "--out", str(out), "--rate", str(rate), "--quiet",
                                            *(("--config", str(config)) if config else ())], env,
                                           work / f"planner_n{n_load}_r{repeat}", timeout_s=900)
    wall_s = time.monotonic() - t0
    summary = json.loads((out / "summary.json").read_text()) if (out / "summary.json").exists() else {}
    topics = summary.get("topics", {})
    count = lambda t: topics.get(t, {}).get("messages", 0)  # noqa: E731
    lat = image_to_odometry_latency_ms(out / "recording.mcap") if (out / "recording.mcap").exists() else []
    maps = map_counts(out / "recording.mcap") if (out / "recording.mcap").exists() else {}
    health = summary.get("nodes_health", [])
    events = summary.get("launcher_events", [])
    delays = planner.get("token_to_rollout_s", [])
    row = {
        "load_processes": n_load, "repeat": repeat, "exit_code": code, "wall_s": round(wall_s, 1),
        "failures": summary.get("failures", [f"no summary: {output[-500:]}"]),
        "keyframes": count("/genie4d/keyframe"), "points4d": count("/genie4d/points4d"),
        "points4d_ratio": round(count("/genie4d/points4d") / max(1, count("/genie4d/keyframe")), 3),
        "planner_points4d": planner.get("points4d", 0), "planner_odometry": planner.get("odometry", 0),
        "tokens": planner.get("tokens_sent", 0), "rollouts": planner.get("rollout", 0),
        "rollouts_per_token": round(planner.get("rollout", 0) / max(1, planner.get("tokens_sent", 0)), 3),
        "token_to_rollout_s_p50": round(float(np.median(delays)), 3) if delays else None,
        "token_to_rollout_s_max": round(float(np.max(delays)), 3) if delays else None,
        "map_queued": maps.get("queued", 0), "map_mapped": maps.get("mapped", 0),
        "map_dropped": maps.get("dropped_queue_full", 0), "map_messages": maps.get("messages", 0),
        "map_ratio": round(maps.get("mapped", 0) / max(1, maps.get("queued", 0)), 3),
        "latent_actions": count("/genie4d/latent_action"), "odometry": count("/genie4d/odometry"),
        "ate_rmse_se3_m": _round((summary.get("odometry") or {}).get("ate_rmse_se3_m"), 4),
        "image_to_odometry_ms_p50": round(float(np.percentile(lat, 50)), 1) if lat else None,
        "image_to_odometry_ms_p99": round(float(np.percentile(lat, 99)), 1) if lat else None,
        "ready_s_max": max((h["ready_after_s"] or 0 for h in health), default=None),
        "stop_s_max": max((h["stop_s"] or 0 for h in health), default=None),
        "stop_s": {h["node"]: h["stop_s"] for h in health},
        "escalations": sum(" did not stop on " in e for e in events),
        "dropped": {h["node"]: h["dropped"] for h in health},
    }
    print(f"N={n_load} r{repeat}: exit {code}, points4d {row['points4d']}/{row['keyframes']}, rollouts "
          f"{row['rollouts']}/{row['tokens']}, map keyframes {row['map_mapped']}/{row['map_queued']}, ATE "
          f"{row['ate_rmse_se3_m']}, image->odometry p99 "
          f"{row['image_to_odometry_ms_p99']} ms, stop max {row['stop_s_max']} s, {wall_s:.0f} s", flush=True)
    return row


def summarise(rows: list[dict]) -> dict:
    by_n: dict[int, list[dict]] = {}
    for r in rows:
        by_n.setdefault(r["load_processes"], []).append(r)
    out = {}
    for n, rs in sorted(by_n.items()):
        ate = [r["ate_rmse_se3_m"] for r in rs if r["ate_rmse_se3_m"] is not None]
        out[n] = {"runs": len(rs), "points4d_ratio_min": min(r["points4d_ratio"] for r in rs),
                  "map_ratio_min": min(r["map_ratio"] for r in rs),
                  "rollouts_per_token_min": min(r["rollouts_per_token"] for r in rs),
                  "ate_rmse_se3_m_max": max(ate) if ate else None,
                  "ate_rmse_se3_m_median": float(np.median(ate)) if ate else None,
                  "image_to_odometry_ms_p99_max": max((r["image_to_odometry_ms_p99"] or 0) for r in rs),
                  "stop_s_max": max((r["stop_s_max"] or 0) for r in rs),
                  "escalations": sum(r["escalations"] for r in rs),
                  "failed_runs": sum(bool(r["failures"]) or r["exit_code"] != 0 for r in rs)}
    return out


def check_targets(summary: dict) -> dict:
    """Each target -> {value, target, met}; 'loaded' is the largest load measured."""
    checks: dict = {}
    if 0 in summary:
        idle = summary[0]
        checks["idle_points4d_ratio"] = (idle["points4d_ratio_min"], TARGETS["idle_points4d_ratio"], ">=")
        checks["idle_rollouts_per_token"] = (idle["rollouts_per_token_min"], TARGETS["idle_rollouts_per_token"], ">=")
        checks["idle_map_ratio"] = (idle["map_ratio_min"], TARGETS["idle_map_ratio"], ">=")
    loaded_n = max(summary)
    if loaded_n > 0:
        loaded = summary[loaded_n]
        checks["loaded_points4d_ratio"] = (loaded["points4d_ratio_min"], TARGETS["loaded_points4d_ratio"], ">=")
        checks["loaded_rollouts_per_token"] = (loaded["rollouts_per_token_min"],
                                               TARGETS["loaded_rollouts_per_token"], ">=")
        checks["loaded_map_ratio"] = (loaded["map_ratio_min"], TARGETS["loaded_map_ratio"], ">=")
        if 0 in summary and summary[0]["ate_rmse_se3_m_median"] and loaded["ate_rmse_se3_m_max"] is not None:
            checks["loaded_ate_vs_idle"] = (round(loaded["ate_rmse_se3_m_max"] / summary[0]["ate_rmse_se3_m_median"],
                                                  3), TARGETS["loaded_ate_vs_idle"], "<=")
    checks["stop_s"] = (max(s["stop_s_max"] for s in summary.values()), TARGETS["stop_s"], "<=")
    checks["escalations"] = (sum(s["escalations"] for s in summary.values()), TARGETS["escalations"], "<=")
    checks["failed_runs"] = (sum(s["failed_runs"] for s in summary.values()), 0, "<=")
    return {k: {"value": v, "target": t, "met": bool(v >= t if op == ">=" else v <= t)}
            for k, (v, t, op) in checks.items()}


def write_outputs(out: Path, doc: dict) -> None:
    out.mkdir(parents=True, exist_ok=True)
    (out / "graph_load.json").write_text(json.dumps(doc, indent=2))
    cols = ("load_processes", "repeat", "exit_code", "points4d", "keyframes", "points4d_ratio", "map_mapped",
            "map_queued", "map_dropped", "rollouts", "tokens", "rollouts_per_token", "token_to_rollout_s_max",
            "ate_rmse_se3_m", "image_to_odometry_ms_p50",
            "image_to_odometry_ms_p99", "ready_s_max", "stop_s_max", "escalations")
    lines = [f"# genie4d run under CPU load ({doc['machine']})", "",
             f"Command: `{doc['command']}`. N = CPU-bound processes beside the graph, each in its own session.", "",
             "| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for r in doc["runs"]:
        lines.append("| " + " | ".join("-" if r[c] is None else str(r[c]) for c in cols) + " |")
    lines += ["", "| target | value | bound | met |", "|---|---|---|---|"]
    for k, v in doc["targets"].items():
        lines.append(f"| {k} | {v['value']} | {round(v['target'], 3)} | {'yes' if v['met'] else 'NO'} |")
    (out / "graph_load.md").write_text("\n".join(lines) + "\n")
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return
    runs = doc["runs"]
    fig, axes = plt.subplots(1, 5, figsize=(18, 3.6))
    for ax, key, label in zip(axes, ("points4d_ratio", "map_ratio", "rollouts_per_token", "ate_rmse_se3_m",
                                     "image_to_odometry_ms_p99"),
                              ("points4d / keyframes", "map keyframes mapped / queued", "rollouts / planner token",
                               "odometry ATE SE(3) [m]", "image -> odometry p99 [ms]"), strict=True):
        xs = [r["load_processes"] + 0.08 * r["repeat"] for r in runs]
        ax.scatter(xs, [r[key] if r[key] is not None else np.nan for r in runs])
        ax.set_xlabel("CPU-bound processes beside the graph")
        ax.set_title(label, fontsize=10)
        ax.set_xticks(sorted({r["load_processes"] for r in runs}))
    fig.suptitle(f"genie4d run under CPU load ({doc['machine']})")
    fig.tight_layout()
    fig.savefig(out / "graph_load.png", dpi=100)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--loads", default="0,1,2", help="comma-separated numbers of CPU-bound processes")
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--rate", type=float, default=1.0)
    parser.add_argument("--bag", default=str(DEFAULT_BAG))
    parser.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "graph_load"))
    parser.add_argument("--keep", action="store_true", help="keep the run folders (printed)")
    parser.add_argument("--loop-closure", action="store_true",
                        help="run vigs_slam with loop closure on (the euroc preset + loop_closure.enable)")
    args = parser.parse_args(argv)
    loads = [int(x) for x in args.loads.split(",")]
    work = Path(tempfile.mkdtemp(prefix="genie4d_graph_load_"))
    config = loop_closure_config(work) if args.loop_closure else None
    rows = []
    try:
        for repeat in range(args.repeats):
            for n in loads:
                rows.append(one_run(n, repeat, Path(args.bag), args.rate, work, 60 + len(rows) % 30, config))
    finally:
        if args.keep:
            print(f"run folders in {work}")
        else:
            shutil.rmtree(work, ignore_errors=True)
    summary = summarise(rows)
    doc = {"machine": f"{os.cpu_count()} cores, {platform.processor() or platform.machine()}",
           "command": " ".join(["benchmarks/bench_graph_load.py", f"--loads {args.loads}",
                                f"--repeats {args.repeats}", f"--rate {args.rate}"]
                               + (["--loop-closure"] if args.loop_closure else [])),
           "loop_closure": bool(args.loop_closure),
           "bag": str(Path(args.bag).name), "runs": rows, "summary": {str(k): v for k, v in summary.items()},
           "targets": check_targets(summary)}
    write_outputs(Path(args.out), doc)
    for k, v in doc["targets"].items():
        print(f"{k}: {v['value']} (target {round(v['target'], 3)}) {'met' if v['met'] else 'NOT met'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
