"""generate(): presets, determinism, streamed samples, actions and the ground-truth files."""
from __future__ import annotations

import itertools
import json
from pathlib import Path

import numpy as np
import pytest

from genie4d_core.errors import ConfigError
from genie4d_core.io.groundtruth import read_euroc_state_csv, read_tum_trajectory
from genie4d_core.synth import ACTION_NAMES, CLASS_TABLE, PRESETS, SplineTrajectory, generate, get_preset
from genie4d_core.synth.export import ACTIONS_HEADER, read_actions_csv
from genie4d_core.types import ImageFrame, ImuSample

SMALL = {"resolution_scale": 0.25, "n_static_track_points": 64, "n_track_points_per_object": 8}


def test_unknown_preset_and_field_raise_config_error() -> None:
    with pytest.raises(ConfigError, match="valid presets: euroc, phone, tum-dynamic"):
        get_preset("kitti")
    with pytest.raises(ConfigError, match="unknown synth preset 'kitti'"):
        generate("kitti", 0, 1.0)
    with pytest.raises(ConfigError, match=r"unknown synth preset field.*bogus"):
        generate("euroc", 0, 1.0, bogus=1)
    with pytest.raises(ConfigError, match="encoding"):
        generate("euroc", 0, 1.0, encoding="bgr8")
    with pytest.raises(ConfigError, match="seed"):
        generate("euroc", -1, 1.0)


def test_presets_match_the_datasets() -> None:
    assert sorted(PRESETS) == ["euroc", "phone", "tum-dynamic"]
    e = get_preset("euroc").camera_model()
    assert (e.width, e.height, e.fx, e.fy, e.cx, e.cy) == (752, 480, 458.654, 457.296, 367.215, 248.375)
    assert e.distortion_model == "radtan" and e.distortion == (-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05)
    assert e.T_body_cam[0, 3] == -0.0216401454975 and get_preset("euroc").imu_rate_hz == 200.0
    assert get_preset("euroc").imu_noise.gyro_noise_density == 1.6968e-04
    assert generate("euroc", 0, 1.0, distort=False).camera.distortion_model == "none"
    t = get_preset("tum-dynamic")
    assert (t.width, t.height, t.fx, t.fy, t.cx, t.cy, t.encoding) == (640, 480, 535.4, 539.2, 320.1, 247.6, "rgb8")
    assert t.n_cyclists + t.n_walkers >= 3 and t.depth_is_sensor
    p = get_preset("phone")
    assert (p.width, p.height, p.imu_rate_hz, p.encoding) == (640, 360, 400.0, "rgb8")


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_iter_samples_is_time_ordered_with_the_named_streams(name: str) -> None:
    seq = generate(name, 1, 0.2, **SMALL)
    samples = list(seq.iter_samples())
    stamps = [s.t_ns for s in samples]
    assert stamps == sorted(stamps) and stamps[0] == seq.t0_ns
    imu = [s for s in samples if isinstance(s, ImuSample)]
    assert len(imu) == round(0.2 * seq.preset.imu_rate_hz) + 1
    frames = [s for s in samples if isinstance(s, ImageFrame)]
    by_sensor = {}
    for f in frames:
        by_sensor.setdefault(f.sensor, []).append(f)
    image_sensor = "cam0" if name == "euroc" else "rgb"
    assert sorted(by_sensor) == sorted([image_sensor, "depth", "labels", "instances"])
    n = len(seq.frame_times_ns())
    assert all(len(v) == n for v in by_sensor.values())
    img = by_sensor[image_sensor][0]
    assert img.encoding == ("mono8" if name == "euroc" else "rgb8") and img.image.dtype == np.uint8
    assert img.image.shape[:2] == (seq.camera.height, seq.camera.width)
    assert by_sensor["depth"][0].encoding == "32FC1" and by_sensor["depth"][0].image.dtype == np.float32
    assert by_sensor["instances"][0].image.dtype == np.uint16
    assert set(np.unique(by_sensor["labels"][0].image)) <= {c.class_id for c in CLASS_TABLE}
    assert img.image.std() > 10  # textured
    only_imu = list(seq.iter_samples(sensors=["imu"]))
    assert all(isinstance(s, ImuSample) for s in only_imu) and len(only_imu) == len(imu)
    with pytest.raises(ConfigError, match="unknown sensor"):
        next(seq.iter_samples(sensors=["lidar"]))


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_actions_cover_the_sequence_from_a_small_action_set(name: str) -> None:
    seq = generate(name, 11, 12.0, **SMALL)
    actions = seq.actions
    assert len(ACTION_NAMES) <= 8 and len({a.action_name for a in actions}) <= 8
    ids = sorted({a.instance_id for a in actions})
    assert ids == [o.instance_id for o in seq.scene.objects]
    assert len(ids) == seq.preset.n_cyclists + seq.preset.n_walkers
    kinds = {o.instance_id: o.kind for o in seq.scene.objects}
    assert {"cyclist", "walker"} <= set(kinds.values())
    end = seq.t0_ns + seq.duration_ns
    for inst in ids:
        spans = [a for a in actions if a.instance_id == inst]
        assert spans[0].t_start_ns == seq.t0_ns and spans[-1].t_end_ns == end
        for a, b in itertools.pairwise(spans):
            assert a.t_end_ns == b.t_start_ns
        assert all(s.t_end_ns > s.t_start_ns and ACTION_NAMES[s.action_index] == s.action_name for s in spans)
        assert len({s.action_name for s in spans}) >= 2
    # Objects stay in their region.
    from genie4d_core.synth.scene import DYNAMIC_REGION_XY_M

    (xlo, xhi), (ylo, yhi) = DYNAMIC_REGION_XY_M
    for obj in seq.scene.objects:
        for t in np.linspace(0.0, 12.0, 97):
            x, y, *_ = obj.plan.evaluate(float(t))
            assert xlo - 1e-9 <= x <= xhi + 1e-9 and ylo - 1e-9 <= y <= yhi + 1e-9


