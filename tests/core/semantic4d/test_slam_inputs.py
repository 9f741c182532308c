"""The SLAM geometry of a sequence (VIO poses, dense-BA depth) and the ``classical_slam`` baseline lifted with it."""
from __future__ import annotations

import numpy as np
import pytest

from genie4d_core.errors import ConfigError
from genie4d_core.geometry import T_inverse, make_T
from genie4d_core.semantic4d.baselines import klt_pixel_tracks, klt_tracks, klt_tracks_slam
from genie4d_core.semantic4d.data import SequenceFrames, clip_frames
from genie4d_core.semantic4d.evaluate import ground_truth_clip
from genie4d_core.semantic4d.metrics import apd_metrics, query_pixels, sample_at
from genie4d_core.semantic4d.slam_inputs import SlamGeometry, slam_geometry

K_BA = np.array([[40.0, 0, 19.5], [0, 40.0, 14.5], [0, 0, 1]])  # a 40 x 30 BA grid


def _geometry(t_ns, segment, T, depth, landmarks=None, frames=None) -> SlamGeometry:
    n = len(t_ns)
    lk, lw = landmarks if landmarks is not None else (np.zeros(0, np.int64), np.zeros((0, 3)))
    ft, fT, fs = frames if frames is not None else (np.zeros(0, np.int64), np.zeros((0, 4, 4)), np.zeros(0, np.int64))
    return SlamGeometry(np.asarray(t_ns, np.int64), np.asarray(segment, np.int64), np.asarray(T, float),
                        np.asarray(depth, np.float32), np.ones((n, 30, 40), np.float32), K_BA, lk, lw, ft, fT, fs,
                        first_pose_s=0.0)


def test_pose_at_interpolates_within_a_segment_only() -> None:
    T0, T1 = np.eye(4), make_T(np.eye(3), np.array([1.0, 0.0, 0.0]))
    late = make_T(np.eye(3), np.array([5.0, 0.0, 0.0]))
    geo = _geometry([0, 100, 200], [0, 0, 1], [T0, T1, T0], np.zeros((3, 30, 40)),
                    frames=(np.array([150], np.int64), late[None], np.array([0], np.int64)))
    np.testing.assert_allclose(geo.pose_at(25)[0][:3, 3], [0.25, 0, 0])
    assert geo.pose_at(100)[1] == 0 and geo.pose_at(200)[1] == 1
    assert geo.pose_at(-1) is None and geo.pose_at(250) is None
    # across the segment change no interpolation: the VIO's published pose of that frame, where there is one
    np.testing.assert_allclose(geo.pose_at(150)[0], late)
    assert geo.pose_at(160) is None
    with pytest.raises(ConfigError):
        _geometry([0, 0], [0, 0], [T0, T1], np.zeros((2, 30, 40)))


def test_depth_into_moves_the_keyframe_depth_and_fills_holes() -> None:
    depth = np.full((1, 30, 40), 5.0)
    depth[0, :, :20] = 0.0  # the left half has no dense depth
    back = make_T(np.eye(3), np.array([0.0, 0.0, -1.0]))  # the frame is 1 m behind the keyframe
    # one landmark in the left half, 5 m in front of the keyframe
    lm = (np.array([0], np.int64), np.array([[-2.0, 0.0, 5.0]]))
    geo = _geometry([0, 100], [0, 0], [np.eye(4), back], np.concatenate([depth, depth + (depth > 0)]), landmarks=lm)
    K = np.array([[80.0, 0, 39.5], [0, 80.0, 29.5], [0, 0, 1]])  # the same pinhole at 80 x 60
    d = geo.depth_into(100, K, 80, 60)
    assert np.allclose(d[30, 60], 6.0, atol=1e-5) and d[30, 10] == 0.0
    # the landmark fills pixels within the radius only (it projects to u = 80 * -2 / 6 + 39.5 = 12.8 at 6 m)
    d = geo.depth_into(100, K, 80, 60, landmark_radius_px=3.0)
    assert d[30, 13] == pytest.approx(6.0) and d[30, 25] == 0.0
    # fill: every other pixel gets its nearest known depth, negated (filled, not measured)
    d = geo.depth_into(100, K, 80, 60, landmark_radius_px=3.0, fill=True)
    assert d[30, 13] > 0 and d[30, 25] < 0 and np.all(d != 0)
    assert np.all(geo.depth_into(1000, K, 80, 60) == 0.0)  # no pose there: nothing
    # the model's prior: inverse depth where measured (dense or landmark), a mask; filled pixels are not in it
    prior = geo.prior(100, K, 80, 60)
    assert prior.shape == (2, 60, 80) and prior.dtype == np.float32
    assert prior[0, 30, 60] == pytest.approx(1 / 6.0) and prior[1, 30, 60] == 1.0
    assert prior[0, 30, 25] == 0.0 and prior[1, 30, 25] == 0.0
    np.testing.assert_allclose(geo.relative_pose(0, 100), T_inverse(back))  # camera 0 -> camera 1
    assert geo.relative_pose(0, 1000) is None


