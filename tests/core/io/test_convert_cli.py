"""`genie4d convert` end to end: a chain of conversions through every format keeps every sample."""
from __future__ import annotations

import subprocess
import sys

import numpy as np
from io_samples import make_samples

from genie4d_core.io import open_source, open_writer
from genie4d_core.io.calibration import euroc_cam0
from genie4d_core.types import ImageFrame, ImuNoise, ImuSample


def convert(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "genie4d_core.cli", "convert", *args, "--quiet"],
                          capture_output=True, text=True, timeout=300)


def test_convert_chain_through_every_format(tmp_path) -> None:
    cam = euroc_cam0()
    samples = make_samples(n_imu=40, depth=False, shape=(480, 752))
    with open_writer("asl", tmp_path / "asl", {"cam0": cam}, ImuNoise()) as w:
        for s in samples:
            w.write(s)
    chain = [("asl", "mcap", "a.mcap"), ("a.mcap", "ros1", "b.bag"), ("b.bag", "tum", "c_tum"),
             ("c_tum", "mcap", "d.mcap")]
    for src, fmt, dst in chain:
        proc = convert(str(tmp_path / src), str(tmp_path / dst), "--format", fmt)
        assert proc.returncode == 0, proc.stderr
        assert "wrote" in proc.stdout
    with open_source(tmp_path / "d.mcap") as src:
        got = list(src)
    imu_in = [s for s in samples if isinstance(s, ImuSample)]
    imu_out = [s for s in got if isinstance(s, ImuSample)]
    assert [s.t_ns for s in imu_out] == [s.t_ns for s in imu_in]
    assert all(np.array_equal(a.accel_mps2, b.accel_mps2) for a, b in zip(imu_in, imu_out, strict=True))
    img_in = [s for s in samples if isinstance(s, ImageFrame)]
    img_out = [s for s in got if isinstance(s, ImageFrame)]
    assert len(img_out) == len(img_in) and np.array_equal(img_in[-1].image, img_out[-1].image)
    assert src.cameras["cam0"].fx == cam.fx


def test_convert_bad_input_is_a_clear_error(tmp_path) -> None:
    (tmp_path / "junk.bag").write_bytes(b"#ROSBAG V2.0\n" + b"\x00" * 100)
    proc = convert(str(tmp_path / "junk.bag"), str(tmp_path / "o.mcap"), "--format", "mcap")
    assert proc.returncode == 2
    assert "genie4d convert: error: cannot open bag" in proc.stderr and "junk.bag" in proc.stderr
    assert not (tmp_path / "o.mcap").exists()


def test_info_reports_streams_rates_and_drops(tmp_path) -> None:
    import json

    cam = euroc_cam0()
    samples = make_samples(n_imu=40, depth=False, shape=(480, 752))
    with open_writer("mcap", tmp_path / "a.mcap", {"cam0": cam}, ImuNoise()) as w:
        for s in samples:
            w.write(s)
        w.write(ImuSample(samples[-1].t_ns + 10, np.array([np.nan, 0, 0]), np.zeros(3), "imu0"))
    proc = subprocess.run([sys.executable, "-m", "genie4d_core.cli", "info", str(tmp_path / "a.mcap"), "--json"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    info = json.loads(proc.stdout)
    assert info["streams"]["imu"]["messages"] == 40 and info["streams"]["imu"]["rate_hz"] == 200.0
    assert info["streams"]["image:cam0"]["format"] == "752x480 mono8"
    assert info["cameras"]["cam0"]["fx"] == cam.fx
    assert info["dropped"] == {"non_finite": 1}
