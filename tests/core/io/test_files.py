"""Ground-truth files, calibration files and timestamps."""
from __future__ import annotations

import numpy as np
import pytest

from genie4d_core.io.calibration import (
    euroc_cam0,
    read_euroc_sensor_yaml,
    tum_camera,
    write_euroc_sensor_yaml,
)
from genie4d_core.io.errors import CalibrationError
from genie4d_core.io.groundtruth import (
    ns_to_seconds_str,
    read_euroc_state_csv,
    read_tum_trajectory,
    seconds_str_to_ns,
    write_euroc_state_csv,
    write_tum_trajectory,
)
from genie4d_core.types import GroundTruthState, ImuNoise, PoseSample

# The first lines of a real EuRoC file (MH_01_easy/mav0/cam0/sensor.yaml), OpenCV's %YAML header included
EUROC_CAM0_YAML = """%YAML:1.0
# General sensor definitions.
sensor_type: camera
comment: VI-Sensor cam0 (MT9M034)

# Sensor extrinsics wrt. the body-frame.
T_BS:
  cols: 4
  rows: 4
  data: [0.0148655429818, -0.999880929698, 0.00414029679422, -0.0216401454975,
         0.999557249008, 0.0149672133247, 0.025715529948, -0.064676986768,
        -0.0257744366974, 0.00375618835797, 0.999660727178, 0.00981073058949,
         0.0, 0.0, 0.0, 1.0]

# Camera specific definitions.
rate_hz: 20
resolution: [752, 480]
camera_model: pinhole
intrinsics: [458.654, 457.296, 367.215, 248.375] #fu, fv, cu, cv
distortion_model: radial-tangential
distortion_coefficients: [-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05]
"""


def test_reads_a_real_euroc_camera_yaml(tmp_path) -> None:
    (tmp_path / "sensor.yaml").write_text(EUROC_CAM0_YAML)
    cam = read_euroc_sensor_yaml(tmp_path / "sensor.yaml", "cam0")
    ref = euroc_cam0()
    assert (cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy) == (752, 480, 458.654, 457.296, 367.215, 248.375)
    assert cam.distortion == ref.distortion and np.array_equal(cam.T_body_cam, ref.T_body_cam)


def test_sensor_yaml_round_trip(tmp_path) -> None:
    write_euroc_sensor_yaml(tmp_path / "cam.yaml", euroc_cam0(), rate_hz=20)
    assert read_euroc_sensor_yaml(tmp_path / "cam.yaml", "cam0").fx == 458.654
    noise = ImuNoise(1e-4, 2e-5, 3e-3, 4e-3, 400.0)
    write_euroc_sensor_yaml(tmp_path / "imu.yaml", noise)
    assert read_euroc_sensor_yaml(tmp_path / "imu.yaml", "imu0") == noise


def test_bad_calibration_files(tmp_path) -> None:
    (tmp_path / "a.yaml").write_text("sensor_type: camera\n")
    with pytest.raises(CalibrationError, match="lacks intrinsics"):
        read_euroc_sensor_yaml(tmp_path / "a.yaml", "cam0")
    (tmp_path / "b.yaml").write_text("[1, 2")
    with pytest.raises(CalibrationError, match="cannot read calibration"):
        read_euroc_sensor_yaml(tmp_path / "b.yaml", "cam0")
    with pytest.raises(CalibrationError, match="unknown TUM camera"):
        tum_camera("fr9")


def test_tum_cameras() -> None:
    assert tum_camera("fr3").distortion_model == "none"
    fr1 = tum_camera("fr1")
    assert fr1.fx == 517.306408 and fr1.distortion[4] == 1.163314


@pytest.mark.parametrize("text,ns", [("1305031102.175304", 1305031102175304000), ("0.5", 500_000_000),
                                     ("1305031102.175304123", 1305031102175304123), ("12", 12_000_000_000)])
def test_seconds_are_parsed_exactly(text, ns) -> None:
    assert seconds_str_to_ns(text) == ns
    assert seconds_str_to_ns(ns_to_seconds_str(ns)) == ns


def test_seconds_parse_rejects_garbage() -> None:
    with pytest.raises(ValueError):
        seconds_str_to_ns("12.x")


