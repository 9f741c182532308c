"""`genie4d run` end to end: separate node processes on real DDS, a replayed bag, every topic recorded to an MCAP
that opens with rosbags and mcap, a summary whose counts match the input."""
from __future__ import annotations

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
    n_imu, n_img = small_bag(tmp_path / "in.mcap")
    out = tmp_path / "run"
    proc = subprocess.run([sys.executable, "-m", "genie4d_ros.cli", "run", "--bag", str(tmp_path / "in.mcap"),
                           "--out", str(out), "--rate", "2", "--quiet"], env=ros_env, capture_output=True, text=True,
                          timeout=180)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    summary = json.loads((out / "summary.json").read_text())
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


def test_run_refuses_a_missing_bag(ros_env, tmp_path) -> None:
    proc = subprocess.run([sys.executable, "-m", "genie4d_ros.cli", "run", "--bag", str(tmp_path / "x.mcap")],
                          env=ros_env, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "no recording at" in proc.stderr


@pytest.mark.parametrize("output,message", [("/proc/genie4d/x.mcap", "cannot write"), ("x.bag", "must end in .mcap")])
def test_recorder_refuses_bad_output(ros_env, output, message) -> None:
    proc = subprocess.run([sys.executable, "-m", "genie4d_ros.nodes.recorder", "--ros-args", "-p",
                           f"output:={output}"], env=ros_env, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and message in proc.stderr, proc.stderr


def test_run_on_the_bundled_sample_tracks_the_ground_truth(ros_env, tmp_path) -> None:
    bag = Path(__file__).resolve().parents[2] / "bags" / "euroc_synth_10s.mcap"
    out = tmp_path / "run"
    proc = subprocess.run([sys.executable, "-m", "genie4d_ros.cli", "run", "--bag", str(bag), "--out", str(out),
                           "--quiet"], env=ros_env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    summary = json.loads((out / "summary.json").read_text())
    odo, topics = summary["odometry"], summary["topics"]
    assert topics["/imu/data_raw"]["messages"] == 2001 and topics["/camera/image_raw"]["messages"] == 201
    assert topics["/ground_truth/transform"]["messages"] > 900
    assert odo["poses"] > 100, summary["launcher_events"]
    assert odo["ate_rmse_se3_m"] < 0.1, "loose bound: the benchmark figures are in the README"
    assert abs(odo["sim3_scale"] - 1.0) < 0.05
    for topic in ("/genie4d/pose", "/genie4d/path", "/tf", "/genie4d/keyframe", "/diagnostics"):
        assert topics[topic]["messages"] > 0, topic
    assert (out / "trajectory.png").is_file() and (out / "trajectory_tum.txt").is_file()
