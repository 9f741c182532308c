"""The keyframe-mapping pipeline (genie4d_core.slam.mapping) shared by `genie4d map` and the vigs_slam node: each
depth source maps keyframes, the dense BA maps one behind the newest and the rest at finish(), the on-line fallback
starts the map from the landmarks; the camera's own undistortion and scaled intrinsics."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from genie4d_core.cli.map import IdleTime
from genie4d_core.config import MapSettings
from genie4d_core.config.mapping_profiles import MAPPING_PROFILES
from genie4d_core.errors import ConfigError
from genie4d_core.slam.dense_ba import DenseBAConfig
from genie4d_core.slam.gaussians.mapper import MapperConfig
from genie4d_core.slam.mapping import KeyframeMapping, MappingConfig, landmark_depth, online_mapping_config
from genie4d_core.synth import generate
from genie4d_core.types import CameraModel


@pytest.fixture(scope="module")
def keyframes():
    seq = generate("euroc", 3, 4.0, distort=False, resolution_scale=0.5, motion_blur=False, noise_sigma_dn=0.0)
    frames = [seq.render_frame(k) for k in range(30, 70, 6)]  # after the still start: parallax for the dense BA
    return seq.camera, frames


def _landmarks(camera, frame, n: int = 300) -> np.ndarray:
    """Camera-frame points from the frame's own depth (a stand-in for the VIO's landmarks, with true depth)."""
    rng = np.random.default_rng(0)
    h, w = frame.depth_m.shape
    v, u = rng.integers(0, h, n), rng.integers(0, w, n)
    rays = np.stack([u, v, np.ones(n)], 1) @ np.linalg.inv(camera.K).T
    return rays * frame.depth_m[v, u][:, None]


def test_landmark_depth_puts_each_landmark_at_its_pixel() -> None:
    K = np.array([[50.0, 0, 20], [0, 50.0, 10], [0, 0, 1]])
    p = np.array([[0.0, 0.0, 2.0], [0.2, 0.0, 1.0], [0.0, 0.0, 0.05]])  # the last one is too near: ignored
    d = landmark_depth(p, K, 40, 20)
    assert d[10, 20] == 2.0 and d[11, 21] == 2.0 and d[10, 30] == 1.0  # 2x2 blocks at (20, 10) and (30, 10)
    assert np.count_nonzero(d) == 8


@pytest.mark.parametrize("depth", ["sensor", "landmarks"])
def test_each_keyframe_is_mapped_at_once_with_direct_depth(keyframes, depth) -> None:
    camera, frames = keyframes
    m = KeyframeMapping(camera, MappingConfig(depth=depth, mapper=MapperConfig(downscale=2, iters_per_keyframe=1)))
    for f in frames:
        done = m.add_keyframe(f.t_ns, f.image, f.T_world_cam, depth_m=f.depth_m, landmarks_cam_m=_landmarks(camera, f))
        assert [(kf.t_ns, kf.source, kf.error) for kf in done] == [(f.t_ns, depth, None)]
    assert len(m.mapper.keyframes) == len(frames) and len(m.mapper.model) > 0 and m.finish() == []


def test_dense_ba_maps_one_behind_the_newest_and_the_rest_at_finish(keyframes) -> None:
    camera, frames = keyframes
    m = KeyframeMapping(camera, MappingConfig(depth="dense_ba", dense_ba=DenseBAConfig(window=4, iterations=1),
                                              mapper=MapperConfig(downscale=2, iters_per_keyframe=0)))
    mapped = [[kf.t_ns for kf in m.add_keyframe(f.t_ns, f.image, f.T_world_cam)] for f in frames]
    assert mapped[0] == []  # one keyframe: no dense depth yet
    assert mapped[1:] == [[frames[k - 1].t_ns] for k in range(1, len(frames))]
    last = m.finish()
    assert [kf.t_ns for kf in last] == [frames[-1].t_ns] and last[0].source == "dense_ba"
    # a keyframe whose dense depth is still empty (the window's consistency filter) is refused, counted; the
    # window's later keyframes are mapped
    assert m.seconds_dense_ba > 0 and 0 < len(m.mapper.keyframes) == len(frames) - m.rejected


def test_online_config_starts_the_map_from_the_landmarks(keyframes) -> None:
    camera, frames = keyframes
    settings = replace(MapSettings(), depth="dense_ba", downscale=2, iters_per_keyframe=0, max_gaussians=5000)
    cfg = online_mapping_config(settings)
    assert cfg.landmark_fallback and cfg.mapper.max_gaussians == 5000 and cfg.mapper.downscale == 2
    # the named profile's dense-BA and mapper settings under the node's own resolution, steps and cap
    assert cfg.dense_ba.iterations == MAPPING_PROFILES[settings.profile]["dense_ba"]["iterations"]
    m = KeyframeMapping(camera, cfg)
    f0 = frames[0]
    first = m.add_keyframe(f0.t_ns, f0.image, f0.T_world_cam, landmarks_cam_m=_landmarks(camera, f0))
    assert [(kf.t_ns, kf.source) for kf in first] == [(f0.t_ns, "landmarks")] and len(m.mapper.model) > 0
    with pytest.raises(ConfigError, match="depth must be one of"):
        MappingConfig(depth="lidar")
    with pytest.raises(ConfigError, match="needs the keyframe's depth image"):
        KeyframeMapping(camera, MappingConfig(depth="sensor")).add_keyframe(0, frames[0].image, np.eye(4))


def test_camera_undistorter_and_scaled_intrinsics() -> None:
    cam = CameraModel("cam0", 64, 48, 50.0, 52.0, 31.5, 23.5)
    same, identity = cam.undistorter()
    img = np.arange(64 * 48, dtype=np.float32).reshape(48, 64)
    assert same is cam and identity(img) is img
    np.testing.assert_allclose(cam.scaled_K(64, 48), cam.K)
    np.testing.assert_allclose(cam.scaled_K(32, 24), [[25.0, 0, 15.5], [0, 26.0, 11.5], [0, 0, 1]])
    radtan = replace(cam, distortion_model="radtan", distortion=(-0.2, 0.05, 0.001, 0.0))
    pinhole, undistort = radtan.undistorter()
    assert pinhole.distortion_model == "none" and pinhole.fx == cam.fx and pinhole.width == 64
    out = undistort(img)
    assert out.shape == img.shape and not np.array_equal(out, img)
    labels = (img % 7).astype(np.uint8)
    assert set(np.unique(undistort(labels, nearest=True))) <= set(np.unique(labels))  # nearest: no new values


def test_profile_config_is_the_preset_with_overrides() -> None:
    from genie4d_core.cli.map import PROFILES
    from genie4d_core.slam.mapping import profile_config

    rt = profile_config("realtime", mapper={"downscale": 8})
    assert (rt.dense_ba.iterations, rt.dense_ba.dis_grad_iters, rt.dense_ba.covis_flow_downscale) == (1, 12, 2)
    assert (rt.mapper.iters_per_keyframe, rt.mapper.seed_visibility, rt.mapper.downscale) == (0, "points", 8)
    q = profile_config("quality", dense_ba={"window": 4})
    assert q.dense_ba.iterations == PROFILES["quality"]["ba_iters"] and q.dense_ba.window == 4
    assert q.mapper.seed_visibility == PROFILES["quality"]["seed_visibility"]
    with pytest.raises(ConfigError, match="unknown mapping profile 'fastest'"):
        profile_config("fastest")


def test_background_steps_fit_the_map_in_idle_time(keyframes) -> None:
    """Background steps: at most ``background_iters_per_keyframe`` after each mapped keyframe, never densifying,
    stopped by the budget or by new work; with them the map fits its keyframes better than without."""
    camera, frames = keyframes
    losses = {}
    for n_bg in (0, 12):
        cfg = MappingConfig(depth="sensor", background_iters_per_keyframe=n_bg,
                            mapper=MapperConfig(downscale=4, iters_per_keyframe=1))
        m = KeyframeMapping(camera, cfg)
        for f in frames:
            m.add_keyframe(f.t_ns, f.image, f.T_world_cam, f.depth_m)
            assert m.background_pending == (n_bg > 0)
            n_gauss = len(m.mapper.model)
            assert m.background(stop=lambda: False) == n_bg  # the cap, not more
            assert not m.background_pending and m.background() == 0
            assert len(m.mapper.model) == n_gauss  # no densification in the background
        assert m.background_steps == n_bg * len(frames)
        losses[n_bg] = np.mean([m.mapper.step(kf, densify=False)["photo"] for kf in m.mapper.keyframes])
    assert losses[12] < 0.9 * losses[0], losses
    m = KeyframeMapping(camera, MappingConfig(depth="sensor", background_iters_per_keyframe=50,
                                              mapper=MapperConfig(downscale=4, iters_per_keyframe=0)))
    f = frames[0]
    m.add_keyframe(f.t_ns, f.image, f.T_world_cam, f.depth_m)
    assert m.background(budget_s=0.0) == 0 and m.background(stop=lambda: True) == 0  # no time, or work waiting
    assert m.background_pending
    with pytest.raises(ConfigError, match="background_iters_per_keyframe"):
        MappingConfig(background_iters_per_keyframe=-1)


class _Recorder:
    def __init__(self) -> None:
        self.budgets: list[float] = []

    def background(self, budget_s: float) -> int:
        self.budgets.append(budget_s)
        return 0


def test_idle_time_gives_the_background_what_the_interval_leaves() -> None:
    """Replayed off-line, the node's idle time before a keyframe is the sensor-time interval since the previous
    keyframe less that keyframe's own mapping time; after the last one, one mean interval less its time."""
    rec = _Recorder()
    idle = IdleTime(rec)
    for t_s in (0.0, 0.5, 1.5):
        idle.before(int(t_s * 1e9))
        idle.after(int(t_s * 1e9))
    idle.end()
    assert len(rec.budgets) == 3
    assert 0.49 < rec.budgets[0] <= 0.5 and 0.99 < rec.budgets[1] <= 1.0 and 0.74 < rec.budgets[2] <= 0.75
