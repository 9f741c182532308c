"""Bad input: NaN IMU, out-of-order stamps, an IMU gap, a camera gap — no exception, no NaN, counts reported."""
from __future__ import annotations

from pathlib import Path

import numpy as np
from slam_helpers import assert_finite, gt_poses, run_tracks

from genie4d_core.eval.trajectory import ate
from genie4d_core.io import open_source
from genie4d_core.slam.estimator import EstimatorConfig, Status
from genie4d_core.slam.simulation import LandmarkWorld, LandmarkWorldConfig
from genie4d_core.slam.vio import VioConfig, VioPipeline, outputs_to_pose_samples
from genie4d_core.types import ImageFrame, ImuSample

SAMPLE = Path(__file__).resolve().parents[3] / "bags" / "euroc_synth_10s.mcap"


def _world(duration_s: float = 12.0) -> LandmarkWorld:
    return LandmarkWorld(LandmarkWorldConfig(duration_s=duration_s, still_s=1.5, seed=2))


def test_nan_and_out_of_order_imu_are_dropped_and_counted():
    world = _world(8.0)
    imu = world.imu()
    bad = list(imu)
    nan_at = list(range(500, 1500, 97))
    for k in nan_at:
        s = bad[k]
        bad[k] = ImuSample(s.t_ns, np.array([np.nan, 0, 0]), s.accel_mps2)
    bad.insert(800, ImuSample(bad[700].t_ns, bad[700].gyro_radps, bad[700].accel_mps2))  # stamp goes back
    bad.insert(900, ImuSample(bad[900].t_ns, bad[900].gyro_radps, np.array([np.inf, 0, 0])))
    vio, outs = run_tracks(world, imu=bad)
    assert vio.counts["imu_non_finite"] == len(nan_at) + 1
    assert vio.counts["imu_out_of_order"] >= 1
    assert_finite(outs)
    assert ate(outputs_to_pose_samples(outs), gt_poses(world), "se3").rmse_m < 0.1


def test_imu_gap_of_half_a_second_does_not_diverge():
    world = _world(8.0)
    imu = [s for s in world.imu() if not (4.0e9 <= s.t_ns < 4.5e9)]
    vio, outs = run_tracks(world, imu=imu)
    assert vio.counts["imu_gaps"] == 1
    assert_finite(outs)
    tracked = [o for o in outs if o.T_world_body is not None]
    assert len(tracked) > 0.8 * len(outs)
    assert max(np.linalg.norm(o.v_world_mps) for o in tracked) < 5.0
    assert ate(outputs_to_pose_samples(outs), gt_poses(world), "se3").rmse_m < 0.2


def _sample_with_imu_dropout_and_thinned_images(config: VioConfig) -> tuple[VioPipeline, float]:
    """The bundled sample as a loaded node sees it: the IMU drops out for 0.5 s (3.0-3.5 s), the images are thinned
    to every other one around it and 0.25 s of images inside it are missing. Returns the VIO and its ATE [m]."""
    with open_source(SAMPLE) as src:
        vio = VioPipeline(next(iter(src.cameras.values())), src.imu_noise, config)
        gt, outs, t0, k = src.ground_truth(), [], None, 0
        for s in src:
            t0 = s.t_ns if t0 is None else t0
            rel_s = (s.t_ns - t0) * 1e-9
            if isinstance(s, ImuSample) and not 3.0 <= rel_s < 3.5:
                vio.add_imu(s)
            elif isinstance(s, ImageFrame):
                k += 1
                if (2.5 <= rel_s < 3.0 and k % 2) or 3.28 <= rel_s < 3.53 or (3.55 <= rel_s < 3.75 and k % 2):
                    continue
                out = vio.add_image(s)
                if out is not None:
                    outs.append(out)
    assert_finite(outs)
    return vio, ate(outputs_to_pose_samples(outs), gt, "se3").rmse_m


def test_keyframe_across_an_imu_dropout_is_placed_by_the_landmarks():
    """Across the dropout the keyframe starts at the landmarks' PnP pose with the mean velocity it gives; at
    constant velocity and attitude (PnP refused) the same input drifts further."""
    vio, ate_m = _sample_with_imu_dropout_and_thinned_images(VioConfig())
    assert vio.counts["imu_gaps"] == 1
    assert vio.estimator.counts.get("pnp_solved", 0) >= 1
    no_pnp = VioConfig(estimator=EstimatorConfig(imu_gap_pnp_min_inliers=10**6))
    _, ate_no_pnp_m = _sample_with_imu_dropout_and_thinned_images(no_pnp)
    assert ate_m < 0.07 and ate_m < ate_no_pnp_m, (ate_m, ate_no_pnp_m)

def _run_with_a_drifted_velocity(config: VioConfig, at_s: float = 6.0, dv_mps: float = 4.0
                                 ) -> tuple[VioPipeline, list, int]:
    """The landmark world with the estimator's newest velocity knocked off by ``dv_mps`` after the first keyframe
    past ``at_s`` (as a drifted scale or accelerometer bias leaves it): the next keyframe's IMU prediction is then
    decimetres off. Returns the pipeline, the outputs and the landmarks that next keyframe observed."""
    from dataclasses import replace

    world = _world(10.0)
    vio = VioPipeline(world.camera, world.imu_noise, config)
    imu, outs, i, knocked, observed_after = world.imu(), [], 0, False, -1
    t0 = imu[0].t_ns
    for f in world.tracks():
        while i < len(imu) and imu[i].t_ns <= f[0]:
            vio.add_imu(imu[i])
            i += 1
        o = vio.add_tracks(*f)
        if o is None:
            continue
        outs.append(o)
        est = vio.estimator
        if knocked and observed_after < 0 and o.is_keyframe:
            observed_after = est.last_state.landmarks_observed
        if not knocked and o.is_keyframe and o.T_world_body is not None and (f[0] - t0) * 1e-9 > at_s:
            est._last = replace(est._last, v_world_mps=est._last.v_world_mps + np.array([dv_mps, 0.0, 0.0]))
            knocked = True
    return vio, outs, observed_after


