"""Semantic4DRunner on a synthetic sequence: input preparation (resize, crop, intrinsics), metric scale from depth
and from the VIO baseline, points in the odom frame near the ground truth, stable track ids, re-anchoring, the clip
window, bounded point counts, and clear errors for unusable keyframes."""
from __future__ import annotations

import numpy as np
import pytest

from genie4d_core.errors import ConfigError
from genie4d_core.semantic4d.infer import (
    DYNAMIC_LABELS,
    POINTS4D_DTYPE,
    KeyframeError,
    KeyframeInput,
    RunnerConfig,
    Semantic4DRunner,
    pack_rgb,
    prepare_image,
    unpack_rgb,
)
from genie4d_core.synth import generate


@pytest.fixture(scope="module")
def seq():
    return generate("tum-dynamic", 1000, 2.0, resolution_scale=0.25, distort=False)


@pytest.fixture(scope="module")
def runner_depth():
    return Semantic4DRunner(RunnerConfig(reanchor_every=3, clip_window=2, max_points=1000, refiner="none"))


def kf_input(seq, k: int, depth: bool, grey: bool = False) -> KeyframeInput:
    f = seq.render_frame(k)
    img = f.image.mean(2).astype(np.uint8) if grey else f.image
    return KeyframeInput(int(f.t_ns), k, img, seq.camera.K, f.T_world_cam, f.depth_m if depth else None)


def test_prepare_image_scales_intrinsics_consistently() -> None:
    K = np.array([[458.0, 0, 367.2], [0, 457.3, 248.4], [0, 0, 1]])
    img = np.zeros((480, 752), np.uint8)
    p = prepare_image(img, K, np.ones((480, 752)), 120, 224, 8)
    assert p.rgb.shape == (120, 184, 3) and p.image.shape == (1, 3, 120, 184) and p.depth_m.shape == (120, 184)
    X = np.array([0.3, -0.2, 2.0])  # one 3D point: its pixel moves with the image's scale and crop
    u0 = K @ X / X[2]
    u1 = p.K @ X / X[2]
    s = 120 / 480
    assert u1[0] == pytest.approx((u0[0] + 0.5) * s - 0.5 - 2) and u1[1] == pytest.approx((u0[1] + 0.5) * s - 0.5)
    wide = prepare_image(np.zeros((100, 1000, 3), np.uint8), K, None, 64, 96, 8)
    assert wide.rgb.shape == (64, 96, 3)


@pytest.mark.parametrize("image,K,depth,match", [
    (np.zeros((48, 64), np.float32), np.eye(3), None, "uint8"),
    (np.zeros((48, 64), np.uint8), np.zeros((3, 3)), None, "intrinsics"),
    (np.zeros((48, 64), np.uint8), np.eye(3), np.ones((10, 10)), "does not match"),
    (np.zeros((4, 4), np.uint8), np.eye(3), None, "too small")])
def test_prepare_image_refuses_bad_input(image, K, depth, match) -> None:
    with pytest.raises(KeyframeError, match=match):
        prepare_image(image, K, depth, 120, 224, 8)


def test_rgb_packing_round_trips() -> None:
    rgb = np.array([[255, 0, 10], [1, 2, 3], [0, 0, 0]], np.uint8)
    packed = pack_rgb(rgb)
    assert packed.dtype == np.float32 and np.isfinite(packed).all()
    assert (unpack_rgb(packed) == rgb).all() and packed.view(np.uint32)[0] == 0xFF000A


def test_config_is_validated() -> None:
    with pytest.raises(ConfigError, match="reanchor_every"):
        RunnerConfig(reanchor_every=0).validate()
    with pytest.raises(ConfigError, match="does not exist"):
        Semantic4DRunner(RunnerConfig(checkpoint="/nonexistent.pt"))


