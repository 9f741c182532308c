"""`genie4d map` on a short synthetic EuRoC run: writes the PLY, the renders and map.json with the documented keys."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from genie4d_core.cli.map import DEFAULT_FLOW_DOWNSCALE, PROFILES, SEED_VISIBILITY, apply_profile, register
from genie4d_core.slam.gaussians import read_ply

BAG = Path(__file__).resolve().parents[3] / "bags" / "euroc_synth_10s.mcap"
SHORT_NO_ITERS = ["--source", "euroc", "--duration", "5", "--max-keyframes", "10", "--downscale", "8",
                  "--holdout-every", "4"]
SHORT = [*SHORT_NO_ITERS, "--iters", "1"]


@pytest.mark.parametrize("depth", ["dense_ba", "sensor"])
def test_map_cli_writes_map_and_figures(tmp_path, depth):
    # the sensor run is also scored at twice the mapping resolution (--eval-downscale) and refined at the end
    # (with the default --exposure: held-out frames rendered at the exposure interpolated between keyframes)
    # the dense-BA run maps every second VIO keyframe (--keyframe-stride 2)
    extra = ["--eval-downscale", "4", "--refine", "30"] if depth == "sensor" else \
        ["--no-exposure", "--refine", "0", "--keyframe-stride", "2", "--no-transient"]
    proc = subprocess.run([sys.executable, "-m", "genie4d_core.cli", "map", *SHORT, *extra, "--depth", depth, "--out",
                           str(tmp_path)], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    res = json.loads((tmp_path / "map.json").read_text())
    assert (tmp_path / "map.ply").stat().st_size > 0 and list((tmp_path / "renders").glob("*.png"))
    assert res["num_gaussians"] > 0 and res["keyframes_mapped"] > 0 and res["depth_source"] == depth
    # regression bounds a few dB under what this short run measures (ground-truth depth with a 30-step refinement:
    # 22.7 dB; dense-BA depth on 5 keyframes, on-line only: 12.0 dB, a map that barely starts)
    assert res["psnr_db"] > (19.0 if depth == "sensor" else 10.0), res["psnr_db"]
    assert res["psnr_exposure_aligned_db"] >= res["psnr_db"] - 1e-6
    assert 0 < res["depth_abs_rel"] < 1 and 0 < res["depth_abs_rel_median"] < 1  # expected / median depth
    # the synthetic preset has instance labels: also scored on the pixels on no moving object
    assert res["psnr_static_db"] > (19.0 if depth == "sensor" else 10.0) and 0 < res["depth_abs_rel_static"] < 1 and \
        0 < res["depth_abs_rel_median_static"] < 1
    assert res["seconds_per_keyframe"] > 0 and res["keyframe_interval_s"] > 0
    assert 0 < res["vio_landmark_depth_abs_rel"] < 1 and res["vio_landmarks_per_keyframe"] > 0
    assert res["dense_ba"] == {"window": 6, "iterations": 3, "downscale": 8, "flow_downscale": DEFAULT_FLOW_DOWNSCALE}
    w, h = res["map_resolution"]
    assert res["eval_resolution"] == ([2 * w, 2 * h] if depth == "sensor" else [w, h])
    stride = 2 if depth == "dense_ba" else 1
    assert res["keyframe_stride"] == stride and res["map_keyframes"] == -(-res["keyframes"] // stride)
    assert 0 < res["keyframes_mapped"] <= res["map_keyframes"]
    if depth == "dense_ba":  # scored against the synthetic ground-truth depth
        assert 0 < res["dense_ba_depth_abs_rel"] < 1 and 0 < res["dense_ba_depth_coverage"] <= 1
        assert res["before_refine"] is None and res["refine_steps"] == 0
        assert res["psnr_neutral_exposure_db"] is None  # --no-exposure: one render per frame
        assert res["transient"] is False and res["num_transient_gaussians"] == 0
    else:
        assert res["dense_ba_depth_abs_rel"] is None and res["dense_ba_depth_coverage"] is None
        # one step per keyframe leaves the map under-fitted: 30 more steps over all keyframes must show on held-out
        assert res["refine_steps"] == 30 and res["refine_seconds"] > 0
        assert res["psnr_db"] > res["before_refine"]["psnr_db"] + 0.2, (res["before_refine"], res["psnr_db"])
        assert res["psnr_neutral_exposure_db"] > 5


DIS_MESSAGE = "--ba-dis-patch-stride, --ba-dis-grad-iters and --ba-covis-flow-downscale must be >= 1"


@pytest.mark.parametrize(("flags", "message"), [(["--ba-window", "1"], "--ba-window must be >= 2"),
                                               (["--refine-final-lr", "0"], "--refine-final-lr in (0, 1]"),
                                               (["--fill-depth-px", "-2"], "--fill-depth-px must be >= 0"),
                                               (["--ba-flow-downscale", "0"], "--ba-flow-downscale >= 1"),
                                               (["--keyframe-stride", "0"], "--keyframe-stride must be >= 1"),
                                               (["--ba-min-views", "0"], "--ba-min-views and --ba-frame-gap >= 1"),
                                               (["--ba-dis-refine-iters", "-1"], "--ba-dis-refine-iters must be >= 0"),
                                               (["--iters", "-1"], "--iters and"),
                                               (["--ba-frame-gap", "0"], "--ba-frame-gap >= 1"),
                                               (["--ba-edge-rel", "-0.1"], "--ba-edge-rel must be >= 0"),
                                               (["--ba-dis-patch-stride", "0"], DIS_MESSAGE),
                                               (["--ba-dis-grad-iters", "-3"], DIS_MESSAGE),
                                               (["--ba-covis-flow-downscale", "0"], DIS_MESSAGE)])
def test_map_cli_refuses_bad_settings(tmp_path, flags, message):
    proc = subprocess.run([sys.executable, "-m", "genie4d_core.cli", "map", "--source", "euroc", "--out", str(tmp_path),
                           *flags], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and message in proc.stderr, proc.stderr[-2000:]


def test_map_cli_on_a_recorded_bag(tmp_path):
    """A real recording (the bundled MCAP: mono8 images, CameraInfo with radtan distortion, IMU, no depth stream):
    the map is built from the dense BA alone and the depth scores are null, not invented."""
    proc = subprocess.run([sys.executable, "-m", "genie4d_core.cli", "map", "--source", str(BAG),
                           "--max-keyframes", "16", "--downscale", "8", "--refine", "30", "--holdout-every", "4",
                           "--out", str(tmp_path)],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    res = json.loads((tmp_path / "map.json").read_text())
    assert (tmp_path / "map.ply").stat().st_size > 0 and res["source"] == str(BAG)
    assert res["keyframes"] == 16 and 0 < res["keyframes_mapped"] <= 16 and res["num_gaussians"] > 0
    assert res["holdout_frames"] > 0 and res["psnr_db"] > res["before_refine"]["psnr_db"]
    for key in ("depth_abs_rel", "dense_ba_depth_abs_rel", "dense_ba_depth_coverage", "psnr_static_db",
                "vio_landmark_depth_abs_rel"):
        assert res[key] is None, key


def test_profiles_fill_only_the_options_left_unset():
    import argparse

    p = argparse.ArgumentParser()
    register(p)
    quality = apply_profile(p.parse_args(["--source", "euroc", "--out", "x"]))
    assert (quality.ba_flow_downscale, quality.ba_iters, quality.iters, quality.seed_visibility,
            quality.ba_dis_refine_iters, quality.ba_frame_gap, quality.ba_covisibility) == \
        (DEFAULT_FLOW_DOWNSCALE, 3, 1, "render", None, 2, True)
    from genie4d_core.slam.dense_ba import DenseBAConfig

    assert quality.ba_frame_gap == DenseBAConfig.frame_gap  # the library's default
    rt = apply_profile(p.parse_args(["--source", "euroc", "--out", "x", "--profile", "realtime", "--ba-iters", "4"]))
    assert (rt.ba_flow_downscale, rt.ba_iters, rt.iters, rt.seed_visibility, rt.ba_dis_refine_iters,
            rt.ba_dis_grad_iters, rt.ba_covis_flow_downscale) == (1, 4, 0, "points", 0, 12, 2)  # --ba-iters: kept
    assert set(PROFILES["quality"]) == set(PROFILES["realtime"])


def test_seed_visibility_and_dis_preset_choices_are_the_librarys():
    import cv2

    from genie4d_core.cli.map import DIS_PRESETS
    from genie4d_core.slam.gaussians import mapper

    assert SEED_VISIBILITY == mapper.SEED_VISIBILITY
    assert DIS_PRESETS == {"ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST, "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
                           "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM}


def test_map_cli_realtime_profile_records_its_settings(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "genie4d_core.cli", "map", *SHORT_NO_ITERS, "--profile", "realtime",
                           "--ba-dis-preset", "fast", "--no-ba-covisibility", "--refine", "20", "--out", str(tmp_path)],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    res = json.loads((tmp_path / "map.json").read_text())
    assert res["profile"] == "realtime" and res["num_gaussians"] > 0 and res["keyframes_mapped"] > 0
    # --transient (default): the PLY holds the static Gaussians only
    assert res["transient"] is True and 0 <= res["num_transient_gaussians"] < res["num_gaussians"]
    assert len(read_ply(tmp_path / "map.ply")) == res["num_gaussians"] - res["num_transient_gaussians"]
    assert res["settings"] == {"ba_flow_downscale": 1, "ba_iters": 1, "iters": 0, "seed_visibility": "points",
                               "ba_dis_refine_iters": 0, "ba_dis_grad_iters": 12, "ba_covis_flow_downscale": 2,
                               "ba_frame_gap": 2, "ba_covisibility": False, "ba_dis_preset": "fast",
                               "ba_dis_patch_stride": None, "ba_flow_guided": True, "ba_min_views": 2,
                               "ba_edge_rel": 0.0}
    assert res["dense_ba"]["flow_downscale"] == 1 and res["dense_ba"]["iterations"] == 1
    assert res["psnr_db"] > res["before_refine"]["psnr_db"]  # no on-line step: the refinement fits the map


def test_map_cli_measures_the_nodes_own_map(tmp_path):
    """--node-settings: the vigs_slam node's on-line map (its map.* defaults, one definition), scored the same way."""
    from genie4d_core.config import MapSettings

    proc = subprocess.run([sys.executable, "-m", "genie4d_core.cli", "map", "--source", "euroc", "--duration", "5",
                           "--max-keyframes", "12", "--holdout-every", "4", "--node-settings", "--out", str(tmp_path)],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    res = json.loads((tmp_path / "map.json").read_text())
    ms = MapSettings()
    assert res["node_settings"] and res["depth_source"] == ms.depth and res["refine_steps"] == 0
    assert res["keyframe_stride"] == ms.keyframe_stride and res["settings"]["downscale"] == ms.downscale
    assert res["keyframes_mapped"] > 0 and res["psnr_db"] is not None and "dense_ba" not in res
    w, h = res["map_resolution"]
    assert (w, h) == (round(752 / ms.downscale), round(480 / ms.downscale)), res["map_resolution"]