def _write(tmp: Path, seed: int) -> dict[str, bytes]:
    seq = generate("euroc", seed, 0.25, **SMALL)
    seq.write_ground_truth(tmp)
    return {str(p.relative_to(tmp)): p.read_bytes() for p in sorted(tmp.rglob("*")) if p.is_file()}


def test_same_seed_gives_byte_identical_files_and_other_seeds_differ(tmp_path: Path) -> None:
    a = _write(tmp_path / "a", 3)
    b = _write(tmp_path / "b", 3)
    c = _write(tmp_path / "c", 4)
    assert list(a) == list(b) and a == b
    assert len([k for k in a if k.startswith("gt/frames/")]) == 6
    differ = [k for k in a if k in c and a[k] != c[k]]
    assert "gt/state_groundtruth.csv" in differ and "gt/tracks.npz" in differ and "gt/scene.json" in differ
    s1 = [s.image for s in generate("euroc", 3, 0.1, **SMALL).iter_samples(sensors=["cam0"])]
    s2 = [s.image for s in generate("euroc", 3, 0.1, **SMALL).iter_samples(sensors=["cam0"])]
    s3 = [s.image for s in generate("euroc", 4, 0.1, **SMALL).iter_samples(sensors=["cam0"])]
    assert all(np.array_equal(x, y) for x, y in zip(s1, s2, strict=True))
    assert not np.array_equal(s1[0], s3[0])


def test_ground_truth_files_are_readable_and_consistent(tmp_path: Path) -> None:
    seq = generate("tum-dynamic", 2, 0.3, **SMALL)
    paths = seq.write_ground_truth(tmp_path)
    gt = tmp_path / "gt"
    assert {p.name for p in gt.iterdir()} == {"state_groundtruth.csv", "groundtruth_body_tum.txt",
                                              "groundtruth_camera_tum.txt", "actions.csv", "scene.json",
                                              "tracks.npz", "frames", "README.md"}
    states = read_euroc_state_csv(paths["state_groundtruth"])
    imu = seq.imu()
    assert [s.t_ns for s in states] == imu.t_ns.tolist()
    np.testing.assert_allclose(states[-1].gyro_bias_radps, imu.gyro_bias_radps[-1], rtol=1e-8)
    body = read_tum_trajectory(gt / "groundtruth_body_tum.txt")
    cam = read_tum_trajectory(gt / "groundtruth_camera_tum.txt")
    assert len(body) == len(states) and len(cam) == len(seq.frame_times_ns())
    np.testing.assert_allclose(states[5].p_world_m, body[5].p_parent_m)
    np.testing.assert_allclose(states[5].quat_world_body_wxyz[[1, 2, 3, 0]], body[5].quat_xyzw, atol=1e-8)
    T_wc = seq.T_world_cam(cam[3].t_ns)[0]
    np.testing.assert_allclose(cam[3].p_parent_m, T_wc[:3, 3], atol=1e-8)
    assert read_actions_csv(gt / "actions.csv") == [tuple(a) for a in seq.actions]
    assert (gt / "actions.csv").read_text().splitlines()[0] == ACTIONS_HEADER
    scene = json.loads((gt / "scene.json").read_text())
    assert scene["seed"] == 2 and scene["preset"]["name"] == "tum-dynamic" and scene["t0_ns"] == seq.t0_ns
    assert [c["name"] for c in scene["classes"]][:3] == ["sky", "road", "crosswalk"]
    assert len(scene["objects"]) == 4
    with np.load(gt / "tracks.npz") as tr:
        T, N = tr["visible"].shape
        assert tr["p_world_m"].shape == (T, N, 3) and tr["uv_px"].shape == (T, N, 2) and T == len(cam)
        assert tr["instance_id"].shape == (N,) and tr["visible"].dtype == bool
    frame_files = sorted((gt / "frames").glob("*.npz"))
    assert [int(p.stem) for p in frame_files] == seq.frame_times_ns().tolist()
    with np.load(frame_files[0]) as f:
        assert f["depth_m"].dtype == np.float32 and f["labels"].dtype == np.uint8
        assert f["instances"].dtype == np.uint16 and f["depth_m"].shape == (seq.camera.height, seq.camera.width)
    assert "tracks.npz" in (gt / "README.md").read_text()


