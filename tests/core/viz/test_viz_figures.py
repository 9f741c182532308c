"""`genie4d viz` on the bundled samples: every figure exists, has the size its layout implies, and is not blank."""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from genie4d_core.cli import viz as viz_cmd
from genie4d_core.errors import ConfigError
from genie4d_core.viz import dense_flow, flow_to_rgb, make_figures, parse_inset
from genie4d_core.viz.draw import CAPTION_PX, GAP_PX
from genie4d_core.viz.figures import VizConfig

BAGS = Path(__file__).resolve().parents[3] / "bags"
PNGS = ("keyframes", "flow", "motion_magnitude", "tracks_early", "tracks_late", "overview")


def run_cli(*argv: str) -> int:
    parser = argparse.ArgumentParser()
    viz_cmd.register(parser)
    args = parser.parse_args(list(argv))
    return args.func(args)


def rgb(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    assert img is not None, path
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def assert_not_blank(img: np.ndarray, name: str) -> None:
    assert img.std() > 15, f"{name}: nearly uniform (std {img.std():.1f})"
    assert 10 < img.mean() < 245, f"{name}: mean {img.mean():.1f}"


def saturated_fraction(img: np.ndarray) -> float:
    hsv = cv2.cvtColor(img, cv2.COLOR_RGB2HSV)
    return float(np.mean((hsv[..., 1] > 120) & (hsv[..., 2] > 60)))


def check_figures(out: Path, w: int, h: int, n_key: int) -> dict:
    info = json.loads((out / "figures.json").read_text())
    imgs = {n: rgb(out / f"{n}.png") for n in PNGS}
    for name, img in imgs.items():
        assert_not_blank(img, name)
    ph = h + CAPTION_PX
    assert imgs["keyframes"].shape == (ph, n_key * w + (n_key - 1) * GAP_PX, 3)
    assert imgs["flow"].shape[0] == ph and imgs["flow"].shape[1] > n_key * w + n_key * GAP_PX
    assert imgs["motion_magnitude"].shape[0] == ph
    assert imgs["tracks_early"].shape == imgs["tracks_late"].shape == (ph, w + GAP_PX + 70, 3)
    widest = max(imgs[n].shape[1] for n in ("keyframes", "flow", "motion_magnitude"))
    assert imgs["overview"].shape == (4 * ph + 3 * GAP_PX, widest, 3)
    # flow and trajectories are colour-coded: a real share of strongly coloured pixels (the source is grey for mono).
    assert saturated_fraction(imgs["flow"][:, : n_key * w]) > 0.15
    assert saturated_fraction(imgs["motion_magnitude"][:, : n_key * w]) > 0.2
    for name in ("tracks_early", "tracks_late"):
        assert saturated_fraction(imgs[name][CAPTION_PX:, :w]) > 0.005, name
    # the later window has motion: its trajectories draw lines, not only dots
    assert info["windows"]["later"]["tracks"] > 50 and info["windows"]["later"]["mean_track_length_frames"] > 5
    assert info["keyframe_times_s"] == sorted(info["keyframe_times_s"]) and len(info["keyframe_times_s"]) == n_key
    for name, size in info["png_sizes"].items():
        assert list(imgs[name].shape[1::-1]) == size
    return info


def test_viz_on_the_mono_euroc_sample_with_an_inset_and_a_gif(tmp_path) -> None:
    out = tmp_path / "euroc"
    assert run_cli(str(BAGS / "euroc_synth_10s.mcap"), "--out", str(out), "--inset", "150,80,60,50",
                   "--max-frames", "80", "--window", "12", "--video", "gif") == 0
    info = check_figures(out, 376, 240, 6)
    assert info["encoding"] == "mono8" and info["inset"] == [150, 80, 60, 50]
    from PIL import Image

    with Image.open(out / "tracks.gif") as gif:
        assert gif.n_frames == info["video"]["video_frames"] == 80
        assert gif.size == (info["video"]["width"], info["video"]["height"])
        gif.seek(gif.n_frames - 1)
        assert_not_blank(np.asarray(gif.convert("RGB")), "last gif frame")
    # the inset's outline (yellow) is drawn on the key-frames
    key = rgb(out / "keyframes.png")
    yellow = (key[..., 0] > 200) & (key[..., 1] > 180) & (key[..., 2] < 60)
    assert yellow.sum() > 6 * 2 * (60 + 50)


def test_viz_on_the_rgb_tum_sample_writes_an_mp4(tmp_path) -> None:
    res = make_figures(BAGS / "tum_dynamic_synth_2s.mcap", tmp_path, VizConfig(keyframes=4, window_frames=15))
    info = check_figures(tmp_path, 320, 240, 4)
    assert info["encoding"] == "rgb8"
    key = rgb(tmp_path / "keyframes.png").astype(int)
    assert np.abs(key[..., 0] - key[..., 2]).mean() > 3, "colour source drawn in colour"
    video = res.paths["video"]
    assert video.suffix == ".mp4", "OpenCV's mp4v writer works here"
    cap = cv2.VideoCapture(str(video))
    frames = 0
    last = None
    while True:
        ok, f = cap.read()
        if not ok:
            break
        frames, last = frames + 1, f
    cap.release()
    assert frames == info["video"]["video_frames"] == 61
    assert last is not None and last.shape[:2] == (info["video"]["height"], info["video"]["width"])
    assert_not_blank(last, "last mp4 frame")


def test_farneback_flow_recovers_a_shift_and_the_wheel_encodes_direction() -> None:
    rng = np.random.default_rng(0)
    tex = cv2.GaussianBlur((rng.random((120, 160)) * 255).astype(np.uint8), (0, 0), 2.0)
    a = np.repeat(tex[:, :, None], 3, axis=2)
    b = np.roll(a, 3, axis=1)  # content moves 3 px to the right
    flow = dense_flow(a, b)[20:-20, 20:-20]
    assert np.median(flow[..., 0]) == pytest.approx(3.0, abs=0.2) and abs(np.median(flow[..., 1])) < 0.2
    right = flow_to_rgb(np.dstack([np.full((4, 4), 3.0), np.zeros((4, 4))]).astype(np.float32), 3.0)
    left = flow_to_rgb(np.dstack([np.full((4, 4), -3.0), np.zeros((4, 4))]).astype(np.float32), 3.0)
    still = flow_to_rgb(np.zeros((4, 4, 2), np.float32), 3.0)
    assert still.max() == 0 and right.max() == 255 and not np.array_equal(right[0, 0], left[0, 0])


def test_bad_inset_and_unknown_camera_are_clear_errors(tmp_path) -> None:
    assert parse_inset(None) is None and parse_inset("1,2,30,40") == (1, 2, 30, 40)
    with pytest.raises(ConfigError, match="x,y,w,h"):
        parse_inset("1,2,3")
    with pytest.raises(ConfigError, match="fewer than 2"):
        make_figures(BAGS / "tum_dynamic_synth_2s.mcap", tmp_path, VizConfig(sensor="cam7"))