def test_save_load_round_trip_and_a_bad_cache(tmp_path) -> None:
    geo = _geometry([0, 100], [0, 0], [np.eye(4)] * 2, np.ones((2, 30, 40)))
    back = SlamGeometry.load(geo.save(tmp_path / "g.npz"))
    np.testing.assert_array_equal(back.depth_m, geo.depth_m)
    assert back.K_depth.tolist() == K_BA.tolist()
    (tmp_path / "bad.npz").write_bytes(b"not an npz")
    with pytest.raises(ConfigError, match="not a SLAM geometry cache"):
        SlamGeometry.load(tmp_path / "bad.npz")


class _OneKeyframe(SlamGeometry):
    FUSED_KEYFRAMES = 1  # each frame's own depth (fusing neighbours moves the movers wrongly)


def _ground_truth_geometry(frames: SequenceFrames) -> SlamGeometry:
    """A SlamGeometry holding the ground truth: every frame a keyframe with its true pose and depth."""
    return _OneKeyframe(frames.t_ns.astype(np.int64), np.zeros(frames.n_frames, np.int64),
                        np.array([frames.frame(k)["T_world_cam"] for k in range(frames.n_frames)]),
                        np.array([frames.frame(k)["depth"] for k in range(frames.n_frames)], np.float32),
                        np.ones((frames.n_frames, frames.H, frames.W), np.float32), frames.K,
                        np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros(0, np.int64), np.zeros((0, 4, 4)),
                        np.zeros(0, np.int64), first_pose_s=0.0)


def test_pairs_carry_the_slams_points_for_each_head() -> None:
    """With the ground truth as the SLAM's geometry, a pair's geo_track is frame i's true points and geo_recon
    frame j's moved into camera i: the ground-truth reconstruction target, on the measured pixels."""
    frames = SequenceFrames("tum-dynamic", 1000, 1.0, resolution_scale=0.25)
    frames.geometry = _ground_truth_geometry(frames)
    pair = frames.pair(3, 20)
    H, W = frames.H, frames.W
    for k in ("prior_i", "prior_j"):
        assert pair[k].shape == (2, H, W)
    assert pair["pose_j_i"].shape == (13,) and pair["pose_j_i"][12] == 1.0
    np.testing.assert_allclose(pair["pose_j_i"][:12].numpy().reshape(3, 4), pair["T_j_i"][:3].numpy(), atol=1e-5)
    gt, gr = pair["geo_track"].numpy(), pair["geo_recon"].numpy()
    mi, mj = gt[3] > 0.5, gr[3] > 0.5
    assert mi.mean() > 0.5 and mj.mean() > 0.5
    np.testing.assert_allclose(gt[:3][:, mi], frames.points_cam(3).transpose(2, 0, 1)[:, mi], atol=1e-3)
    np.testing.assert_allclose(gr[:3][:, mj], pair["X_recon"].numpy()[:, mj], atol=1e-3)


