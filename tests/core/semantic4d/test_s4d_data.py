"""Dense ground-truth pairs from the synthetic sequences."""
import numpy as np
import pytest

from genie4d_core.errors import ConfigError
from genie4d_core.semantic4d.data import DataConfig, PairSampler, SequenceFrames, clip_frames


@pytest.fixture(scope="module")
def frames():
    return SequenceFrames("tum-dynamic", 1, 2.0, resolution_scale=0.25)


def test_pair_shapes_and_self_pair(frames):
    p = frames.pair(5, 5)
    H, W = frames.H, frames.W
    assert (H, W) == (120, 160)
    for k in ("img_i", "img_j", "X_track", "X_recon"):
        assert p[k].shape == (3, H, W)
    assert p["valid_i"].shape == p["dynamic_i"].shape == (H, W) and p["K"].shape == (3, 3)
    v = p["valid_i"].numpy()
    np.testing.assert_allclose(p["X_track"].numpy()[:, v], p["X_recon"].numpy()[:, v], atol=1e-4)
    np.testing.assert_allclose(p["X_track"].numpy()[2][v], frames.frame(5)["depth"][v], atol=1e-4)
    np.testing.assert_allclose(p["T_j_i"].numpy(), np.eye(4), atol=1e-6)


def test_dense_track_ground_truth_matches_the_3d_point_tracks(frames):
    tracks = frames.seq.tracks()
    dyn_frac = [(frames.frame(k)["instances"] > 0).mean() for k in range(0, 30)]
    i = int(np.argmax(dyn_frac))
    j = i + 25
    p = frames.pair(i, j)
    T_i_w = np.linalg.inv(frames.frame(i)["T_world_cam"])
    sel = tracks.visible[i]
    uv = np.round(tracks.uv_px[i][sel]).astype(int)
    inside = (uv[:, 0] < frames.W) & (uv[:, 1] < frames.H)
    uv, dyn = uv[inside], (tracks.instance_id[sel] > 0)[inside]
    gt_j = tracks.p_world_m[j][sel][inside] @ T_i_w[:3, :3].T + T_i_w[:3, 3]
    gt_i = tracks.p_world_m[i][sel][inside] @ T_i_w[:3, :3].T + T_i_w[:3, 3]
    X = p["X_track"].numpy()[:, uv[:, 1], uv[:, 0]].T
    err = np.linalg.norm(X - gt_j, axis=1)
    assert dyn.sum() >= 10
    motion = np.linalg.norm(gt_j - gt_i, axis=1)[dyn]
    assert np.median(motion) > 0.2  # the moving points really move ...
    assert np.median(err[dyn]) < 0.1 * np.median(motion)  # ... and the dense ground truth follows them
    assert np.median(err[~dyn]) < 0.1  # (pixel rounding of the track positions only)


def test_sampler_is_deterministic_and_clips_fit():
    cfg = DataConfig(seeds=(0,), duration_s=1.0, resolution_scale=0.1, clip_len=4, strides=(1, 2))
    a, b = PairSampler(cfg, seed=3), PairSampler(cfg, seed=3)
    for _ in range(3):
        (qa, pa), (qb, pb) = a.sample(), b.sample()
        assert qa == qb and int(pa["i"]) == int(pb["i"]) and int(pa["j"]) == int(pb["j"])
    assert clip_frames(30, 2, 3, 4) == [2, 5, 8, 11]
    with pytest.raises(ConfigError):
        clip_frames(10, 5, 3, 4)
    with pytest.raises(ConfigError, match="duration_s"):
        PairSampler(DataConfig(seeds=(0,), duration_s=0.5, resolution_scale=0.1, clip_len=24))