def test_state_csv_and_tum_round_trip(tmp_path) -> None:
    rng = np.random.default_rng(0)
    states = []
    for i in range(10):
        q = rng.normal(size=4)
        states.append(GroundTruthState(1403636579763555584 + i * 5_000_000, rng.normal(size=3), q / np.linalg.norm(q),
                                       rng.normal(size=3), rng.normal(size=3), rng.normal(size=3)))
    write_euroc_state_csv(tmp_path / "data.csv", states)
    header = (tmp_path / "data.csv").read_text().splitlines()[0]
    assert header.startswith("#timestamp, p_RS_R_x [m]") and "q_RS_w []" in header
    back = read_euroc_state_csv(tmp_path / "data.csv")
    for a, b in zip(states, back, strict=True):
        assert a.t_ns == b.t_ns
        assert np.allclose(a.quat_world_body_wxyz, b.quat_world_body_wxyz, rtol=1e-8)
        assert np.allclose(a.gyro_bias_radps, b.gyro_bias_radps, rtol=1e-8)
    poses = [PoseSample(s.t_ns, s.p_world_m, s.quat_world_body_wxyz[[1, 2, 3, 0]]) for s in states]
    write_tum_trajectory(tmp_path / "traj.txt", poses)
    back_poses = read_tum_trajectory(tmp_path / "traj.txt")
    assert [p.t_ns for p in back_poses] == [p.t_ns for p in poses]
    assert np.allclose(back_poses[4].quat_xyzw, poses[4].quat_xyzw, rtol=1e-8)


def test_repeated_stamps_in_real_files(tmp_path) -> None:
    from genie4d_core.io.errors import SourceError

    (tmp_path / "gt.txt").write_text("# tum\n1.0 0 0 0 0 0 0 1\n1.0 9 9 9 0 0 0 1\n2.0 1 0 0 0 0 0 1\n")
    poses = read_tum_trajectory(tmp_path / "gt.txt")
    assert [p.t_ns for p in poses] == [1_000_000_000, 2_000_000_000] and poses[0].p_parent_m[0] == 0.0
    with pytest.raises(SourceError, match="line 3: timestamps repeated"):
        read_tum_trajectory(tmp_path / "gt.txt", on_duplicate="error")


def test_reads_evo_published_files_with_repeats() -> None:
    """The real TUM fr2_desk ground truth repeats one stamp; it must still load (first row kept)."""
    import os
    from pathlib import Path

    data = Path(os.environ.get("GENIE4D_EVO_TESTDATA", Path(__file__).resolve().parents[3] / "build" / "evo_testdata"))
    if not (data / "fr2_desk_groundtruth.txt").is_file():
        if os.environ.get("CI"):
            pytest.fail(f"evo test data missing in {data} (make setup fetches it)")
        pytest.skip(f"evo test data missing in {data}: run tools/fetch_evo_testdata.sh")
    poses = read_tum_trajectory(data / "fr2_desk_groundtruth.txt")
    stamps = [p.t_ns for p in poses]
    assert len(poses) > 20000 and stamps == sorted(set(stamps))
    states = read_euroc_state_csv(data / "V102_groundtruth.csv")
    assert len(states) > 1000


def test_reads_a_real_ros1_bag_from_evo() -> None:
    """evo's test data include a real ROS 1 bag (PoseStamped ground truth and two SLAM estimates)."""
    import os
    from pathlib import Path

    from rosbags.highlevel import AnyReader

    from genie4d_core.io import open_source

    data = Path(os.environ.get("GENIE4D_EVO_TESTDATA", Path(__file__).resolve().parents[3] / "build" / "evo_testdata"))
    bag = data / "ROS_example.bag"
    if not bag.is_file():
        if os.environ.get("CI"):
            pytest.fail(f"{bag} missing (make setup fetches it)")
        pytest.skip(f"{bag} missing: run tools/fetch_evo_testdata.sh")
    with open_source(bag, require_calibration=False, ground_truth_topic="ORB-SLAM") as src:
        ours = src.ground_truth()
    with AnyReader([bag]) as reader:
        conn = next(c for c in reader.connections if c.topic == "ORB-SLAM")
        ref = [reader.deserialize(raw, conn.msgtype) for _, _, raw in reader.messages([conn])]
    assert len(ours) == len(ref) == 8362
    last = ref[-1].pose
    assert np.allclose(ours[-1].p_parent_m, [last.position.x, last.position.y, last.position.z])
    assert np.allclose(ours[-1].quat_xyzw, [last.orientation.x, last.orientation.y, last.orientation.z,
                                            last.orientation.w])
