"""``genie4d run``: the main job. Launches the node graph as separate processes beside a recorder, replays a
recording through it, records every topic to ``DIR/recording.mcap``, then writes ``summary.json`` (message counts
and rates per topic) and ``report.html`` (+ PNG). Stages that exist publish into the graph; the report says
which ran."""
from __future__ import annotations

import argparse
import html
import json
import logging
import os
import threading
import time
from collections import defaultdict
from datetime import datetime, timezone
from pathlib import Path

from tqdm import tqdm

from genie4d_core.errors import ConfigError
from genie4d_core.io import SourceError, open_source
from genie4d_ros.launcher import Launcher, NodeSpec, load_graph, resolve_params_file

log = logging.getLogger("genie4d.run")

REPO = Path(__file__).resolve().parents[2]
DEFAULT_BAG = REPO / "bags" / "euroc_synth_10s.mcap"


def recording_stats(path: Path) -> dict:
    """Per topic: message count, type, rate [Hz] and the first/last receive times, from one pass (no decoding)."""
    from mcap.reader import make_reader

    topics: dict = defaultdict(lambda: {"messages": 0})
    with open(path, "rb") as f:
        reader = make_reader(f)
        for schema, channel, message in reader.iter_messages():
            t = topics[channel.topic]
            t["type"] = schema.name if schema else ""
            t["messages"] += 1
            t.setdefault("first_ns", message.log_time)
            t["last_ns"] = message.log_time
    for t in topics.values():
        span = (t["last_ns"] - t["first_ns"]) * 1e-9
        t["rate_hz"] = round((t["messages"] - 1) / span, 2) if span > 0 else None
    return dict(sorted(topics.items()))


def odometry_vs_ground_truth(recording: Path, bag: Path, png: Path) -> dict | None:
    """ATE of ``genie4d/odometry`` (read back from the recording) against the input's own ground truth."""
    from genie4d_core.eval.errors import EvalError
    from genie4d_core.eval.plot import plot_trajectories
    from genie4d_core.eval.trajectory import ate
    from genie4d_core.io import open_source

    with open_source(bag, require_calibration=False) as src:
        gt = src.ground_truth(stop_at_damage=True)
    with open_source(recording, require_calibration=False, ground_truth_topic="/genie4d/odometry") as src:
        est = src.ground_truth()
    result: dict = {"poses": len(est), "ground_truth_poses": len(gt)}
    if len(est) < 3 or len(gt) < 3:
        result["note"] = "no odometry or no ground truth in the recording"
        return result
    try:
        se3, sim3 = ate(est, gt, "se3"), ate(est, gt, "sim3")
    except EvalError as exc:
        result["note"] = str(exc)
        return result
    plot_trajectories(png, gt, se3, title=f"genie4d run: genie4d/odometry on {bag.name}")
    return {**result, "ate_rmse_se3_m": se3.rmse_m, "ate_rmse_sim3_m": sim3.rmse_m, "sim3_scale": sim3.scale,
            "alignment": "SE(3) Umeyama over poses associated within 10 ms", "plot": png.name}


def write_report(out: Path, summary: dict) -> None:
    rows = "".join(f"<tr><td>{html.escape(k)}</td><td>{html.escape(v.get('type', ''))}</td><td>{v['messages']}</td>"
                   f"<td>{v['rate_hz'] if v['rate_hz'] is not None else '-'}</td></tr>"
                   for k, v in summary["topics"].items())
    png = ""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        names = [k for k, v in summary["topics"].items() if v["rate_hz"]]
        fig, ax = plt.subplots(figsize=(7, 0.35 * len(names) + 1.2))
        ax.barh(names, [summary["topics"][k]["rate_hz"] for k in names])
        ax.set_xlabel("received rate [Hz]")
        ax.set_title(f"genie4d run: {Path(summary['input']).name} at {summary['rate']}x")
        fig.tight_layout()
        fig.savefig(out / "rates.png", dpi=100)
        plt.close(fig)
        png = '<img src="rates.png" alt="message rates per topic">'
    except ImportError:
        pass
    events = "".join(f"<li>{html.escape(e)}</li>" for e in summary["launcher_events"])
    odo = summary.get("odometry") or {}
    if "ate_rmse_se3_m" in odo:
        odo_html = (f"<h2>odometry</h2><p>ATE RMSE {odo['ate_rmse_se3_m']:.4f} m (SE(3)), "
                    f"{odo['ate_rmse_sim3_m']:.4f} m (Sim(3), scale {odo['sim3_scale']:.4f}) over {odo['poses']} "
                    f"poses of genie4d/odometry against the input's ground truth.</p>"
                    f"<img src=\"{odo['plot']}\" alt=\"trajectory\">")
    else:
        odo_html = f"<h2>odometry</h2><p>{html.escape(odo.get('note', 'not run'))}</p>"
    (out / "report.html").write_text(f"""<!doctype html><html><head><meta charset="utf-8"><title>genie4d run</title>
<style>body{{font-family:sans-serif;margin:2em}}td,th{{padding:2px 10px;text-align:left}}img{{max-width:100%}}
</style></head><body>
<h1>genie4d run</h1><p>input <code>{html.escape(summary['input'])}</code> ({summary['input_kind']},
{summary['input_duration_s']} s) replayed at {summary['rate']}x in {summary['wall_s']} s
on {html.escape(summary['machine'])}; nodes: {', '.join(summary['nodes'])}. Recording: <code>recording.mcap</code>.
Command: <code>{html.escape(summary['command'])}</code></p>
{odo_html}
<h2>topics</h2><table><tr><th>topic</th><th>type</th><th>messages</th><th>rate [Hz]</th></tr>{rows}</table>{png}
<h2>launcher</h2><ul>{events}</ul></body></html>""", encoding="utf-8")


