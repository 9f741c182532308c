"""The odometry's failure modes on real motion, one short rendered sequence each: a rolled, down-looking hand-held
start already in motion; a 2 s feature drought (the lens covered); slow pure rotation after the start. Each must finish
with no lost segment, no optimiser failure and a bounded ATE (loose bounds that catch breakage, not benchmarks)."""
from __future__ import annotations

import numpy as np
import pytest

from genie4d_core.slam.evaluate import evaluate_odometry
from genie4d_core.synth import SmoothTrajectory, SplineTrajectory, get_preset
from genie4d_core.synth.inputs import synthetic_odometry_inputs
from genie4d_core.synth.trajectory import look_mount
from genie4d_core.types import ImageFrame


def _score(inp, tmp_path=None) -> dict:
    res = evaluate_odometry(lambda: inp.samples, inp.camera, inp.imu_noise, inp.gt, inp.duration_s, baselines=False,
                            out_trajectories=tmp_path)
    v = res["vio"]
    assert v["lost_segments"] == 0 and v["optimiser_failures"] == 0, v["segments"]
    assert v["ate_rmse_se3_m"] is not None, v
    return v


def _handheld(seed: int, angle_mean_rad: tuple[float, float, float], amplitude_m=(0.5, 0.3, 0.2),
              angle_amplitude_rad=(0.4, 0.15, 0.1), still_s: float = 0.0, preset: str = "tum-dynamic"
              ) -> SmoothTrajectory:
    p = get_preset(preset)
    return SmoothTrajectory.random(seed, center_m=p.traj_center_m, amplitude_m=amplitude_m,
                                   angle_mean_rad=angle_mean_rad, angle_amplitude_rad=angle_amplitude_rad,
                                   period_range_s=(2.0, 6.0), R_look_body=look_mount(p.T_body_cam[:3, :3]),
                                   still_s=still_s, ramp_s=0.0)


def test_rolled_down_looking_handheld_moving_start(tmp_path):
    """Rolled by 0.5 rad and looking 0.6 rad down at the road, in motion from the first frame: the first metric
    pose comes within 2 s and is already close to the truth."""
    traj = _handheld(5, (np.pi / 2, 0.6, 0.5))
    inp = synthetic_odometry_inputs("tum-dynamic", 5, 8.0, traj)
    v = _score(inp, tmp_path)
    assert v["first_metric_pose_s"] < 2.0, v["segments"]
    assert v["first_pose_error_m"] < 0.15
    assert v["ate_rmse_se3_m"] < 0.15, v
    assert abs(v["sim3_scale"] - 1.0) < 0.15
    est = (tmp_path / "vio_estimate_tum.txt").read_text().splitlines()
    assert sum(not ln.startswith("#") for ln in est) == v["poses"]  # the scored estimate, rescorable by evo


def test_two_second_feature_drought_is_bridged_by_the_imu():
    """Every image from 5 to 7 s is flat grey (the lens covered): no track, no landmark for 2 s. The IMU carries the
    pose through and the same segment goes on when the texture comes back."""
    inp = synthetic_odometry_inputs("euroc", 2, 12.0)
    t0 = inp.gt[0].t_ns
    covered = 0
    for i, s in enumerate(inp.samples):
        if isinstance(s, ImageFrame) and 5.0 <= (s.t_ns - t0) * 1e-9 < 7.0:
            inp.samples[i] = ImageFrame(s.t_ns, np.full_like(s.image, 90), s.encoding, s.sensor, s.frame_id)
            covered += 1
    assert covered >= 35
    v = _score(inp)
    assert v["ate_rmse_se3_m"] < 0.3, v
    assert v["max_jump_m"] < 0.2


def test_slow_pure_rotation_after_the_start():
    """Translation for 4 s, then the position comes to rest over 1.5 s and the camera only turns (yaw and pitch
    oscillating, about 0.3 rad/s) for 6.5 s: no parallax, so no new landmark can be triangulated the usual way.
    (The euroc preset: its street has fewer walkers close to the camera than tum-dynamic's, so the test isolates the
    rotation.)"""
    src = _handheld(7, (np.pi / 2, 0.15, 0.0), angle_amplitude_rad=(0.6, 0.2, 0.05), preset="euroc")
    t = np.arange(0.0, 12.0 + 1e-9, 0.01)
    st = src.evaluate(t)
    fade = np.clip((5.5 - t) / 1.5, 0.0, 1.0)
    fade = fade * fade * (3.0 - 2.0 * fade)  # smoothstep from 1 (t <= 4 s) to 0 (t >= 5.5 s)
    centre = np.asarray(get_preset("euroc").traj_center_m)
    p = centre + fade[:, None] * (st.p_world_m - centre)
    traj = SplineTrajectory.from_poses(np.round(t * 1e9).astype(np.int64), p, st.quat_world_body_xyzw)
    inp = synthetic_odometry_inputs("euroc", 7, 12.0, traj)
    v = _score(inp)
    assert v["ate_rmse_se3_m"] < 0.2, v
    assert v["max_jump_m"] < 0.2


@pytest.mark.parametrize("preset", ["euroc", "tum-dynamic"])
def test_default_motion_still_tracks(preset):
    """The synthetic default trajectories keep working with every robustness measure on."""
    inp = synthetic_odometry_inputs(preset, 1, 8.0)
    v = _score(inp)
    assert v["ate_rmse_se3_m"] < 0.1, v
