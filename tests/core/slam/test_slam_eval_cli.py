"""`genie4d eval vio` on a generated preset and on a recording; JSON with the figures, a PNG, clear errors."""
from __future__ import annotations

import json
import subprocess
import sys

import numpy as np

from genie4d_core.io import open_writer
from genie4d_core.io.calibration import euroc_cam0
from genie4d_core.types import ImageFrame, ImuNoise, ImuSample


def eval_vio(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "genie4d_core.cli", "eval", "vio", *args], capture_output=True,
                          text=True, timeout=600)


def test_eval_vio_on_a_preset(tmp_path) -> None:
    proc = eval_vio("--source", "euroc", "--seed", "1", "--duration", "6", "--out", str(tmp_path))
    assert proc.returncode == 0, proc.stderr
    result = json.loads((tmp_path / "vio.json").read_text())
    v = result["vio"]
    for key in ("ate_rmse_se3_m", "ate_rmse_sim3_m", "sim3_scale", "rpe_trans_m_per_m", "realtime_factor", "frames",
                "keyframes", "lost_segments"):
        assert key in v, key
    assert v["frames"] == 121 and v["lost_segments"] == 0
    assert v["ate_rmse_se3_m"] < 0.2, "loose bound: catches breakage, not the benchmark target"
    assert abs(v["sim3_scale"] - 1) < 0.1
    assert result["imu_only"]["ate_rmse_se3_m"] is not None and result["mono_vo"]["poses"] > 0
    assert (tmp_path / "vio_trajectory.png").stat().st_size > 10_000
    assert "VIO      ATE se3" in proc.stdout
    assert v["optimiser_failures"] == 0 and 0 <= v["first_metric_pose_s"] < 5.0
    assert v["first_pose_error_m"] < 0.2 and v["max_jump_m"] < 0.2 and v["segments"][0]["init"]
    # The scored trajectories, rescorable by any tool: the same ATE from the two files alone.
    from genie4d_core.eval.trajectory import ate
    from genie4d_core.io.groundtruth import read_tum_trajectory

    assert result["estimate_frame"] == "body"
    est = read_tum_trajectory(tmp_path / "vio_estimate_tum.txt")
    gt = read_tum_trajectory(tmp_path / "vio_groundtruth_tum.txt")
    assert len(est) == v["poses"]
    assert abs(ate(est, gt, "se3").rmse_m - v["ate_rmse_se3_m"]) < 1e-6


def test_eval_vio_with_loop_closure(tmp_path) -> None:
    """--loop-closure scores the optimised trajectory beside the odometry's; loops close on the preset's oscillating
    motion, none of them false; the estimate file is the optimised trajectory, the odometry beside it."""
    proc = eval_vio("--source", "euroc", "--seed", "2", "--duration", "25", "--no-baselines", "--loop-closure",
                    "--out", str(tmp_path))
    assert proc.returncode == 0, proc.stderr
    v = json.loads((tmp_path / "vio.json").read_text())["vio"]
    assert v["loop_closures"] >= 1 and v["false_loops"] == 0, v.get("loop_report")
    assert v["ate_rmse_se3_m"] < 0.1 and v["ate_rmse_se3_m_odometry"] < 0.1, "loose bounds: catch breakage"
    assert v["loop_ms_per_keyframe"] > 0 and "loops    " in proc.stdout
    from genie4d_core.eval.trajectory import ate
    from genie4d_core.io.groundtruth import read_tum_trajectory

    gt = read_tum_trajectory(tmp_path / "vio_groundtruth_tum.txt")
    assert abs(ate(read_tum_trajectory(tmp_path / "vio_estimate_tum.txt"), gt, "se3").rmse_m
               - v["ate_rmse_se3_m"]) < 1e-6
    assert abs(ate(read_tum_trajectory(tmp_path / "vio_odometry_tum.txt"), gt, "se3").rmse_m
               - v["ate_rmse_se3_m_odometry"]) < 1e-6