def test_runner_with_depth(seq, runner_depth) -> None:
    r = runner_depth
    outs = [r.process(kf_input(seq, 4 * k, depth=True)) for k in range(5)]
    first = outs[0]
    tr0 = first.track_id != 0  # tracked reference pixels; track_id 0 = the keyframe's own surface
    assert first.scale_source == "depth" and 1.0 < first.scale < 50.0
    # max_points / (clip_window + surface) per slice; the surface adds every pixel labelled a dynamic class
    dyn0 = np.isin(first.label, DYNAMIC_LABELS) & ~tr0
    assert 0 < tr0.sum() <= 333 and 0 < (~tr0 & ~dyn0).sum() <= 333 and dyn0.sum() > 0
    assert (first.t_s == 0).all()
    # the reference's own points, in odom (= the synthetic world), near the ground-truth surface points
    f0 = seq.render_frame(0)
    p = prepare_image(f0.image, seq.camera.K, f0.depth_m, 120, 224, 8)
    h, w = p.depth_m.shape
    v, u = np.mgrid[0:h, 0:w]
    rays = np.stack([(u - p.K[0, 2]) / p.K[0, 0], (v - p.K[1, 2]) / p.K[1, 1], np.ones_like(u, float)], -1)
    gt_cam = (rays * p.depth_m[..., None]).reshape(-1, 3)
    gt = gt_cam @ f0.T_world_cam[:3, :3].T + f0.T_world_cam[:3, 3]
    near = np.linalg.norm(first.xyz_odom_m[tr0][:, None, :] - gt[None, ::7], axis=2).min(1)
    assert np.median(near) < 0.5, np.median(near)  # measured 0.16 m
    # the surface of a keyframe with depth is that depth back-projected: on the ground-truth surface
    near_s = np.linalg.norm(first.xyz_odom_m[~tr0][:, None, :] - gt[None], axis=2).min(1)
    assert np.median(near_s) < 1e-3, np.median(near_s)
    second = outs[1]
    tr1 = second.track_id != 0
    assert tr1.sum() == 2 * tr0.sum() and set(np.unique(second.t_s)) == {0.0, np.float32(-4 / 30)}
    assert set(second.track_id[tr1]) == set(first.track_id[tr0])  # the same reference pixels, tracked
    assert (second.t_s[~tr1] == 0).all() and (~tr1).sum() > 0  # the surface is the newest keyframe's
    assert second.reference_id == 0 and outs[3].reference_id == 12  # re-anchored after 3 keyframes
    assert not set(outs[3].track_id[(outs[3].t_s == 0) & (outs[3].track_id != 0)]) & set(first.track_id[tr0])
    s = outs[4].to_structured()
    assert s.dtype == POINTS4D_DTYPE and s.dtype.itemsize == 32 and len(s) == len(outs[4])
    for f in ("x", "y", "z", "t", "confidence"):
        assert np.isfinite(s[f]).all()
    assert (s["label"] < 9).all() and ((s["confidence"] >= 0) & (s["confidence"] <= 1)).all()
    assert len(set(s["label"])) >= 2  # a street scene has more than one class


def test_runner_scale_from_vio_baseline_on_grey_frames(seq) -> None:
    r = Semantic4DRunner(RunnerConfig(reanchor_every=20, clip_window=1, max_points=300, refiner="none"))
    outs = [r.process(kf_input(seq, 5 * k, depth=False, grey=True)) for k in range(5)]
    assert outs[0].scale_source == "prior"
    assert outs[-1].scale_source == "vio_baseline" and r.counts["scale_estimates"] >= 1, r.counts
    assert 0.5 < outs[-1].scale < 100.0
    budget = [len(o) - (np.isin(o.label, DYNAMIC_LABELS) & (o.track_id == 0)).sum() for o in outs]
    assert all(b <= 300 for b in budget) and r.counts["keyframes"] == 5  # max_points + the dynamic pixels


def test_runner_refuses_a_bad_pose_and_keeps_its_state(seq, runner_depth) -> None:
    good = kf_input(seq, 0, depth=False)
    bad = KeyframeInput(good.t_ns, 99, good.image, good.K, np.full((4, 4), np.nan))
    n = runner_depth.counts["keyframes"]
    with pytest.raises(KeyframeError, match="T_odom_camera"):
        runner_depth.process(bad)
    assert runner_depth.counts["keyframes"] == n


def test_refiner_auto_reports_its_status() -> None:
    r = Semantic4DRunner(RunnerConfig(refiner="auto", labels_checkpoint="none"))
    assert "refiner" in r.refiner_status


def test_runner_runs_a_model_with_a_pixel_head(seq, tmp_path) -> None:
    import torch

    from genie4d_core.semantic4d.evaluate import shipped_checkpoints
    from genie4d_core.semantic4d.model import PairwiseModel

    blob = torch.load(shipped_checkpoints()["adapter_semloss"], map_location="cpu", weights_only=False)
    blob["config"]["model"]["pixel_head_channels"] = 4
    from genie4d_core.semantic4d.train import config_from_dict

    model = PairwiseModel(config_from_dict(blob["config"]).model)
    model.load_state_dict({k: v.float() for k, v in blob["model"].items()}, strict=False)
    torch.manual_seed(0)
    with torch.no_grad():  # make the zero-initialised residual active, so the images matter
        for head in (model.head_track, model.head_recon):
            head.pixel.out.weight.normal_(std=0.05)
    blob["model"] = model.state_dict()
    path = tmp_path / "pixel.pt"
    torch.save(blob, path)
    outs = {}
    for name, ckpt in (("plain", None), ("pixel", str(path))):
        r = Semantic4DRunner(RunnerConfig(checkpoint=ckpt, refiner="none", labels_checkpoint="none", max_points=400))
        outs[name] = [r.process(kf_input(seq, 4 * k, depth=True)) for k in range(2)]
    for o in outs["pixel"]:
        assert len(o) > 0 and np.isfinite(o.xyz_odom_m).all()
    assert not np.allclose(outs["pixel"][1].xyz_odom_m, outs["plain"][1].xyz_odom_m)
