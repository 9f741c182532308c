"""Fuzzing our parsers with hypothesis, the default-suite share (a few hundred cases per target, a few seconds):
mutated images, point clouds, camera infos, IMU messages and bags, capture protocol messages and live capture
sessions give a clear genie4d error (or a counted drop) and nothing else: no crash, no hang, no other exception
type. The full run (10 000+ cases per group) is ``benchmarks/bench_fuzz.py``; the targets are in fuzz_targets.py."""
from __future__ import annotations

from pathlib import Path

import fuzz_targets as ft
import pytest

CASES = {"protocol_parser": 200, "live_capture_server": 100, "decode_image": 300, "ros_image_msg": 150,
         "ros_pointcloud2": 300, "ros_camera_info": 100, "ros_imu_msg": 100}
ROS_TARGETS = {"ros_image_msg", "ros_pointcloud2", "ros_camera_info", "ros_imu_msg"}


@pytest.mark.parametrize("name", sorted(CASES))
def test_fuzz_target_gives_clear_errors_only(name: str) -> None:
    if name in ROS_TARGETS:
        pytest.importorskip("sensor_msgs")
    r = ft.run_target(ft.target(name), CASES[name], hang_s=10.0)
    assert r.cases >= CASES[name] * 0.9, r
    assert r.crashes == 0 and r.hangs == 0, r.examples
    if name != "ros_imu_msg":  # any float is a valid Imu field (NaN is dropped, counted, by the VIO)
        assert r.clear_errors > 0, "the inputs reach the error paths"


def test_mutated_bags_give_clear_errors() -> None:
    t = ft.target("mutated_bags")
    t.strategy = ft.bag_input(names=("a.mcap", "b.bag"))  # the ASL folder: test_mangled_asl_folder_... below
    r = ft.run_target(t, 100, hang_s=10.0)
    assert r.cases >= 90 and r.crashes == 0 and r.hangs == 0, r.examples
    assert r.ok > 0 and r.clear_errors > 0


def _mangle_imu_csv(folder: Path) -> None:
    f = next(folder.rglob("imu0/data.csv"))
    f.write_bytes(f.read_bytes().replace(b"\n", b"\n\x9f", 1))


def _mangle_yaml_bytes(folder: Path) -> None:
    f = next(folder.rglob("cam0/sensor.yaml"))
    f.write_bytes(f.read_bytes() + b"\n# \xdc\n")


def _mangle_t_bs(folder: Path) -> None:
    f = next(folder.rglob("cam0/sensor.yaml"))
    text = f.read_text()
    start = text.index("  data:", text.index("T_BS"))
    end = text.index("rate_hz:", start)
    f.write_text(text[:start] + "  data: [1.0]\n" + text[end:])  # one number where 16 belong


@pytest.mark.parametrize("mangle,expect", [
    pytest.param(_mangle_imu_csv, "dropped", id="imu-csv-invalid-utf8"),  # one bad row: dropped, counted
    pytest.param(_mangle_yaml_bytes, "sensor.yaml", id="sensor-yaml-invalid-utf8"),  # calibration: refused
    pytest.param(_mangle_t_bs, "T_BS must hold 16 numbers", id="sensor-yaml-T_BS-one-number")])
def test_mangled_asl_folder_gives_a_clear_error(mangle, expect, tmp_path) -> None:
    """A damaged data row is dropped and counted (the rest is read); a damaged calibration is refused with an
    error naming the file and what is wrong."""
    import shutil

    from genie4d_core.errors import Genie4DError
    from genie4d_core.io import open_source
    from genie4d_core.types import ImuSample

    ctx = ft._bags_setup()
    try:
        folder = tmp_path / "c_asl"
        shutil.copytree(ctx["root"] / "c_asl", folder)
        with open_source(folder, require_calibration=False) as src:
            n_intact = sum(isinstance(s, ImuSample) for s in src)
    finally:
        ft._bags_teardown(ctx)
    mangle(folder)
    if expect == "dropped":
        with open_source(folder, require_calibration=False) as src:
            n = sum(isinstance(s, ImuSample) for s in src)
            assert dict(src.skips) == {"bad_row": 1} and n == n_intact - 1, (dict(src.skips), n, n_intact)
        return
    with pytest.raises(Genie4DError, match=expect) as err:
        with open_source(folder, require_calibration=False) as src:
            for _ in src:
                pass
    assert "sensor.yaml" in str(err.value)
