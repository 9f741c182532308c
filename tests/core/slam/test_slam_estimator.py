"""Back-end on a landmark world (exact associations, noisy pixels and IMU): static and moving starts, the
linear visual-inertial alignment, and the image pipeline end to end on a short rendered synthetic sequence."""
from __future__ import annotations

import numpy as np
import pytest
from slam_helpers import assert_finite, gt_poses, run_tracks

from genie4d_core.eval.trajectory import ate
from genie4d_core.slam.estimator import Status
from genie4d_core.slam.initialization import align_visual_inertial
from genie4d_core.slam.simulation import LandmarkWorld, LandmarkWorldConfig
from genie4d_core.slam.vio import VioConfig, outputs_to_pose_samples, write_trajectory
from genie4d_core.types import ImuNoise


def test_static_start_tracks_with_small_ate(tmp_path):
    world = LandmarkWorld(LandmarkWorldConfig(duration_s=10.0, still_s=1.5, seed=0))
    vio, outs = run_tracks(world)
    assert outs[0].status == Status.INITIALISING and outs[0].T_world_body is None
    tracked = [o for o in outs if o.status == Status.TRACKING]
    assert len(tracked) > 0.85 * len(outs)
    assert vio.counts["lost_segments"] == 0
    assert_finite(outs)
    est = outputs_to_pose_samples(outs)
    res = ate(est, gt_poses(world), "se3")
    assert res.rmse_m < 0.05, res.summary()
    sim = ate(est, gt_poses(world), "sim3")
    assert abs(sim.scale - 1) < 0.02
    # Biases converge towards the simulated ones.
    assert np.linalg.norm(tracked[-1].accel_bias_mps2 - np.array(world.config.accel_bias_mps2)) < 0.05
    assert np.linalg.norm(tracked[-1].gyro_bias_radps - np.array(world.config.gyro_bias_radps)) < 2e-3
    # Trajectory files.
    write_trajectory(outs, tmp_path / "traj.txt", tmp_path / "state.csv")
    lines = [ln for ln in (tmp_path / "traj.txt").read_text().splitlines() if not ln.startswith("#")]
    assert len(lines) == len(est)


@pytest.mark.parametrize("seed", [0, 3])
def test_moving_start_recovers_scale_and_gravity(seed):
    world = LandmarkWorld(LandmarkWorldConfig(duration_s=5.0, still_s=0.0, seed=seed))
    vio, outs = run_tracks(world, VioConfig(init_mode="moving"))
    tracked = [o for o in outs if o.T_world_body is not None]
    assert tracked, vio.report()
    first = tracked[0]
    assert first.t_ns * 1e-9 < 2.5  # initialised within the first keyframe window or two
    assert vio.segment_log[0]["init"].startswith("moving")
    # Gravity: the estimated world-up in the body frame against the truth.
    R_true = world.rotation(first.t_ns * 1e-9)
    up_est, up_true = first.T_world_body[:3, :3].T[:, 2], R_true.T[:, 2]
    assert np.degrees(np.arccos(np.clip(up_est @ up_true, -1, 1))) < 1.0
    # Metric scale over the first two seconds after initialisation.
    est = [p for p in outputs_to_pose_samples(outs) if p.t_ns <= first.t_ns + 2e9]
    sim = ate(est, gt_poses(world), "sim3")
    assert abs(sim.scale - 1) < 0.05, sim.summary()
    assert ate(outputs_to_pose_samples(outs), gt_poses(world), "se3").rmse_m < 0.08


def test_linear_alignment_is_exact_on_noise_free_data():
    world = LandmarkWorld(LandmarkWorldConfig(duration_s=2.5, still_s=0.0, pixel_sigma_px=0.0,
                                              imu_noise=ImuNoise(0.0, 0.0, 0.0, 0.0),
                                              gyro_bias_radps=(0.01, -0.02, 0.005), accel_bias_mps2=(0, 0, 0)))
    frames = world.tracks()[0:40:4]
    res, reason = align_visual_inertial(frames, world.imu(), world.camera.T_body_cam, world.camera.fx)
    assert res is not None, reason
    pe = res.T_world_body[:, :3, 3]
    pg = np.array([world.T_world_body(t * 1e-9)[:3, 3] for t in res.t_ns])
    assert np.linalg.norm(pe[-1] - pe[0]) / np.linalg.norm(pg[-1] - pg[0]) == pytest.approx(1.0, abs=0.01)
    assert np.linalg.norm(res.gyro_bias_radps - np.array([0.01, -0.02, 0.005])) < 1e-3
    g_true_c0 = (world.T_world_body(0.0) @ world.camera.T_body_cam)[:3, :3].T @ np.array([0, 0, -9.81])
    assert np.degrees(np.arccos(res.gravity_c0 @ g_true_c0 / 9.81**2)) < 0.2
    v_true = world.velocity(np.array(res.t_ns[-1] * 1e-9))
    assert np.linalg.norm(res.v_world_mps[-1]) == pytest.approx(np.linalg.norm(v_true), rel=0.02)


def test_alignment_refuses_a_window_the_imu_does_not_cover():
    """A keyframe interval without IMU would miss gravity for that long: refused, not a velocity off by g·Δt."""
    world = LandmarkWorld(LandmarkWorldConfig(duration_s=2.5, still_s=0.0))
    frames = world.tracks()[0:40:4]
    imu = world.imu()
    res, reason = align_visual_inertial(frames, imu, world.camera.T_body_cam, world.camera.fx)
    assert res is not None, reason
    late = [s for s in imu if s.t_ns > frames[1][0]]
    res, reason = align_visual_inertial(frames, late, world.camera.T_body_cam, world.camera.fx)
    assert res is None and "does not cover" in reason