def test_frames_written_while_streaming_equal_write_ground_truth(tmp_path: Path) -> None:
    seq = generate("phone", 9, 0.2, **SMALL)
    list(seq.iter_samples(frames_dir=tmp_path / "stream"))
    seq.write_ground_truth(tmp_path / "out", frames=False)
    other = generate("phone", 9, 0.2, **SMALL)
    other.write_ground_truth(tmp_path / "ref")
    for p in sorted((tmp_path / "ref" / "gt" / "frames").glob("*.npz")):
        assert (tmp_path / "stream" / p.name).read_bytes() == p.read_bytes()
    assert (tmp_path / "out/gt/tracks.npz").read_bytes() == (tmp_path / "ref/gt/tracks.npz").read_bytes()


def test_generate_along_a_given_trajectory(tmp_path: Path) -> None:
    base = generate("euroc", 0, 3.0, **SMALL)
    t_ns = base.imu_times_ns()[::10]
    st = base.trajectory.evaluate(base.t_s(t_ns))
    spline = SplineTrajectory.from_poses(t_ns + 1_000, st.p_world_m, st.quat_world_body_xyzw)
    seq = generate("euroc", 0, 2.0, trajectory=spline, **SMALL)
    assert seq.t0_ns == int(t_ns[0]) + 1_000
    states = seq.states()
    np.testing.assert_allclose(states[10].p_world_m, st.p_world_m[1], atol=1e-12)
    with pytest.raises(ConfigError, match="longer than the trajectory"):
        generate("euroc", 0, 5.0, trajectory=spline)


def test_euroc_imu_at_rest_reads_gravity_on_x_like_the_real_dataset() -> None:
    seq = generate("euroc", 0, 0.5, **SMALL)  # the euroc preset starts with 1 s at rest
    imu = seq.imu()
    mean = (imu.accel_mps2 - imu.accel_bias_mps2).mean(axis=0)
    assert np.linalg.norm(mean) == pytest.approx(9.81, abs=1e-2)
    assert mean[0] > 9.6  # body x is up (EuRoC), the camera looks 0.1 rad down: the rest is on z
    assert np.abs((imu.gyro_radps - imu.gyro_bias_radps).mean(axis=0)).max() < 1e-3


def test_sensor_seed_keeps_the_world_and_draws_other_noise() -> None:
    """sensor_seed: the same world (scene, trajectory, ground truth) seen with another draw of IMU and image noise."""
    a = generate("euroc", 4, 2.0)
    b = generate("euroc", 4, 2.0, sensor_seed=9)
    assert generate("euroc", 4, 2.0, sensor_seed=4).imu().accel_mps2.tobytes() == a.imu().accel_mps2.tobytes()
    np.testing.assert_array_equal(a.states()[10].p_world_m, b.states()[10].p_world_m)
    assert not np.allclose(a.imu().accel_mps2, b.imu().accel_mps2)
    fa, fb = a.render_frame(5), b.render_frame(5)
    np.testing.assert_array_equal(fa.depth_m, fb.depth_m)  # the same geometry in view
    assert np.abs(fa.image.astype(int) - fb.image.astype(int)).mean() > 0.1  # other image noise
    assert b.describe()["sensor_seed"] == 9
    with pytest.raises(ConfigError, match="sensor_seed"):
        generate("euroc", 4, 2.0, sensor_seed=-1)
