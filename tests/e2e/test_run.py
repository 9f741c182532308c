"""`genie4d run` end to end: separate node processes on real DDS, a replayed bag, every topic recorded to an MCAP
that opens with rosbags and mcap, a summary whose counts match the input; on the bundled sample, labelled 4D points
arrive with valid fields and ActionTokens sent on genie4d/action_cmd yield rollouts."""
from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from rosbags.highlevel import AnyReader

from genie4d_core.io import open_source, open_writer
from genie4d_core.io.calibration import euroc_cam0
from genie4d_core.io.typestore import ros2_typestore
from genie4d_core.types import ImageFrame, ImuNoise, ImuSample
from tests.outside_planner import run_beside

T0 = 1_403_636_579_763_555_584


def small_bag(path: Path, seconds: float = 2.0) -> tuple[int, int]:
    cam = replace(euroc_cam0(), width=160, height=120, fx=100.0, fy=100.0, cx=80.0, cy=60.0)
    rng = np.random.default_rng(0)
    n_imu = int(seconds * 200)
    with open_writer("mcap", path, {"cam0": cam}, ImuNoise()) as w:
        for i in range(n_imu):
            t = T0 + i * 5_000_000
            w.write(ImuSample(t, rng.normal(size=3), rng.normal(size=3), "imu0"))
            if i % 10 == 0:
                w.write(ImageFrame(t, rng.integers(0, 256, (120, 160), dtype=np.uint8), "mono8", "cam0", "cam0"))
    return n_imu, n_imu // 10


def test_run_records_every_topic(ros_env, tmp_path) -> None:
    """Noise images and random IMU: every input topic is recorded, and the run says loudly (exit 3, summary,
    report) that the graph's outputs stayed empty instead of passing as a quiet run."""
    n_imu, n_img = small_bag(tmp_path / "in.mcap")
    out = tmp_path / "run"
    proc = subprocess.run([sys.executable, "-m", "genie4d_ros.cli", "run", "--bag", str(tmp_path / "in.mcap"),
                           "--out", str(out), "--rate", "2", "--quiet"], env=ros_env, capture_output=True, text=True,
                          timeout=300)
    summary = json.loads((out / "summary.json").read_text())
    assert proc.returncode == 3, proc.stdout + proc.stderr
    for topic in ("/genie4d/odometry", "/genie4d/points4d", "/genie4d/latent_action"):
        assert f"FAILED: {topic} is empty" in proc.stderr and f"{topic} is empty" in summary["failures"]
    assert "FAILED: /genie4d/odometry is empty" in (out / "report.html").read_text()
    topics = summary["topics"]
    assert topics["/imu/data_raw"]["messages"] == n_imu, summary["launcher_events"]
    assert topics["/camera/image_raw"]["messages"] == n_img
    assert topics["/camera/camera_info"]["messages"] == n_img
    assert topics["/tf_static"]["messages"] >= 1
    assert (out / "report.html").is_file() and (out / "rates.png").is_file()
    with AnyReader([out / "recording.mcap"], default_typestore=ros2_typestore()) as reader:
        for conn, _, raw in reader.messages():
            reader.deserialize(raw, conn.msgtype)
    with open_source(out / "recording.mcap") as src:  # our own reader: same IMU stamps as the input
        imu_out = [s.t_ns for s in src if isinstance(s, ImuSample)]
    assert imu_out == [T0 + i * 5_000_000 for i in range(n_imu)]


