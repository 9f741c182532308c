"""Sensor faults injected into a replay of the bundled sample, through the whole graph (real processes, real DDS):
an IMU gap of 0.5 s, a camera dropout of 2 s, duplicated and backwards stamps, NaN/inf IMU samples, an image of
the wrong size and one of an unknown encoding, and (separately) a corrupted chunk. Expected: counted, logged drops,
the dropout bridged by the IMU — no node crashes, no non-finite value is published."""
from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from genie4d_core.eval import ate
from genie4d_core.io import open_source
from genie4d_core.io.writers import McapWriter
from genie4d_core.types import ImageFrame, ImuSample, PoseSample

pytestmark = pytest.mark.ros

BAG = Path(__file__).resolve().parents[2] / "bags" / "euroc_synth_10s.mcap"


def faulty_copy(path: Path, chunk_size: int = 1 << 20) -> dict:
    """The sample with faults injected; returns what was injected."""
    injected = {"nan_imu": 0, "duplicate": 0, "backwards": 0, "wrong_size": 0, "bad_encoding": 0}
    with open_source(BAG) as src:
        t0 = None
        with McapWriter(path, src.cameras, src.imu_noise, chunk_size=chunk_size) as w:
            for s in src:
                t0 = s.t_ns if t0 is None else t0
                rel = (s.t_ns - t0) * 1e-9
                if isinstance(s, ImuSample):
                    if 3.0 <= rel < 3.5:
                        continue  # IMU gap
                    if abs(rel - 4.0) < 0.0025 or abs(rel - 4.1) < 0.0025:
                        bad = np.array([np.nan, 0, 0]) if rel < 4.05 else np.array([np.inf, 0, 0])
                        w.write(replace(s, accel_mps2=bad))
                        injected["nan_imu"] += 1
                        continue
                    w.write(s)
                    if abs(rel - 2.0) < 0.0025:
                        w.write(s)  # duplicated stamp
                        injected["duplicate"] += 1
                    if abs(rel - 2.5) < 0.0025:  # received in order, header stamp jumps back
                        late = replace(s, t_ns=s.t_ns - 20_000_000)
                        msg = w.factory.imu(late, "imu0", w.imu_topic)
                        w._emit(w.imu_topic, "sensor_msgs/msg/Imu", s.t_ns + 1, msg)
                        injected["backwards"] += 1
                elif isinstance(s, ImageFrame):
                    if 5.0 <= rel < 7.0:
                        continue  # camera dropout
                    if abs(rel - 8.0) < 0.025:
                        w.write(replace(s, image=np.zeros((100, 100), np.uint8)))
                        injected["wrong_size"] += 1
                        continue
                    if abs(rel - 8.5) < 0.025:
                        msg = w.factory.image(s, "cam0", "/camera/image_raw")
                        msg.encoding = "yuv422"
                        w._emit("/camera/image_raw", "sensor_msgs/msg/Image", s.t_ns, msg)
                        injected["bad_encoding"] += 1
                        continue
                    w.write(s)
                elif isinstance(s, PoseSample):
                    w.write(s)
    return injected


def run(bag: Path, out: Path, env: dict) -> dict:
    proc = subprocess.run([sys.executable, "-m", "genie4d_ros.cli", "run", "--bag", str(bag), "--out", str(out),
                           "--quiet"], env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return json.loads((out / "summary.json").read_text())


def test_faults_are_dropped_counted_and_survived(ros_env, tmp_path) -> None:
    injected = faulty_copy(tmp_path / "faulty.mcap")
    assert all(injected.values()), injected
    summary = run(tmp_path / "faulty.mcap", tmp_path / "run", ros_env)
    assert not any("crashed" in e for e in summary["launcher_events"]), summary["launcher_events"]
    ingest_log = (tmp_path / "run" / "logs" / "ingest.log").read_text()
    for reason in ("non_finite", "duplicate_stamp", "stamp_backwards", "wrong_size", "unknown_encoding"):
        assert reason in ingest_log, reason
    with open_source(tmp_path / "run" / "recording.mcap", require_calibration=False,
                     ground_truth_topic="/genie4d/odometry") as src:
        odometry = src.ground_truth()
        imu = [s for s in src if isinstance(s, ImuSample)]
    assert all(np.isfinite(p.p_parent_m).all() and np.isfinite(p.quat_xyzw).all() for p in odometry)
    assert all(np.isfinite(s.accel_mps2).all() and np.isfinite(s.gyro_radps).all() for s in imu)
    t0 = imu[0].t_ns
    before = [p for p in odometry if p.t_ns < t0 + 5_000_000_000]
    after = [p for p in odometry if p.t_ns > t0 + 7_500_000_000]
    assert before and after, "tracking before the camera dropout, and again after it"
    with open_source(BAG) as src:
        gt = src.ground_truth()
    assert ate(before, gt, "se3").rmse_m < 0.1, "the IMU gap, NaNs and bad stamps did not make it diverge"
    slam_log = (tmp_path / "run" / "logs" / "vigs_slam.log").read_text()
    assert "bridged by the IMU" in slam_log, "the 2 s dropout is carried by the IMU (no new segment), and said so"
    assert ate(before + after, gt, "se3").rmse_m < 0.2, "after the dropout the odometry is on the same trajectory"


def test_corrupted_chunk_stops_the_replay_cleanly(ros_env, tmp_path) -> None:
    faulty_copy(tmp_path / "faulty.mcap", chunk_size=64 << 10)
    data = bytearray((tmp_path / "faulty.mcap").read_bytes())
    mid = len(data) // 2
    data[mid: mid + 256] = bytes(256)
    (tmp_path / "corrupt.mcap").write_bytes(bytes(data))
    summary = run(tmp_path / "corrupt.mcap", tmp_path / "run", ros_env)
    assert not any("crashed" in e for e in summary["launcher_events"]), summary["launcher_events"]
    log = (tmp_path / "run" / "logs" / "ingest.log").read_text()
    assert "replay stopped" in log and "corrupt or truncated" in log
    assert summary["topics"]["/imu/data_raw"]["messages"] > 100, "what preceded the damage was replayed"