def test_vio_config_refuses_an_imu_buffer_shorter_than_the_init_window():
    with pytest.raises(ValueError, match="imu_buffer_s"):
        VioConfig(imu_buffer_s=2.0)


def test_alignment_refuses_without_excitation():
    world = LandmarkWorld(LandmarkWorldConfig(duration_s=3.0, still_s=5.0))  # never moves
    frames = world.tracks()[0:40:4]
    res, reason = align_visual_inertial(frames, world.imu(), world.camera.T_body_cam, world.camera.fx)
    assert res is None and "unobservable" in reason


def test_image_pipeline_on_rendered_synthetic_sequence():
    synth = pytest.importorskip("genie4d_core.synth")
    from genie4d_core.geometry.so3 import quat_wxyz_to_xyzw
    from genie4d_core.slam.vio import VioPipeline
    from genie4d_core.types import ImageFrame, ImuSample, PoseSample

    seq = synth.generate(preset="euroc", seed=1, duration_s=5.0)
    vio = VioPipeline(seq.camera, seq.imu_noise, VioConfig())
    outs = []
    for s in seq.iter_samples():
        if isinstance(s, ImuSample):
            vio.add_imu(s)
        elif isinstance(s, ImageFrame):
            o = vio.add_image(s)  # depth / labels / instances frames are ignored (None)
            assert (o is None) == (s.sensor != "cam0")
            if o is not None:
                outs.append(o)
    assert_finite(outs)
    gt = [PoseSample(g.t_ns, g.p_world_m, quat_wxyz_to_xyzw(g.quat_world_body_wxyz)) for g in seq.states()]
    est = outputs_to_pose_samples(outs)
    assert len(est) > 0.7 * len(outs)
    res = ate(est, gt, "se3")
    assert res.rmse_m < 0.1, res.summary()
    assert vio.counts["lost_segments"] == 0
    # The smoother's window: its keyframes (the newest at the last keyframe's pose) and landmarks by sorted id,
    # the last keyframe's landmarks among them at the same positions.
    win = vio.window_estimate()
    last_kf = [o for o in outs if o.is_keyframe][-1]
    assert len(win.keyframe_t_ns) >= 2 and win.T_world_body.shape == (len(win.keyframe_t_ns), 4, 4)
    assert int(win.keyframe_t_ns.max()) == last_kf.t_ns
    np.testing.assert_allclose(win.T_world_body[np.argmax(win.keyframe_t_ns)], last_kf.T_world_body, atol=1e-9)
    assert len(win.landmark_ids) > 20 and np.all(np.diff(win.landmark_ids) > 0)
    px, p_world, ids = vio.keyframe_landmarks()
    assert len(px) == len(p_world) == len(ids) > 0
    np.testing.assert_allclose(win.landmarks_world_m[np.searchsorted(win.landmark_ids, ids)], p_world)


def test_marginal_covariances_match_gtsam_per_key_marginals_and_batch_has_none():
    from gtsam.symbol_shorthand import B, V, X

    from genie4d_core.slam.estimator import EstimatorConfig

    world = LandmarkWorld(LandmarkWorldConfig(duration_s=4.0, still_s=1.5, seed=1))
    vio, _ = run_tracks(world)
    k = vio.estimator.last_state.index
    P_pose, P_vel, P_bias = vio.estimator.marginal_covariances(k)
    assert P_pose.shape == (6, 6) and P_vel.shape == (3, 3) and P_bias.shape == (6, 6)
    smoother = vio.estimator._smoother  # the oracle: GTSAM's one-key marginals of the same smoother
    for P, key in ((P_pose, X(k)), (P_vel, V(k)), (P_bias, B(k))):
        assert np.allclose(P, np.asarray(smoother.marginalCovariance(key)), rtol=1e-6, atol=1e-12)
        assert np.linalg.eigvalsh(P).min() > 0
    with pytest.raises((RuntimeError, IndexError, ValueError)):
        vio.estimator.marginal_covariances(k + 1000)  # not in the window
    batch, _ = run_tracks(world, VioConfig(estimator=EstimatorConfig(smoother="batch")))
    assert batch.estimator.marginal_covariances(batch.estimator.last_state.index) is None


def test_moving_start_estimates_the_accelerometer_bias_on_slow_motion():
    """Slow motion near the scene (accelerations of a few tenths of m/s²) with an accelerometer bias of 0.2 m/s²:
    the alignment estimates the bias with the scale (partly: over 1.2 s some of it stays confounded with gravity),
    and the window's keyframes go into the smoother at the alignment's poses and velocities. Leaving the bias out
    put it into the scale and the speed (1.7x the true speed at the first metric pose here, ATE 6 cm)."""
    world = LandmarkWorld(LandmarkWorldConfig(duration_s=4.0, still_s=0.0, amplitude_m=(0.4, 0.25, 0.1),
                                              shell_radius_m=(1.0, 2.5), accel_bias_mps2=(0.15, -0.1, 0.1),
                                              seed=1))
    vio, outs = run_tracks(world, VioConfig(init_mode="moving"))
    tracked = [o for o in outs if o.T_world_body is not None]
    assert tracked and vio.counts["lost_segments"] == 0, vio.report()
    first = tracked[0]
    v_true = world.velocity(np.array(first.t_ns * 1e-9))
    assert np.linalg.norm(first.v_world_mps) == pytest.approx(np.linalg.norm(v_true), rel=0.15)
    bias_error = np.linalg.norm(first.accel_bias_mps2 - np.array(world.config.accel_bias_mps2))
    assert bias_error < 0.75 * np.linalg.norm(world.config.accel_bias_mps2), first.accel_bias_mps2  # nearer than 0
    assert ate(outputs_to_pose_samples(outs), gt_poses(world), "se3").rmse_m < 0.02
