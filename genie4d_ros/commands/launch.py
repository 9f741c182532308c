"""``genie4d launch``: run the node graph of config/graph.yaml as one process per node (pip path launcher). A
recording replayed by ``ingest`` starts once every other launched node is ready."""
from __future__ import annotations

import argparse
import logging
import signal
from pathlib import Path

from genie4d_core.errors import ConfigError
from genie4d_ros.launcher import Launcher, load_graph, resolve_params_file


def parse_overrides(items: list[str] | None) -> dict[str, list[str]]:
    """``NODE.PARAM:=VALUE`` (or ``=``) items -> {node: ["PARAM:=VALUE", ...]}."""
    out: dict[str, list[str]] = {}
    for item in items or []:
        key, sep, value = item.partition(":=") if ":=" in item else item.partition("=")
        node, dot, param = key.partition(".")
        if not sep or not dot or not node or not param:
            raise ConfigError(f"--param expects NODE.PARAM:=VALUE, got {item!r}")
        out.setdefault(node, []).append(f"{param}:={value}")
    return out


def _replay_when_ready(specs: list, params_file: Path | None, overrides: dict[str, list[str]]) -> None:
    """A recording replayed by ``ingest`` starts once every other launched node is ready (``wait_for_ready_nodes``,
    unless given); a live source (camera, capture) starts at once and late nodes join."""
    names = [s.name for s in specs]
    if "ingest" not in names or any(o.startswith("wait_for_ready_nodes:=") for o in overrides.get("ingest", [])):
        return
    from genie4d_core.config import load_params_file

    source = "bag"
    if params_file is not None and "ingest" in (loaded := load_params_file(params_file)):
        source = loaded["ingest"].source
    for o in overrides.get("ingest", []):
        if o.startswith("source:="):
            source = o.partition(":=")[2]
    others = [n for n in names if n != "ingest"]
    if source == "bag" and others:
        overrides.setdefault("ingest", []).append("wait_for_ready_nodes:=" + ",".join(others))


def _raise_interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt


def cmd_launch(args: argparse.Namespace) -> int:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    specs = load_graph(args.graph)
    if args.nodes:
        wanted = args.nodes.split(",")
        unknown = sorted(set(wanted) - {s.name for s in specs})
        if unknown:
            raise ConfigError(f"unknown node(s) {unknown} (graph has {[s.name for s in specs]})")
        specs = [s for s in specs if s.name in wanted]
    overrides = parse_overrides(args.param)
    unknown = sorted(set(overrides) - {s.name for s in specs})
    if unknown:
        raise ConfigError(f"--param names node(s) {unknown} that are not launched")
    params_file = resolve_params_file(args.config)
    _replay_when_ready(specs, params_file, overrides)
    launcher = Launcher(specs, params_file, overrides, log_dir=Path(args.log_dir) if args.log_dir else None)
    signal.signal(signal.SIGTERM, _raise_interrupt)  # SIGTERM stops the graph as cleanly as Ctrl-C
    try:
        launcher.run(timeout_s=args.timeout_s)
    except KeyboardInterrupt:
        launcher.stop()
    return 0


def register(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", help="parameter preset (euroc, tum, phone) or a ros__parameters YAML file")
    parser.add_argument("--nodes", help="comma-separated subset of the graph's nodes")
    parser.add_argument("--param", action="append", help="NODE.PARAM:=VALUE (repeatable)")
    parser.add_argument("--graph", help="graph description (default: config/graph.yaml)")
    parser.add_argument("--log-dir", help="write each node's output to DIR/<node>.log")
    parser.add_argument("--timeout-s", type=float, help="stop the graph after this many seconds")
    parser.set_defaults(func=cmd_launch)
