"""``genie4d run``: the main job. Launches the node graph as separate processes beside a recorder, replays a
recording through it, records every topic to ``DIR/recording.mcap``, then writes ``summary.json`` (message counts
and rates per topic, odometry ATE, semantic-4D points and world-model rollout counts, a health row per node) and
``report.html`` (+ PNGs: rates, trajectory, 4D points). The replay starts once every node is ready (models loaded);
after it the graph finishes what it received before it is stopped. Exit status 3 when an output the graph's nodes
must deliver stayed empty (odometry, points4d, latent actions) or the replay never started."""
from __future__ import annotations

import argparse
import html
import json
import logging
import os
import sys
import threading
import time
from collections import defaultdict
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
from tqdm import tqdm

from genie4d_core.errors import ConfigError
from genie4d_core.io import SourceError, open_source
from genie4d_ros.launcher import Launcher, NodeSpec, load_graph, resolve_params_file

log = logging.getLogger("genie4d.run")

REPO = Path(__file__).resolve().parents[2]
DEFAULT_BAG = REPO / "bags" / "euroc_synth_10s.mcap"
SENSOR_CONSUMERS = ("vigs_slam",)  # graph nodes subscribed to the camera and IMU topics (the replay waits for them)
NODE_OUTPUT = {"vigs_slam": "/genie4d/odometry", "semantic4d": "/genie4d/points4d",
               "world_model": "/genie4d/latent_action"}
"""The output each graph node must deliver: the replay starts once the recorder records them (it would miss the first
seconds of odometry otherwise, on a machine busy starting the graph), and the run fails when one stays empty."""
EXIT_EMPTY_OUTPUT = 3
"""Exit status of a run whose graph left an expected output empty, or whose replay never started."""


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