def cmd_run(args: argparse.Namespace) -> int:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    bag = Path(args.bag) if args.bag else DEFAULT_BAG
    if not bag.exists():
        hint = " (make bags regenerates the bundled samples)" if bag == DEFAULT_BAG else ""
        raise ConfigError(f"no recording at {bag}{hint}")
    with open_source(bag) as source:
        try:
            span = source.time_span_ns()  # from the index for bags: no pass over a multi-GB file
        except SourceError as exc:  # replay what precedes the damage; the ingest node reports it too
            log.warning("%s; replaying the readable part", exc)
            span = None
        kind, duration_s = source.kind, (span[1] - span[0]) * 1e-9 if span else 0.0
    stamp = datetime.now(timezone.utc).strftime("%Y%m%dT%H%M%SZ")
    out = Path(args.out) if args.out else REPO / "out" / f"run_{stamp}"
    if out.exists() and any(out.iterdir()):
        raise ConfigError(f"output folder {out} is not empty")
    out.mkdir(parents=True, exist_ok=True)
    graph = load_graph(args.graph)
    recorder = NodeSpec("recorder", "genie4d_ros.nodes.recorder", "recorder", max_restarts=0, window_s=60.0)
    overrides = {"recorder": [f"output:={out / 'recording.mcap'}"],
                 # the recorder and every consumer node must be listening before the replay starts
                 "ingest": [f"path:={bag}", f"rate:={args.rate}", f"wait_for_subscribers:={len(graph)}"],
                 "vigs_slam": [f"trajectory_path:={out / 'trajectory_tum.txt'}"]}
    launcher = Launcher([recorder, *graph], resolve_params_file(args.config), overrides, log_dir=out / "logs")
    t0 = time.monotonic()
    runner = threading.Thread(target=launcher.run, kwargs={"timeout_s": duration_s / args.rate + 60.0}, daemon=True)
    runner.start()
    with tqdm(total=round(duration_s, 1), unit="s", desc="replay", disable=args.quiet) as bar:
        while runner.is_alive():
            runner.join(timeout=0.5)
            bar.n = round(min(duration_s, (time.monotonic() - t0) * args.rate), 1)
            bar.refresh()
    wall_s = time.monotonic() - t0
    topics = recording_stats(out / "recording.mcap")
    odometry = odometry_vs_ground_truth(out / "recording.mcap", bag, out / "trajectory.png")
    summary = {
        "input": str(bag), "input_kind": kind, "input_duration_s": round(duration_s, 3), "rate": args.rate,
        "wall_s": round(wall_s, 2), "machine": f"{os.cpu_count()} cores", "nodes": [s.name for s in graph],
        "command": " ".join(["genie4d run", f"--bag {bag}", f"--rate {args.rate}", f"--out {out}"]),
        "odometry": odometry, "topics": topics, "launcher_events": launcher.events,
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    write_report(out, summary)
    print(f"recording {out / 'recording.mcap'}: {sum(t['messages'] for t in topics.values())} messages on "
          f"{len(topics)} topics; report {out / 'report.html'}")
    if odometry and "ate_rmse_se3_m" in odometry:
        print(f"odometry: {odometry['poses']} poses, ATE {odometry['ate_rmse_se3_m']:.4f} m (SE(3)), "
              f"Sim(3) scale {odometry['sim3_scale']:.4f}")
    return 0


def register(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--bag", help=f"recording to replay (default: {DEFAULT_BAG.relative_to(REPO)})")
    parser.add_argument("--out", help="output folder (default: out/run_<UTC time>)")
    parser.add_argument("--rate", type=float, default=1.0, help="replay speed (x real time)")
    parser.add_argument("--config", default="euroc", help="parameter preset (euroc, tum, phone) or YAML file")
    parser.add_argument("--graph", help="graph description (default: config/graph.yaml)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.set_defaults(func=cmd_run)
