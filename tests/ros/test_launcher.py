"""The pip-path launcher: graph description, presets, restart of a killed node, ordered shutdown."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time

import pytest
from helpers import write_bag

from genie4d_core.errors import ConfigError
from genie4d_ros.commands.launch import parse_overrides
from genie4d_ros.launcher import Launcher, NodeSpec, load_graph, resolve_params_file

pytestmark = pytest.mark.ros


def test_graph_and_presets() -> None:
    specs = {s.name: s for s in load_graph()}
    assert specs["ingest"].required and not specs["vigs_slam"].required
    assert list(specs).index("vigs_slam") < list(specs).index("ingest"), "consumers start before the replay"
    for preset in ("euroc", "tum", "phone"):
        assert resolve_params_file(preset).name == f"{preset}.yaml"
    with pytest.raises(ConfigError, match="unknown config preset 'mars'"):
        resolve_params_file("mars")


def test_a_bad_parameter_file_is_refused_before_launch(tmp_path) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text("vigs_slam:\n  ros__parameters:\n    imu_wait_sec: 0.1\n")
    with pytest.raises(ConfigError, match="imu_wait_sec"):
        resolve_params_file(str(bad))


def test_bad_graph_is_a_config_error(tmp_path) -> None:
    (tmp_path / "g.yaml").write_text("nodes:\n  - name: a\n")
    with pytest.raises(ConfigError, match="invalid graph description"):
        load_graph(tmp_path / "g.yaml")
    (tmp_path / "h.yaml").write_text("nodes:\n  - {name: a, module: m}\n  - {name: a, module: m}\n")
    with pytest.raises(ConfigError, match="unique"):
        load_graph(tmp_path / "h.yaml")


def test_parse_overrides() -> None:
    assert parse_overrides(["ingest.rate:=2.0", "ingest.loop=true"]) == {"ingest": ["rate:=2.0", "loop:=true"]}
    with pytest.raises(ConfigError):
        parse_overrides(["rate:=2"])


def test_killed_node_is_restarted_and_graph_stops_cleanly(ros_env, tmp_path) -> None:
    write_bag(tmp_path / "in.mcap", n_imu=400)
    spec = NodeSpec("ingest", "genie4d_ros.nodes.ingest", "ingest", max_restarts=2, window_s=60.0, required=True)
    launcher = Launcher([spec], resolve_params_file("euroc"),
                        {"ingest": [f"path:={tmp_path / 'in.mcap'}", "loop:=true"]}, env=ros_env,
                        log_dir=tmp_path / "logs")
    thread = threading.Thread(target=launcher.run, kwargs={"timeout_s": 60.0, "poll_s": 0.05}, daemon=True)
    thread.start()
    deadline = time.monotonic() + 20
    while "ingest" not in launcher.running and time.monotonic() < deadline:
        time.sleep(0.05)
    time.sleep(2.0)
    first = launcher.running["ingest"].proc
    os.kill(first.pid, signal.SIGKILL)
    deadline = time.monotonic() + 20
    while launcher.running["ingest"].proc is first and time.monotonic() < deadline:
        time.sleep(0.05)
    second = launcher.running["ingest"].proc
    assert second is not first and second.poll() is None, launcher.events
    assert any("crashed (exit -9); restarting (1/2)" in e for e in launcher.events)
    time.sleep(1.0)
    launcher.stop()
    thread.join(timeout=30)
    assert second.poll() is not None and "graph stopped" in launcher.events[-1]
    assert not launcher.escalations and launcher.stop_s["ingest"] <= 2.0, launcher.events
    # the node that stop() interrupted was not taken for a crash and restarted while run() was still polling
    after_stop = launcher.events[launcher.events.index("graph stopped"):]
    assert not any(e.startswith("started") for e in after_stop), launcher.events
    assert launcher.poll() is False
    assert "replaying" in (tmp_path / "logs" / "ingest.log").read_text()


def test_launch_cli_refuses_unknown_nodes(ros_env) -> None:
    proc = subprocess.run([sys.executable, "-m", "genie4d_ros.cli", "launch", "--nodes", "nope"], env=ros_env,
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "unknown node(s) ['nope']" in proc.stderr


def _launch_stand_in(monkeypatch) -> list:
    """Minimal ``launch`` / ``launch_ros`` modules (not packaged on the pip path) that record what the launch file
    builds; returns the list the stand-in Node appends its keyword arguments to."""
    import types

    built: list = []

    class Recorded:
        def __init__(self, *args, **kwargs):
            self.args, self.kwargs = args, kwargs

    class Node(Recorded):
        def __init__(self, **kwargs):
            super().__init__(**kwargs)
            built.append(kwargs)

    class LaunchConfiguration:
        def __init__(self, name):
            self.name = name

        def perform(self, context):
            return context[self.name]

    launch = types.ModuleType("launch")
    launch.LaunchDescription = Recorded
    actions = types.ModuleType("launch.actions")
    actions.DeclareLaunchArgument = actions.OpaqueFunction = actions.Shutdown = Recorded
    substitutions = types.ModuleType("launch.substitutions")
    substitutions.LaunchConfiguration = LaunchConfiguration
    launch_ros = types.ModuleType("launch_ros")
    ros_actions = types.ModuleType("launch_ros.actions")
    ros_actions.Node = Node
    for name, mod in (("launch", launch), ("launch.actions", actions), ("launch.substitutions", substitutions),
                      ("launch_ros", launch_ros), ("launch_ros.actions", ros_actions)):
        monkeypatch.setitem(sys.modules, name, mod)
    return built


def test_ros_launch_file_reads_the_same_graph(monkeypatch) -> None:
    """The launch file's OpaqueFunction, run against a stand-in of the launch API: one Node per graph.yaml entry in
    order, the preset and the recording passed on, the replay waiting for the others, required nodes end the graph."""
    import importlib.util
    from pathlib import Path

    built = _launch_stand_in(monkeypatch)
    path = Path(__file__).resolve().parents[2] / "launch" / "genie4d.launch.py"
    spec = importlib.util.spec_from_file_location("genie4d_launch", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    description = module.generate_launch_description()
    opaque = description.args[0][-1]
    nodes = opaque.kwargs["function"]({"config": "euroc", "path": "bags/x.mcap"})
    graph = load_graph()
    assert [n.kwargs["name"] for n in nodes] == [s.name for s in graph] == [b["name"] for b in built]
    preset = str(resolve_params_file("euroc"))
    for n, s in zip(nodes, graph, strict=True):
        kw = n.kwargs
        assert kw["executable"] == s.executable and kw["parameters"][0] == preset
        assert (kw["on_exit"] is not None) == s.required and kw["respawn"] == (s.max_restarts > 0 and not s.required)
    ingest = next(n.kwargs for n in nodes if n.kwargs["name"] == "ingest")
    others = ",".join(s.name for s in graph if s.name != "ingest")
    assert ingest["parameters"][1] == {"path": "bags/x.mcap", "wait_for_ready_nodes": others}


def test_node_that_refuses_its_configuration_is_not_restarted(ros_env, tmp_path) -> None:
    spec = NodeSpec("ingest", "genie4d_ros.nodes.ingest", "ingest", max_restarts=3, window_s=60.0, required=True)
    launcher = Launcher([spec], None, {"ingest": [f"path:={tmp_path / 'missing.mcap'}"]}, env=ros_env,
                        log_dir=tmp_path / "logs")
    launcher.run(timeout_s=60.0, poll_s=0.05)
    assert launcher.exit_codes["ingest"] == 2, launcher.events
    assert any("ingest refused to run (exit 2" in e for e in launcher.events), launcher.events
    assert sum(e.startswith("started ingest") for e in launcher.events) == 1, launcher.events
    assert "error" in (tmp_path / "logs" / "ingest.log").read_text()


def test_launch_replays_a_recording_only_when_the_graph_is_ready() -> None:
    from genie4d_ros.commands.launch import _replay_when_ready

    specs = [NodeSpec(n, f"genie4d_ros.nodes.{n}", n) for n in ("vigs_slam", "semantic4d", "ingest")]
    overrides: dict[str, list[str]] = {"ingest": ["path:=x.mcap"]}
    _replay_when_ready(specs, resolve_params_file("euroc"), overrides)
    assert overrides["ingest"] == ["path:=x.mcap", "wait_for_ready_nodes:=vigs_slam,semantic4d"]
    live = {"ingest": ["source:=capture"]}  # a live source starts at once; late nodes join
    _replay_when_ready(specs, None, live)
    assert live == {"ingest": ["source:=capture"]}
    chosen = {"ingest": ["wait_for_ready_nodes:=vigs_slam"]}  # the user's choice is kept
    _replay_when_ready(specs, None, chosen)
    assert chosen == {"ingest": ["wait_for_ready_nodes:=vigs_slam"]}