def points4d_summary(recording: Path, png: Path, last_messages: int = 8) -> dict:
    """Message counts of ``genie4d/points4d`` (with point and per-label counts), ``genie4d/latent_action`` and
    ``genie4d/rollout``, read back from the recording, and a top-view figure of the last ``last_messages`` point
    clouds coloured by time (plus the last rollouts in red). A cloud that does not decode is counted in
    ``points4d_undecodable``."""
    from rosbags.highlevel import AnyReader

    from genie4d_core.io.typestore import ros2_typestore
    from genie4d_ros.conversions import cloud_to_structured

    wanted = {"/genie4d/points4d", "/genie4d/rollout", "/genie4d/latent_action", "/genie4d/labels"}
    clouds, rollouts, n_points, labels, names = [], [], 0, {}, None
    result: dict = {"points4d_messages": 0, "rollout_messages": 0, "latent_action_messages": 0,
                    "points4d_undecodable": 0}
    with AnyReader([recording], default_typestore=ros2_typestore()) as reader:
        conns = [c for c in reader.connections if c.topic in wanted]
        for conn, _, raw in reader.messages(connections=conns):
            msg = reader.deserialize(raw, conn.msgtype)
            if conn.topic == "/genie4d/points4d":
                result["points4d_messages"] += 1
                try:
                    pts = cloud_to_structured(msg)
                except ValueError:
                    result["points4d_undecodable"] += 1
                    continue
                n_points += len(pts)
                if "label" in (pts.dtype.names or ()):
                    for k, v in zip(*np.unique(pts["label"], return_counts=True), strict=True):
                        labels[int(k)] = labels.get(int(k), 0) + int(v)
                clouds = [*clouds[-(last_messages - 1):], pts] if last_messages > 1 else [pts]
            elif conn.topic == "/genie4d/rollout":
                result["rollout_messages"] += 1
                try:
                    rollouts = [*rollouts[-3:], cloud_to_structured(msg)]
                except ValueError:
                    pass
            elif conn.topic == "/genie4d/latent_action":
                result["latent_action_messages"] += 1
            elif conn.topic == "/genie4d/labels":
                try:
                    names = {d["id"]: d["name"] for d in json.loads(msg.data)["labels"]}
                except (ValueError, KeyError, TypeError):
                    names = None
    result["points4d_points"] = n_points
    if result["points4d_messages"]:
        result["points_per_message"] = round(n_points / result["points4d_messages"], 1)
    result["label_counts"] = {(names or {}).get(k, str(k)): v for k, v in sorted(labels.items())}
    if not clouds:
        result["note"] = "no genie4d/points4d in the recording"
        return result
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return result
    pts = np.concatenate([np.stack([c["x"], c["y"], c["t"]], axis=1).astype(float) for c in clouds
                          if {"x", "y", "t"} <= set(c.dtype.names or ())] or [np.zeros((0, 3))])
    fig, ax = plt.subplots(figsize=(7, 6))
    sc = ax.scatter(pts[:, 0], pts[:, 1], c=pts[:, 2], s=2, cmap="viridis")
    fig.colorbar(sc, ax=ax, label="t relative to its message stamp [s]")
    for r in rollouts:
        ax.scatter(r["x"], r["y"], s=3, c="tab:red", alpha=0.5)
    ax.set_xlabel("x odom [m]")
    ax.set_ylabel("y odom [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_title(f"genie4d/points4d: last {len(clouds)} messages (top view)" + (", rollouts red" if rollouts else ""))
    fig.tight_layout()
    fig.savefig(png, dpi=100)
    plt.close(fig)
    result["plot"] = png.name
    return result


def node_health(recording: Path, launcher: Launcher) -> list[dict]:
    """One row per launched node: its last genie4d/node_state (ready time, messages in/out, drops) read back from the
    recording, and the launcher's restarts, exit status and stop time."""
    from rosbags.highlevel import AnyReader

    from genie4d_core.io.typestore import ros2_typestore

    states: dict[str, dict] = {}
    with AnyReader([recording], default_typestore=ros2_typestore()) as reader:
        conns = [c for c in reader.connections if c.topic == "/genie4d/node_state"]
        for conn, _, raw in reader.messages(connections=conns):
            msg = reader.deserialize(raw, conn.msgtype)
            states[msg.name] = {kv.key: kv.value for kv in msg.values}
    rows = []
    for name in launcher.running:
        st = states.get(name, {})
        restarts = sum(e.startswith(f"{name} crashed") and "restarting" in e for e in launcher.events)

        rows.append({"node": name, "state": st.get("state", "never seen"),
                     "ready_after_s": _number(st, "ready_after_s", float), "messages_in": _number(st, "messages_in"),
                     "messages_out": _number(st, "messages_out"), "dropped": _number(st, "dropped"),
                     "restarts": restarts, "exit_code": launcher.exit_codes.get(name),
                     "stop_s": launcher.stop_s.get(name)})
    return rows


def _number(values: dict, key: str, cast=int):
    try:
        return cast(values[key])
    except (KeyError, ValueError):
        return None


def empty_outputs(graph: list[NodeSpec], topics: dict, allowed: set[str]) -> list[str]:
    """Expected outputs (``NODE_OUTPUT`` of the graph's nodes, less ``allowed``) with no message in the recording."""
    return [NODE_OUTPUT[s.name] for s in graph if s.name in NODE_OUTPUT and NODE_OUTPUT[s.name] not in allowed
            and not topics.get(NODE_OUTPUT[s.name], {}).get("messages")]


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
    cols = ("node", "state", "ready_after_s", "messages_in", "messages_out", "dropped", "restarts", "exit_code",
            "stop_s")
    health = "".join("<tr>" + "".join(f"<td>{html.escape('-' if row[c] is None else str(row[c]))}</td>" for c in cols)
                     + "</tr>" for row in summary["nodes_health"])
    health_html = ("<h2>nodes</h2><table><tr>" + "".join(f"<th>{c}</th>" for c in cols) + f"</tr>{health}</table>")
    failed_html = "".join(f"<p><b>FAILED: {html.escape(f)}</b></p>" for f in summary["failures"])
    odo = summary.get("odometry") or {}
    if "ate_rmse_se3_m" in odo:
        odo_html = (f"<h2>odometry</h2><p>ATE RMSE {odo['ate_rmse_se3_m']:.4f} m (SE(3)), "
                    f"{odo['ate_rmse_sim3_m']:.4f} m (Sim(3), scale {odo['sim3_scale']:.4f}) over {odo['poses']} "
                    f"poses of genie4d/odometry against the input's ground truth.</p>"
                    f"<img src=\"{odo['plot']}\" alt=\"trajectory\">")
    else:
        odo_html = f"<h2>odometry</h2><p>{html.escape(odo.get('note', 'not run'))}</p>"
    p4 = summary.get("points4d") or {}
    if p4.get("points4d_messages"):
        labels = ", ".join(f"{html.escape(k)} {v}" for k, v in p4.get("label_counts", {}).items())
        p4_html = (f"<h2>semantic 4D points and world model</h2><p>{p4['points4d_messages']} genie4d/points4d "
                   f"messages, {p4['points4d_points']} points ({p4.get('points_per_message', 0)} per message); "
                   f"labels: {labels}. World model: {p4['latent_action_messages']} latent actions, "
                   f"{p4['rollout_messages']} rollouts (one per accepted ActionToken on genie4d/action_cmd).</p>"
                   + (f"<img src=\"{p4['plot']}\" alt=\"4D points\">" if p4.get("plot") else ""))
    else:
        p4_html = f"<h2>semantic 4D points</h2><p>{html.escape(p4.get('note', 'not run'))}</p>"
    (out / "report.html").write_text(f"""<!doctype html><html><head><meta charset="utf-8"><title>genie4d run</title>
<style>body{{font-family:sans-serif;margin:2em}}td,th{{padding:2px 10px;text-align:left}}img{{max-width:100%}}
</style></head><body>
<h1>genie4d run</h1><p>input <code>{html.escape(summary['input'])}</code> ({summary['input_kind']},
{summary['input_duration_s']} s) replayed at {summary['rate']}x in {summary['wall_s']} s
on {html.escape(summary['machine'])}; nodes: {', '.join(summary['nodes'])}. Recording: <code>recording.mcap</code>.
Command: <code>{html.escape(summary['command'])}</code></p>
{failed_html}
{odo_html}
{p4_html}
{health_html}
<h2>topics</h2><table><tr><th>topic</th><th>type</th><th>messages</th><th>rate [Hz]</th></tr>{rows}</table>{png}
<h2>launcher</h2><ul>{events}</ul></body></html>""", encoding="utf-8")


def cmd_run(args: argparse.Namespace) -> int:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    allowed = {t.strip() for t in (args.allow_empty or "").split(",") if t.strip()}
    if "all" in allowed:
        allowed |= set(NODE_OUTPUT.values())
    unknown = sorted(allowed - set(NODE_OUTPUT.values()) - {"all"})
    if unknown:
        raise ConfigError(f"--allow-empty: {unknown} are not graph outputs ({', '.join(NODE_OUTPUT.values())})")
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
    n_wait = 1 + sum(s.name in SENSOR_CONSUMERS for s in graph)  # the recorder + the sensor consumers
    ready = ",".join(["recorder", *(s.name for s in graph if s.name != "ingest")])
    overrides = {"recorder": [f"output:={out / 'recording.mcap'}"],
                 # every node must be ready (models loaded) and listening before the replay starts
                 "ingest": [f"path:={bag}", f"rate:={args.rate}", f"wait_for_subscribers:={n_wait}",
                            f"wait_for_ready_nodes:={ready}", f"ready_timeout_s:={args.ready_timeout_s}"],
                 "vigs_slam": [f"trajectory_path:={out / 'trajectory_tum.txt'}"]}
    outputs = [NODE_OUTPUT[s.name] for s in graph if s.name in NODE_OUTPUT]
    if outputs:
        overrides["ingest"].append("wait_for_recorded_topics:=" + ",".join(outputs))
    launcher = Launcher([recorder, *graph], resolve_params_file(args.config), overrides, log_dir=out / "logs")
    t0 = time.monotonic()
    # the readiness wait, the replay and the drain after it (ingest's drain_timeout_s, 30 s) bound the run
    timeout_s = args.ready_timeout_s + duration_s / args.rate + 60.0
    runner = threading.Thread(target=launcher.run, kwargs={"timeout_s": timeout_s}, daemon=True)
    runner.start()
    ingest_log = out / "logs" / "ingest.log"
    with tqdm(total=round(duration_s, 1), unit="s", desc="replay", disable=args.quiet) as bar:
        replay_t0, replayed = None, False
        bar.set_postfix_str("waiting for every node to be ready")
        while runner.is_alive():
            runner.join(timeout=0.5)
            if replayed:  # the bag is done; the graph is finishing (no more rate figures to show)
                continue
            if replay_t0 is None:  # the replay starts once ingest logs that the graph is ready
                if _log_has(ingest_log, "graph ready after"):
                    replay_t0 = time.monotonic()
                    bar.set_postfix_str("")
                continue
            bar.n = round(min(duration_s, (time.monotonic() - replay_t0) * args.rate), 1)
            if bar.n >= bar.total:
                replayed = True
                bar.set_postfix_str("replayed; the graph finishes what it received")
            bar.refresh()
    wall_s = time.monotonic() - t0
    topics = recording_stats(out / "recording.mcap")
    odometry = odometry_vs_ground_truth(out / "recording.mcap", bag, out / "trajectory.png")
    points4d = points4d_summary(out / "recording.mcap", out / "points4d.png")
    health = node_health(out / "recording.mcap", launcher)
    failures = [f"{t} is empty" for t in empty_outputs(graph, topics, allowed)]
    if launcher.exit_codes.get("ingest", 0) != 0:
        failures.insert(0, f"ingest exited {launcher.exit_codes['ingest']}: {_last_error(out / 'logs' / 'ingest.log')}")
    failures += [e.removeprefix("FAILURE: ") for e in launcher.events if e.startswith("FAILURE: ")]
    summary = {
        "input": str(bag), "input_kind": kind, "input_duration_s": round(duration_s, 3), "rate": args.rate,
        "wall_s": round(wall_s, 2), "machine": f"{os.cpu_count()} cores", "nodes": [s.name for s in graph],
        "command": " ".join(["genie4d run", f"--bag {bag}", f"--rate {args.rate}", f"--out {out}"]),
        "failures": failures, "odometry": odometry, "points4d": points4d, "nodes_health": health, "topics": topics,
        "launcher_events": launcher.events,
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    write_report(out, summary)
    print(f"recording {out / 'recording.mcap'}: {sum(t['messages'] for t in topics.values())} messages on "
          f"{len(topics)} topics; report {out / 'report.html'}")
    if odometry and "ate_rmse_se3_m" in odometry:
        print(f"odometry: {odometry['poses']} poses, ATE {odometry['ate_rmse_se3_m']:.4f} m (SE(3)), "
              f"Sim(3) scale {odometry['sim3_scale']:.4f}")
    if points4d.get("points4d_messages"):
        print(f"points4d: {points4d['points4d_messages']} messages, {points4d['points4d_points']} points; world model: "
              f"{points4d['latent_action_messages']} latent actions, {points4d['rollout_messages']} rollouts")
    for f in failures:
        print(f"genie4d run: FAILED: {f}", file=sys.stderr)
    return EXIT_EMPTY_OUTPUT if failures else 0


def _log_has(log_path: Path, text: str) -> bool:
    try:
        return text in log_path.read_text(errors="replace")
    except OSError:
        return False


def _last_error(log_path: Path) -> str:
    """The last error line of a node log (or a pointer to the log)."""
    try:
        lines = [ln for ln in log_path.read_text(errors="replace").splitlines() if "error" in ln.lower()]
    except OSError:
        lines = []
    return lines[-1].strip() if lines else f"see {log_path}"


def register(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--bag", help=f"recording to replay (default: {DEFAULT_BAG.relative_to(REPO)})")
    parser.add_argument("--out", help="output folder (default: out/run_<UTC time>)")
    parser.add_argument("--rate", type=float, default=1.0, help="replay speed (x real time)")
    parser.add_argument("--config", default="euroc", help="parameter preset (euroc, tum, phone) or YAML file")
    parser.add_argument("--graph", help="graph description (default: config/graph.yaml)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.add_argument("--allow-empty", metavar="TOPICS",
                        help="comma-separated graph outputs that may stay empty without failing the run (or 'all'); "
                             f"by default an empty {', '.join(NODE_OUTPUT.values())} of a launched node exits "
                             f"{EXIT_EMPTY_OUTPUT}")
    parser.add_argument("--ready-timeout-s", type=float, default=180.0,
                        help="longest wait for every node to be ready before the replay (then exit "
                             f"{EXIT_EMPTY_OUTPUT} naming the node)")
    parser.set_defaults(func=cmd_run)