def test_eval_vio_blackout_and_a_saved_map(tmp_path) -> None:
    """--blackout drops the images for a while (the IMU bridges 2 s: no lost segment, one frame); --save-map writes
    the run's place map with its ground-truth alignment, and a second run of the same world with other sensor noise
    (--sensor-seed) --load-map localises in it and reports when and how well; bad values are refused."""
    proc = eval_vio("--source", "euroc", "--seed", "2", "--duration", "14", "--no-baselines", "--blackout", "6:2",
                    "--save-map", str(tmp_path / "map"), "--out", str(tmp_path / "a"))
    assert proc.returncode == 0, proc.stderr
    v = json.loads((tmp_path / "a" / "vio.json").read_text())["vio"]
    b = v["blackout"]
    assert b["images_dropped"] == 40 and v["counts"]["camera_gaps_bridged"] == 1 and v["lost_segments"] == 0
    assert b["frames"] == 1 and b["error_after_m"]["median"] < 0.2, b
    assert v["saved_map"]["keyframes"] > 10 and "blackout 2.0 s at 6.0 s" in proc.stdout
    info = json.loads((tmp_path / "map" / "places.json").read_text())
    assert info["keyframes"] == v["saved_map"]["keyframes"] and len(info["groundtruth_alignment"]["R_gt_map"]) == 3
    proc = eval_vio("--source", "euroc", "--seed", "2", "--sensor-seed", "7", "--duration", "10", "--no-baselines",
                    "--load-map", str(tmp_path / "map"), "--out", str(tmp_path / "b"))
    assert proc.returncode == 0, proc.stderr
    lo = json.loads((tmp_path / "b" / "vio.json").read_text())["vio"]["localisation"]
    assert lo["localised"] and lo["map_keyframes"] == info["keyframes"], lo
    assert lo["error_m"]["median"] < 0.2, "loose bound: catches breakage (benchmark: bench_relocalisation.py)"
    assert "localised after" in proc.stdout
    for bad, message in ((("--blackout", "x"), "START:LENGTH"), (("--load-map", str(tmp_path / "none")),
                                                                 "no such folder"),
                         (("--trajectory-start", "3"), "--trajectory-start needs --trajectory")):
        proc = eval_vio("--source", "euroc", "--duration", "2", "--no-baselines", *bad, "--out", str(tmp_path / "c"))
        assert proc.returncode != 0 and message in proc.stderr, (bad, proc.stderr[-500:])


def test_eval_vio_on_a_recording_and_without_ground_truth(tmp_path) -> None:
    bag = tmp_path / "s.mcap"
    proc = subprocess.run([sys.executable, "-m", "genie4d_core.cli", "synth", "--preset", "euroc", "--duration", "4",
                           "--format", "mcap", "--out", str(bag), "--sensors", "imu,cam0", "--no-gt-frames",
                           "--resolution-scale", "0.5", "--quiet"], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    proc = eval_vio("--source", str(bag), "--out", str(tmp_path / "ev"), "--no-baselines")
    assert proc.returncode == 0, proc.stderr
    v = json.loads((tmp_path / "ev" / "vio.json").read_text())["vio"]
    assert v["frames"] == 81 and v["ate_rmse_se3_m"] is not None and v["ate_rmse_se3_m"] < 0.2
    nogt = tmp_path / "nogt.mcap"
    with open_writer("mcap", nogt, {"cam0": euroc_cam0()}, ImuNoise()) as w:
        for i in range(10):
            w.write(ImuSample(1000 + i * 5_000_000, np.zeros(3), np.array([9.81, 0, 0])))
            w.write(ImageFrame(1000 + i * 5_000_000, np.zeros((480, 752), np.uint8), "mono8", "cam0", "cam0"))
    proc = eval_vio("--source", str(nogt), "--out", str(tmp_path / "ev2"))
    assert proc.returncode == 2 and "no ground truth" in proc.stderr
