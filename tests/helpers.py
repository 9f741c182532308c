"""Helpers shared by the ROS, end-to-end and fault tests: small recordings, spinning beside a child process."""
from __future__ import annotations

from dataclasses import replace

import numpy as np

from genie4d_core.io import open_writer
from genie4d_core.io.calibration import euroc_cam0
from genie4d_core.types import ImageFrame, ImuNoise, ImuSample

T0 = 1_403_636_579_763_555_584


def write_bag(path, n_imu=120, bad_imu_at=None):
    cam = replace(euroc_cam0(), width=64, height=48, fx=45.0, fy=45.0, cx=32.0, cy=24.0)
    rng = np.random.default_rng(0)
    imu, images = [], []
    with open_writer("mcap", path, {"cam0": cam}, ImuNoise()) as w:
        for i in range(n_imu):
            t = T0 + i * 5_000_000
            gyro = np.array([np.nan, 0, 0]) if i == bad_imu_at else rng.normal(size=3)
            s = ImuSample(t, gyro, rng.normal(size=3), "imu0")
            w.write(s)
            if i != bad_imu_at:
                imu.append(s)
            if i % 10 == 0:
                f = ImageFrame(t, rng.integers(0, 256, (48, 64), dtype=np.uint8), "mono8", "cam0", "cam0")
                w.write(f)
                w.write(ImageFrame(t, rng.uniform(1, 5, (48, 64)).astype(np.float32), "32FC1", "depth", "cam0"))
                images.append(f)
    return cam, imu, images


def spin_while_running(executor, proc, timeout_s: float, linger_s: float = 1.0) -> None:
    """Spin ``executor`` until the child process ``proc`` exits (or ``timeout_s``), then ``linger_s`` more so that
    the last messages it sent are taken."""
    import time

    deadline = time.monotonic() + timeout_s
    while proc.poll() is None and time.monotonic() < deadline:
        executor.spin_once(timeout_sec=0.05)
    end = time.monotonic() + linger_s
    while time.monotonic() < end:
        executor.spin_once(timeout_sec=0.05)
