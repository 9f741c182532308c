"""Every node stops within 2 s of SIGINT or SIGTERM, in every state: while it loads torch and its models, once ready
and idle, and mid-replay with the whole graph busy (the launcher measures each stop; an escalation to SIGTERM or
SIGKILL is a failure). Real processes on real DDS; the state is read from genie4d/node_state, not guessed."""
from __future__ import annotations

import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from genie4d_ros.launcher import STOP_TARGET_S, Launcher, load_graph, resolve_params_file
from tests.helpers import write_bag

pytestmark = pytest.mark.ros

BAG = Path(__file__).resolve().parents[2] / "bags" / "euroc_synth_10s.mcap"
NODES = ("vigs_slam", "semantic4d", "world_model", "recorder", "ingest")


def _params(node: str, tmp_path: Path) -> list[str]:
    if node == "recorder":
        return ["-p", f"output:={tmp_path / 'rec.mcap'}"]
    if node == "ingest":
        write_bag(tmp_path / "in.mcap", n_imu=400)
        return ["-p", f"path:={tmp_path / 'in.mcap'}", "-p", "loop:=true"]
    return []


def _stop_in_state(node: str, state: str, sig: signal.Signals, env: dict, context, tmp_path: Path,
                   tries: int = 3) -> tuple[float, str]:
    """Start ``node``, wait until genie4d/node_state reports ``state``, send ``sig``; returns (seconds to exit, log).
    Asserts the exit status is 0 (a clean stop, files closed).

    The loading state lasts about 2 s; on a busy machine DDS discovery can take longer, and the first state this
    listener then receives is ``ready`` (the topic keeps only the newest). Such a start did not reach the state under
    test: it is stopped and the node started again, up to ``tries`` times."""
    for attempt in range(tries):
        (tmp_path / f"try{attempt}").mkdir()
        result = _start_and_stop(node, state, sig, env, context, tmp_path / f"try{attempt}")
        if result is not None:
            return result
    pytest.fail(f"{node} was ready before its {state!r} state reached the listener in {tries} starts")


def _start_and_stop(node: str, state: str, sig: signal.Signals, env: dict, context,
                    tmp_path: Path) -> tuple[float, str] | None:
    """One start of :func:`_stop_in_state`; None when ``state`` was passed before the listener saw it."""
    import rclpy
    from diagnostic_msgs.msg import DiagnosticStatus
    from rclpy.executors import SingleThreadedExecutor

    from genie4d_ros.health import STATE_TOPIC, WATCH_QOS, state_values

    seen: list[str] = []
    listener = rclpy.create_node("shutdown_test", context=context)
    listener.create_subscription(DiagnosticStatus, STATE_TOPIC,
                                 lambda m: seen.append(state_values(m)["state"]) if m.name == node else None, WATCH_QOS)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(listener)
    log = tmp_path / f"{node}.log"
    with open(log, "w") as out:
        proc = subprocess.Popen([sys.executable, "-m", f"genie4d_ros.nodes.{node}", "--ros-args",
                                 *_params(node, tmp_path)], env=env, stdout=out, stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + 60
        while state not in seen and "ready" not in seen and proc.poll() is None and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.01)
        if state == "loading" and "ready" in seen:
            return None  # missed: the finally below kills this start
        assert state in seen, (f"{node} never reported {state!r} (seen {seen})", log.read_text()[-2000:])
        t0 = time.monotonic()
        proc.send_signal(sig)
        try:
            proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
            pytest.fail(f"{node} did not stop within 15 s of {sig.name} in state {state}")
        took = time.monotonic() - t0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        executor.shutdown()
        listener.destroy_node()
    text = log.read_text()
    assert proc.returncode == 0, (proc.returncode, text[-3000:])
    assert "Traceback" not in text, text[-3000:]
    return took, text


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
@pytest.mark.parametrize("node", ["semantic4d", "world_model"])
def test_learned_node_stops_while_loading(node, sig, ros_env, rclpy_context, tmp_path) -> None:
    took, log = _stop_in_state(node, "loading", sig, ros_env, rclpy_context, tmp_path)
    assert took <= STOP_TARGET_S, f"{node} took {took:.2f} s to stop on {sig.name} while loading"
    assert "ready after" not in log  # it stopped in the loading, not after it


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
@pytest.mark.parametrize("node", NODES)
def test_node_stops_when_ready(node, sig, ros_env, rclpy_context, tmp_path) -> None:
    took, _ = _stop_in_state(node, "ready", sig, ros_env, rclpy_context, tmp_path)
    assert took <= STOP_TARGET_S, f"{node} took {took:.2f} s to stop on {sig.name} once ready"


def test_busy_graph_stops_within_target_without_escalation(ros_env, tmp_path) -> None:
    """The whole graph mid-replay (odometry, mapping, inference, rollouts running): the launcher's ordered stop
    takes each node down within the target, on SIGINT alone."""
    graph = load_graph()
    ready = ",".join(s.name for s in graph if s.name != "ingest")
    launcher = Launcher(graph, resolve_params_file("euroc"),
                        {"ingest": [f"path:={BAG}", "loop:=true", f"wait_for_ready_nodes:={ready}"]},
                        env=ros_env, log_dir=tmp_path / "logs")
    thread = threading.Thread(target=launcher.run, kwargs={"timeout_s": 120.0, "poll_s": 0.05}, daemon=True)
    thread.start()
    ingest_log = tmp_path / "logs" / "ingest.log"
    deadline = time.monotonic() + 90
    # busy: every node ready, then 4 s of replay (tracking, keyframes into the mapper and the inference)
    while time.monotonic() < deadline and "graph ready" not in (ingest_log.read_text() if ingest_log.exists() else ""):
        time.sleep(0.1)
    assert "graph ready" in ingest_log.read_text(), launcher.events
    time.sleep(4.0)
    launcher.stop()
    thread.join(timeout=60)
    assert not launcher.escalations, (launcher.escalations, launcher.events)
    assert set(launcher.stop_s) == set(NODES) - {"recorder"}, launcher.stop_s
    slow = {n: s for n, s in launcher.stop_s.items() if s > STOP_TARGET_S}
    assert not slow, (slow, launcher.events)
    assert not any(e.startswith("FAILURE") for e in launcher.events), launcher.events
    for name in launcher.stop_s:
        text = (tmp_path / "logs" / f"{name}.log").read_text()
        assert "Traceback" not in text, (name, text[-3000:])


_SIGNAL_RIGHT_AFTER_READY = """
import sys
import rclpy
from rclpy.node import Node
from genie4d_ros.nodes._main import serve

def factory():
    node = Node("race_probe")
    rclpy.shutdown()  # what rclpy's signal handler does: here, the instant the node is built and reports ready
    return node

sys.exit(serve("race_probe", factory, ["race_probe"]))
"""


def test_signal_between_ready_and_spin_stops_cleanly(ros_env) -> None:
    """A SIGTERM that lands after the node reported ready but before its spin started (the context is already
    shut down when the spin begins): exit 0, and no traceback from a half-built executor."""
    out = subprocess.run([sys.executable, "-c", _SIGNAL_RIGHT_AFTER_READY], env=ros_env, capture_output=True,
                         text=True, timeout=60)
    assert out.returncode == 0, out.stderr[-3000:]
    assert "Traceback" not in out.stderr + out.stdout, out.stderr[-3000:]