def test_klt_lifted_with_ground_truth_geometry_matches_the_ground_truth_row() -> None:
    """The lifting itself: a SlamGeometry holding the ground truth (every frame a keyframe) gives the same tracks as
    the ground-truth KLT row; shifted depth gives worse ones."""
    frames = SequenceFrames("tum-dynamic", 1000, 1.0, resolution_scale=0.25)
    clip = clip_frames(frames.n_frames, 0, 2, 8)
    gt = ground_truth_clip(frames, clip)
    uv = query_pixels(gt["valid_ref"], 8)
    g = sample_at(gt["track"], uv)
    px = klt_pixel_tracks(frames, clip, uv)
    geo = _ground_truth_geometry(frames)
    tracks, coverage = klt_tracks_slam(frames, clip, uv, geo, pixel_tracks=px)
    ref = apd_metrics(klt_tracks(frames, clip, uv, pixel_tracks=px), g)["apd_0.3"]
    assert coverage > 0.8
    assert apd_metrics(tracks, g)["apd_0.3"] == pytest.approx(ref, abs=5.0)
    np.testing.assert_allclose(tracks[0], g[0], atol=0.05)
    noisy = _OneKeyframe(geo.keyframe_t_ns, geo.segment, geo.T_world_cam, geo.depth_m * 1.3, geo.confidence,
                         geo.K_depth, geo.landmark_keyframe, geo.landmarks_world_m, geo.frame_t_ns,
                         geo.T_world_cam_frames, geo.frame_segment, 0.0)
    shifted = np.array([T_inverse(geo.T_world_cam[0]) @ T for T in geo.T_world_cam])  # another world frame
    moved = _OneKeyframe(geo.keyframe_t_ns, geo.segment, shifted, geo.depth_m, geo.confidence, geo.K_depth,
                         geo.landmark_keyframe, geo.landmarks_world_m, geo.frame_t_ns, geo.T_world_cam_frames,
                         geo.frame_segment, 0.0)
    np.testing.assert_allclose(klt_tracks_slam(frames, clip, uv, moved, pixel_tracks=px)[0], tracks, atol=1e-6)
    assert apd_metrics(klt_tracks_slam(frames, clip, uv, noisy, pixel_tracks=px)[0], g,
                       align="none")["apd_0.3"] < ref - 20.0


def test_slam_geometry_of_a_sequence_follows_the_ground_truth_and_is_cached(tmp_path) -> None:
    """The VIO + dense BA on a real rendered sequence: keyframe poses from the first frames on (the moving-start
    window), relative motion and depth close to the ground truth; the second call reads the cache."""
    geo = slam_geometry("tum-dynamic", 1000, 2.5, tmp_path)
    frames = SequenceFrames("tum-dynamic", 1000, 2.5, resolution_scale=0.25)
    assert len(geo.keyframe_t_ns) >= 10 and 0.5 < geo.first_pose_s < 2.0
    assert geo.pose_at(int(frames.t_ns[0])) is not None  # the initialisation window reaches back to the start
    a, b = 5, 70
    rel = T_inverse(geo.pose_at(int(frames.t_ns[a]))[0]) @ geo.pose_at(int(frames.t_ns[b]))[0]
    rel_gt = T_inverse(frames.frame(a)["T_world_cam"]) @ frames.frame(b)["T_world_cam"]
    assert np.linalg.norm(rel[:3, 3] - rel_gt[:3, 3]) < 0.05 + 0.2 * np.linalg.norm(rel_gt[:3, 3])
    d = geo.depth_into(int(frames.t_ns[60]), frames.K, frames.W, frames.H)
    g = frames.frame(60)["depth"]
    ok = (d > 0) & (g > 0)
    assert ok.mean() > 0.05 and np.median(np.abs(d[ok] - g[ok]) / g[ok]) < 0.15
    cached = list(tmp_path.glob("*.npz"))
    assert len(cached) == 1
    again = slam_geometry("tum-dynamic", 1000, 2.5, tmp_path)
    assert again.seconds == geo.seconds  # read back, not recomputed
    cached[0].write_bytes(b"broken")  # a broken cache is computed again, not fatal
    assert len(slam_geometry("tum-dynamic", 1000, 2.5, tmp_path).keyframe_t_ns) == len(geo.keyframe_t_ns)