def test_keyframe_whose_prediction_misses_its_landmarks_starts_at_their_pnp_pose():
    """A keyframe whose prediction gates out most of its landmarks starts at their PnP pose and keeps them; with
    the rule off the same keyframe loses them to the gate; a PnP pose farther from the prediction than
    pnp_max_shift_m is refused."""
    vio, outs, observed = _run_with_a_drifted_velocity(VioConfig())
    assert vio.estimator.counts.get("pnp_keyframes", 0) >= 1
    off = VioConfig(estimator=EstimatorConfig(pnp_on_disagreement=False))
    vio_off, _, observed_off = _run_with_a_drifted_velocity(off)
    assert vio_off.estimator.counts.get("pnp_keyframes", 0) == 0
    assert observed > 2 * max(observed_off, 1), (observed, observed_off)
    assert_finite(outs)
    assert ate(outputs_to_pose_samples(outs), gt_poses(_world(10.0)), "se3").rmse_m < 0.05
    tight = VioConfig(estimator=EstimatorConfig(pnp_max_shift_m=0.01))
    vio_tight, _, _ = _run_with_a_drifted_velocity(tight)
    assert vio_tight.estimator.counts.get("pnp_refused", 0) >= 1
    assert vio_tight.estimator.counts.get("pnp_keyframes", 0) == 0


def test_imu_running_ahead_of_the_images_gives_the_same_trajectory():
    """A ROS node may receive IMU well past an image's stamp before it processes the image (a burst, a slow frame,
    images held through an IMU stall): each keyframe's preintegration and each frame's pose must still end at that
    frame's stamp, so the result does not depend on how far the IMU ran ahead."""
    world = _world(8.0)
    imu = [s for s in world.imu() if not (4.0e9 <= s.t_ns < 4.5e9)]  # with an IMU gap, where images wait longest
    _, in_step = run_tracks(world, imu=imu)
    _, ahead = run_tracks(world, imu=imu, imu_lead_s=0.3)
    assert [o.t_ns for o in ahead] == [o.t_ns for o in in_step]
    assert [o.status for o in ahead] == [o.status for o in in_step]
    for a, b in zip(ahead, in_step, strict=True):
        if b.T_world_body is not None:
            assert np.linalg.norm(a.T_world_body[:3, 3] - b.T_world_body[:3, 3]) < 1e-3, a.t_ns


def test_camera_pause_of_two_seconds_is_bridged_by_the_imu():
    """Images stop for 2 s (the IMU goes on): one segment, the tracks start again and the trajectory stays close."""
    world = _world(12.0)
    frames = [f for f in world.tracks() if not (5.0e9 <= f[0] < 7.0e9)]
    vio, outs = run_tracks(world, frames=frames)
    assert vio.counts["camera_gaps_bridged"] == 1
    assert vio.counts["lost_segments"] == 0 and vio.counts["camera_gaps"] == 0
    assert_finite(outs)
    after = [o for o in outs if o.t_ns > 7.5e9]
    assert after and all(o.status == Status.TRACKING for o in after)
    assert ate(outputs_to_pose_samples(outs), gt_poses(world), "se3").rmse_m < 0.2


def test_camera_gap_longer_than_the_imu_bridges_starts_a_new_segment():
    world = _world(16.0)
    assert VioConfig().max_camera_gap_s < 5.0
    frames = [f for f in world.tracks() if not (5.0e9 <= f[0] < 10.0e9)]
    vio, outs = run_tracks(world, frames=frames)
    assert vio.counts["camera_gaps"] == 1
    assert vio.counts["lost_segments"] == 1
    assert_finite(outs)
    segments = vio.report()["segments"]
    assert len(segments) == 2 and segments[0]["end_reason"].startswith("camera gap")
    after = [o for o in outs if o.t_ns > 10.0e9]
    assert after[0].status == Status.LOST and after[0].T_world_body is None  # no pose until re-initialised
    assert after[-1].status == Status.TRACKING  # re-initialised (moving start) and tracking again
    # The new segment continues from the last pose: no jump beyond what the gap's motion explains.
    before = [o for o in outs if o.t_ns < 5.0e9 and o.T_world_body is not None][-1]
    resumed = next(o for o in after if o.T_world_body is not None)
    true_motion = np.linalg.norm(world.position(np.array(resumed.t_ns * 1e-9)) -
                                 world.position(np.array(before.t_ns * 1e-9)))
    jump = np.linalg.norm(resumed.T_world_body[:3, 3] - before.T_world_body[:3, 3])
    assert jump < true_motion + 1.0


def test_out_of_order_and_foreign_images_are_ignored():
    world = _world(3.0)
    vio = VioPipeline(world.camera, world.imu_noise, VioConfig())
    frames = world.tracks()
    assert vio.add_tracks(*frames[5]) is not None
    assert vio.add_tracks(*frames[4]) is None
    assert vio.counts["image_out_of_order"] == 1
    from genie4d_core.types import ImageFrame

    depth = ImageFrame(frames[6][0], np.zeros((4, 4), np.float32), "32FC1", sensor="depth")
    assert vio.add_image(depth) is None
    vio.reset()
    assert vio.counts["frames"] == 0 and vio.status == Status.INITIALISING
