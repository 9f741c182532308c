"""Faults with real processes on real DDS: kill -9 a node mid-replay. The launcher restarts it, the VIO
re-initialises and says so in /diagnostics, and the recording made so far stays readable — also when the
recorder itself is the one killed (its MCAP is recovered up to the last complete chunk)."""
from __future__ import annotations

import os
import signal
import threading
import time
from pathlib import Path

import pytest

from genie4d_core.io import open_source
from genie4d_ros.launcher import Launcher, NodeSpec, resolve_params_file

pytestmark = pytest.mark.ros

BAG = Path(__file__).resolve().parents[2] / "bags" / "euroc_synth_10s.mcap"


def graph(out: Path, env: dict, recorder_restarts: int = 0, rate: float = 1.0) -> Launcher:
    """The recorder, vigs_slam and ingest replaying the 10 s sample at ``rate``."""
    specs = [NodeSpec("recorder", "genie4d_ros.nodes.recorder", "recorder", max_restarts=recorder_restarts),
             NodeSpec("vigs_slam", "genie4d_ros.nodes.vigs_slam", "vigs_slam", max_restarts=2),
             NodeSpec("ingest", "genie4d_ros.nodes.ingest", "ingest", max_restarts=2, required=True)]
    overrides = {"recorder": [f"output:={out / 'recording.mcap'}", "chunk_size:=65536"],
                 "ingest": [f"path:={BAG}", f"rate:={rate}", "wait_for_subscribers:=2"]}
    return Launcher(specs, resolve_params_file("euroc"), overrides, env=env, log_dir=out / "logs")


def start(launcher: Launcher) -> threading.Thread:
    thread = threading.Thread(target=launcher.run, kwargs={"timeout_s": 120.0, "poll_s": 0.05}, daemon=True)
    thread.start()
    deadline = time.monotonic() + 20
    while len(launcher.running) < 3 and time.monotonic() < deadline:
        time.sleep(0.05)
    return thread


def test_kill_vio_mid_replay(ros_env, tmp_path) -> None:
    # Half rate: the restarted process needs 2-3 s to import and as long again to discover the latched camera mount
    # on a busy machine, then a moving start; at full rate a 10 s sample killed 3 s in could end before that.
    launcher = graph(tmp_path, ros_env, rate=0.5)
    thread = start(launcher)
    log_path = tmp_path / "logs" / "vigs_slam.log"
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and "VIO started" not in (log_path.read_text() if log_path.exists() else ""):
        time.sleep(0.1)
    time.sleep(3.0)  # the VIO is tracking by now (the sample starts with 1 s still: static start)
    victim = launcher.running["vigs_slam"].proc
    os.kill(victim.pid, signal.SIGKILL)
    killed_ns = time.time_ns()
    thread.join(timeout=120)
    assert not launcher.escalations, launcher.events  # every node stopped on SIGINT, within the target
    assert any("vigs_slam crashed (exit -9); restarting (1/2)" in e for e in launcher.events), launcher.events
    log = log_path.read_text()
    assert log.count("VIO started") == 2, log[-2000:]  # the restarted node initialises again
    # odometry was recorded (receive time) before the kill and again after the restart
    from mcap.reader import make_reader

    with open(tmp_path / "recording.mcap", "rb") as f:
        received = [m.log_time for _, ch, m in make_reader(f).iter_messages(topics=["/genie4d/odometry"])]
    assert any(t < killed_ns for t in received), "odometry before the kill"
    assert any(t > killed_ns + 500_000_000 for t in received), "odometry from the restarted node"


def test_kill_recorder_leaves_a_readable_recording(ros_env, tmp_path) -> None:
    launcher = graph(tmp_path, ros_env)
    thread = start(launcher)
    rec = tmp_path / "recording.mcap"
    deadline = time.monotonic() + 60  # data flows once every node is up: later on a slow machine than a fixed wait
    while time.monotonic() < deadline and (rec.stat().st_size if rec.exists() else 0) < 256 * 1024:
        time.sleep(0.1)
    time.sleep(3.0)  # a few seconds of replay recorded (the old fixed 5 s wait found an empty file on a slow CPU)
    os.kill(launcher.running["recorder"].proc.pid, signal.SIGKILL)
    thread.join(timeout=120)
    assert not launcher.escalations, launcher.events
    assert any("recorder crashed (exit -9)" in e for e in launcher.events)
    assert any("ingest exited cleanly" in e for e in launcher.events), "the graph kept running without it"
    with open_source(tmp_path / "recording.mcap", require_calibration=False) as src:
        assert src.kind.endswith("-recovered")
        samples = list(src)
    assert len(samples) > 100, "what was recorded before the kill is kept"