def test_run_refuses_an_unknown_allow_empty_topic(ros_env, tmp_path) -> None:
    proc = subprocess.run([sys.executable, "-m", "genie4d_ros.cli", "run", "--out", str(tmp_path / "r"),
                           "--allow-empty", "/genie4d/nope"], env=ros_env, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "--allow-empty" in proc.stderr and "/genie4d/nope" in proc.stderr


def test_run_refuses_a_missing_bag(ros_env, tmp_path) -> None:
    proc = subprocess.run([sys.executable, "-m", "genie4d_ros.cli", "run", "--bag", str(tmp_path / "x.mcap")],
                          env=ros_env, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "no recording at" in proc.stderr


@pytest.mark.parametrize("output,message", [("/proc/genie4d/x.mcap", "cannot write"), ("x.bag", "must end in .mcap")])
def test_recorder_refuses_bad_output(ros_env, output, message) -> None:
    proc = subprocess.run([sys.executable, "-m", "genie4d_ros.nodes.recorder", "--ros-args", "-p",
                           f"output:={output}"], env=ros_env, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and message in proc.stderr, proc.stderr


REPO = Path(__file__).resolve().parents[2]


def _bench_graph_load():
    spec = importlib.util.spec_from_file_location("bench_graph_load", REPO / "benchmarks" / "bench_graph_load.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod
WORLD_MODEL_LANDED = (importlib.util.find_spec("genie4d_core.worldmodel.rollout") is not None
                      and (REPO / "genie4d_core" / "worldmodel" / "checkpoints" / "default.pt").is_file())


def test_run_on_the_bundled_sample_tracks_the_ground_truth(ros_env, tmp_path) -> None:
    """`genie4d run` with an outside planner beside it (tests/outside_planner.py: default QoS, fields by name)."""
    from genie4d_ros.conversions import cloud_to_structured

    bag = REPO / "bags" / "euroc_synth_10s.mcap"
    out = tmp_path / "run"
    # Half real time: four nodes share the 2 cores with the recorder, and a slow moment of a loaded CI machine made
    # the VIO drop a sixth of the frames at 1x (ATE 0.37 m in one fresh-clone run of 2026-12-21, 0.02 m otherwise).
    # Whether the graph keeps up at 1x is a benchmark figure (README, `make run`), not what this test checks.
    code, output, planner = run_beside([sys.executable, "-m", "genie4d_ros.cli", "run", "--bag", str(bag), "--out",
                                        str(out), "--rate", "0.5", "--quiet"], ros_env, tmp_path / "planner", 400)
    assert code == 0, output
    summary = json.loads((out / "summary.json").read_text())
    assert not summary["failures"], summary["failures"]
    # what the outside planner got (loose bounds; the load benchmark has the figures): odometry with its TF,
    # 4D points in odom parsed by field name, latent actions, and an answer to its tokens
    assert planner["odometry"] > 100 and "odom->base_link" in planner["tf_pairs"], planner
    assert planner["points4d"] >= 0.5 * summary["topics"]["/genie4d/keyframe"]["messages"], planner
    assert planner["points4d_frames"] == ["odom"] and planner["points4d_nonfinite"] == 0
    assert {"x", "y", "z", "t", "label"} <= set(planner["points4d_fields"])
    if WORLD_MODEL_LANDED:
        assert planner["tokens_sent"] > 5 and planner["rollout"] >= planner["tokens_sent"] / 3, planner
        assert planner["latent_action"] > 0, planner
    # one health row per node: ready before the replay, inputs taken, nothing restarted
    health = {row["node"]: row for row in summary["nodes_health"]}
    assert set(health) == {"recorder", "vigs_slam", "semantic4d", "world_model", "ingest"}, health
    for row in health.values():
        assert row["state"] == "ready" and row["ready_after_s"] > 0 and row["messages_in"] > 0, row
        assert row["restarts"] == 0, row
    assert health["semantic4d"]["messages_out"] == summary["points4d"]["points4d_messages"]
    bench = _bench_graph_load()
    latency = bench.image_to_odometry_latency_ms(out / "recording.mcap")
    assert len(latency) > 100 and min(latency) >= 0, "each pose is received after its image"
    maps = bench.map_counts(out / "recording.mcap")  # the Gaussian map went out, its counts are on /diagnostics
    assert maps["messages"] > 0 and 0 < maps["mapped"] <= maps["queued"], maps
    odo, topics = summary["odometry"], summary["topics"]
    assert topics["/imu/data_raw"]["messages"] == 2001 and topics["/camera/image_raw"]["messages"] == 201
    assert topics["/ground_truth/transform"]["messages"] > 900
    assert odo["poses"] > 100, summary["launcher_events"]
    assert odo["ate_rmse_se3_m"] < 0.1, "loose bound: the benchmark figures are in the README"
    assert abs(odo["sim3_scale"] - 1.0) < 0.05
    for topic in ("/genie4d/pose", "/genie4d/path", "/tf", "/genie4d/keyframe", "/diagnostics"):
        assert topics[topic]["messages"] > 0, topic
    assert (out / "trajectory.png").is_file() and (out / "trajectory_tum.txt").is_file()
    # the replay waited for the recorder to record the outputs (wait_for_recorded_topics): every pose the VIO wrote
    # to its trajectory was published after the recorder subscribed (one may be lost at the very end of the graph)
    written = [ln for ln in (out / "trajectory_tum.txt").read_text().splitlines() if not ln.startswith("#")]
    assert topics["/genie4d/odometry"]["messages"] >= len(written) - 1, (len(written), summary["launcher_events"])
    # semantic 4D points: every message has the documented layout, finite values, times <= 0 (relative to stamp)
    p4 = summary["points4d"]
    assert p4["points4d_messages"] > 0, (p4, summary["launcher_events"])
    assert p4["points4d_messages"] == topics["/genie4d/points4d"]["messages"] and p4["points4d_undecodable"] == 0
    assert topics["/genie4d/labels"]["messages"] == 1 and (out / "points4d.png").is_file()
    with AnyReader([out / "recording.mcap"], default_typestore=ros2_typestore()) as reader:
        conns = [c for c in reader.connections if c.topic == "/genie4d/points4d"]
        for conn, _, raw in reader.messages(connections=conns):
            msg = reader.deserialize(raw, conn.msgtype)
            assert msg.header.frame_id == "odom"
            assert [f.name for f in msg.fields] == ["x", "y", "z", "t", "track_id", "label", "confidence", "rgb"]
            pts = cloud_to_structured(msg)
            assert len(pts) > 0 and all(np.isfinite(pts[f]).all() for f in ("x", "y", "z", "t", "confidence"))
            assert (pts["t"] <= 0).all() and (pts["label"] < 9).all()
    if WORLD_MODEL_LANDED:  # ActionTokens sent during the replay yield rollouts
        assert p4["rollout_messages"] > 0 and p4["latent_action_messages"] > 0, (p4, summary["launcher_events"])
        assert p4["rollout_messages"] == topics["/genie4d/rollout"]["messages"]
