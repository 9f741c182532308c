"""Trajectories: spline interpolation is exact at its knots, analytic derivatives match finite differences."""
from __future__ import annotations

import numpy as np
import pytest

from genie4d_core.geometry.so3_batch import log
from genie4d_core.synth import SmoothTrajectory, SplineTrajectory, Trajectory
from genie4d_core.synth.trajectory import look_mount


def _smooth() -> SmoothTrajectory:
    return SmoothTrajectory.random(3, center_m=(0.0, -3.0, 1.5), amplitude_m=(2.0, 0.8, 0.5),
                                   angle_mean_rad=(1.5, 0.1, 0.0), angle_amplitude_rad=(0.6, 0.2, 0.15),
                                   period_range_s=(2.0, 6.0), R_look_body=look_mount(np.eye(3)), still_s=0.3,
                                   ramp_s=0.7)


def _check_derivatives(traj: Trajectory, t: np.ndarray, h: float, rtol_scale: float) -> None:
    st, sp, sm = traj.evaluate(t), traj.evaluate(t + h), traj.evaluate(t - h)
    v_fd = (sp.p_world_m - sm.p_world_m) / (2 * h)
    a_fd = (sp.v_world_mps - sm.v_world_mps) / (2 * h)
    w_fd = log(np.swapaxes(sm.R_world_body, -1, -2) @ sp.R_world_body) / (2 * h)
    np.testing.assert_allclose(st.v_world_mps, v_fd, atol=rtol_scale * (1 + np.abs(v_fd).max()))
    np.testing.assert_allclose(st.a_world_mps2, a_fd, atol=rtol_scale * (1 + np.abs(a_fd).max()))
    np.testing.assert_allclose(st.omega_body_radps, w_fd, atol=rtol_scale * (1 + np.abs(w_fd).max()))


def test_smooth_trajectory_derivatives_match_finite_differences() -> None:
    traj = _smooth()
    t = np.linspace(0.05, 9.0, 57)
    _check_derivatives(traj, t, 1e-5, 1e-6)
    st = traj.evaluate(np.array([0.0, 0.2]))  # still phase: at rest
    np.testing.assert_allclose(st.v_world_mps, 0.0, atol=1e-12)
    np.testing.assert_allclose(st.omega_body_radps, 0.0, atol=1e-12)


def test_smooth_trajectory_stays_in_bounds_and_excites_the_imu() -> None:
    traj = _smooth()
    st = traj.evaluate(np.linspace(0.0, 60.0, 6001))
    assert np.all(np.abs(st.p_world_m - [0.0, -3.0, 1.5]) <= np.array([2.0, 0.8, 0.5]) + 1e-9)
    assert np.abs(st.a_world_mps2).max() > 1.0
    assert np.abs(st.omega_body_radps).max() > 0.3


@pytest.mark.parametrize("irregular", [False, True])
def test_spline_passes_through_its_poses(irregular: bool) -> None:
    src = _smooth()
    rng = np.random.default_rng(0)
    t_ns = 1_403_636_579_763_555_584 + np.arange(0, 6_000_000_000, 20_000_000, dtype=np.int64)
    if irregular:
        t_ns = t_ns + rng.integers(-4_000_000, 4_000_000, size=len(t_ns))
    st = src.evaluate((t_ns - t_ns[0]) * 1e-9)
    spline = SplineTrajectory.from_poses(t_ns, st.p_world_m, st.quat_world_body_xyzw)
    assert spline.t0_ns == int(t_ns[0])
    assert spline.duration_s == pytest.approx((t_ns[-1] - t_ns[0]) * 1e-9)
    at = spline.evaluate((t_ns - t_ns[0]) * 1e-9)
    np.testing.assert_allclose(at.p_world_m, st.p_world_m, atol=1e-12)
    np.testing.assert_allclose(at.R_world_body, st.R_world_body, atol=1e-12)
    # Between the knots it stays close to the smooth source, derivatives included (after the source's fade-in,
    # whose jerk is discontinuous at 1.0 s).
    mid = 0.5 * ((t_ns[1:] - t_ns[0]) + (t_ns[:-1] - t_ns[0])) * 1e-9
    mid = mid[(mid > 1.2) & (mid < mid[-5])]
    sm, ss = spline.evaluate(mid), src.evaluate(mid)
    assert np.abs(sm.p_world_m - ss.p_world_m).max() < 1e-4
    assert np.abs(sm.v_world_mps - ss.v_world_mps).max() < 5e-3
    assert np.abs(sm.a_world_mps2 - ss.a_world_mps2).max() < 0.1
    assert np.abs(sm.omega_body_radps - ss.omega_body_radps).max() < 5e-3


def test_spline_derivatives_match_finite_differences_and_are_continuous() -> None:
    src = _smooth()
    t_ns = np.arange(0, 4_000_000_000, 50_000_000, dtype=np.int64)
    st = src.evaluate(t_ns * 1e-9)
    spline = SplineTrajectory.from_poses(t_ns, st.p_world_m, st.quat_world_body_xyzw)
    rng = np.random.default_rng(1)
    t = np.sort(rng.uniform(0.1, 3.8, size=80))
    _check_derivatives(spline, t, 1e-6, 1e-5)
    knots = t_ns[1:-1] * 1e-9
    left, right = spline.evaluate(knots - 1e-10), spline.evaluate(knots + 1e-10)
    np.testing.assert_allclose(left.v_world_mps, right.v_world_mps, atol=1e-7)
    np.testing.assert_allclose(left.a_world_mps2, right.a_world_mps2, atol=1e-6)
    np.testing.assert_allclose(left.omega_body_radps, right.omega_body_radps, atol=1e-7)


def test_spline_from_camera_pose_samples_recovers_the_body() -> None:
    from genie4d_core.types import PoseSample

    src = _smooth()
    T_body_cam = np.eye(4)
    T_body_cam[:3, :3] = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    T_body_cam[:3, 3] = [0.1, -0.05, 0.02]
    t_ns = np.arange(0, 2_000_000_000, 100_000_000, dtype=np.int64)
    st = src.evaluate(t_ns * 1e-9)
    T_wc = st.T_world_body @ T_body_cam
    from genie4d_core.geometry.so3_batch import matrix_to_quat_xyzw

    q = matrix_to_quat_xyzw(T_wc[:, :3, :3])
    poses = [PoseSample(int(t), T_wc[k, :3, 3], q[k], "world", "camera") for k, t in enumerate(t_ns)]
    spline = SplineTrajectory.from_pose_samples(poses, T_body_child=T_body_cam)
    np.testing.assert_allclose(spline.T_world_body(t_ns * 1e-9), st.T_world_body, atol=1e-12)


def test_spline_rejects_bad_input() -> None:
    with pytest.raises(ValueError, match="increasing"):
        SplineTrajectory.from_poses([0, 0], np.zeros((2, 3)), np.tile([0, 0, 0, 1.0], (2, 1)))
    with pytest.raises(ValueError, match="n >= 2"):
        SplineTrajectory.from_poses([0], np.zeros((1, 3)), np.array([[0, 0, 0, 1.0]]))


def test_recorded_motion_is_low_passed_not_differentiated_noise() -> None:
    """Motion-capture rows: 1 mm / 2 mrad of jitter, irregular stamps with rows 0.1 ms apart and a 0.3 s gap. An
    interpolating spline turns that into tens of m/s² of accelerometer signal; the recorded-motion spline keeps the
    motion (millimetres) and the accelerometer within 1 m/s² RMS of the true one (the jitter alone gives hundreds)."""
    from genie4d_core.geometry.so3_batch import exp as so3_exp

    src = _smooth()
    rng = np.random.default_rng(1)
    t_s = np.arange(0.0, 8.0, 0.01) + rng.uniform(-0.003, 0.003, 800)
    t_s[100::97] = t_s[99::97][: len(t_s[100::97])] + 1e-4  # near-duplicate stamps
    keep = ~((t_s > 4.0) & (t_s < 4.3))
    t_s = np.sort(t_s[keep])
    t_s = t_s[np.r_[True, np.diff(t_s) > 0]]
    st = src.evaluate(t_s)
    p = st.p_world_m + rng.normal(0.0, 0.001, st.p_world_m.shape)
    R = st.R_world_body @ so3_exp(rng.normal(0.0, 0.002, (len(t_s), 3)))
    from genie4d_core.geometry.so3_batch import matrix_to_quat_xyzw

    t_ns = 10**18 + np.round(t_s * 1e9).astype(np.int64)
    q = matrix_to_quat_xyzw(R)
    exact = SplineTrajectory.from_recorded(t_ns, p, q, smoothing_s=0.0)
    smooth = SplineTrajectory.from_recorded(t_ns, p, q)
    assert smooth.t0_ns == exact.t0_ns == int(t_ns[0])
    np.testing.assert_allclose(exact.evaluate(t_s - t_s[0]).p_world_m, p, atol=1e-9)  # 0 keeps the rows
    tq = np.linspace(1.5, 7.5, 301)  # away from the ends (the filter holds the end values) and from the gap
    tq = tq[(tq < 3.9) | (tq > 4.4)]
    truth, got, raw = src.evaluate(tq), smooth.evaluate(tq - t_s[0]), exact.evaluate(tq - t_s[0])
    assert np.abs(got.p_world_m - truth.p_world_m).max() < 0.004
    assert np.abs(log(np.swapaxes(got.R_world_body, -1, -2) @ truth.R_world_body)).max() < 0.01
    err_smooth = np.sqrt(np.mean((got.a_world_mps2 - truth.a_world_mps2) ** 2))
    err_raw = np.sqrt(np.mean((raw.a_world_mps2 - truth.a_world_mps2) ** 2))
    assert err_raw > 50.0 and err_smooth < 1.0, (err_raw, err_smooth)
    assert np.sqrt(np.mean((got.omega_body_radps - truth.omega_body_radps) ** 2)) < 0.1


def test_a_recorded_camera_motion_is_rendered_from_the_recorded_camera(tmp_path) -> None:
    """A TUM file holds camera poses: with ``camera_of`` the rendered camera (body · T_body_cam) takes the file's
    poses, for presets whose cameras are mounted differently (the phone's looks along its IMU's -z); without it the
    poses are the body's, and the camera looks elsewhere."""
    from genie4d_core.geometry.so3_batch import exp as so3_exp
    from genie4d_core.geometry.so3_batch import matrix_to_quat_xyzw
    from genie4d_core.synth.presets import get_preset
    from genie4d_core.synth.recorded import camera_to_body_poses, recorded_trajectory

    rng = np.random.default_rng(3)
    t_s = np.arange(0.0, 6.0, 0.02)
    p = np.stack([0.3 * np.sin(t_s), 0.2 * np.cos(0.7 * t_s), 1.5 + 0.05 * np.sin(2 * t_s)], axis=1)
    R_look_down = np.array([[0.0, -0.6, 0.8], [-1.0, 0.0, 0.0], [0.0, -0.8, -0.6]])  # optical axis 37 deg down
    R = R_look_down @ so3_exp(0.1 * np.stack([np.sin(t_s), np.cos(1.3 * t_s), rng.normal(0, 0.01, len(t_s))], 1))
    q = matrix_to_quat_xyzw(R)
    path = tmp_path / "cam.txt"
    path.write_text("".join(f"{1.0e9 + t:.4f} {x:.6f} {y:.6f} {z:.6f} {a:.8f} {b:.8f} {c:.8f} {d:.8f}\n"
                            for t, (x, y, z), (a, b, c, d) in zip(t_s, p, q, strict=True)))
    for preset in ("phone", "tum-dynamic"):
        T_bc = get_preset(preset).T_body_cam
        pb, qb = camera_to_body_poses(p, q, T_bc)
        back_p, back_q = camera_to_body_poses(pb, qb, np.linalg.inv(T_bc))  # the inverse mount undoes it
        np.testing.assert_allclose(back_p, p, atol=1e-9)
        np.testing.assert_allclose(np.abs(np.sum(back_q * q, axis=1)), 1.0, atol=1e-9)
        traj = recorded_trajectory(path, camera_of=preset, smoothing_s=0.0)
        tq = np.array([1.0, 2.5, 4.0])
        T_wc = traj.T_world_body(tq) @ T_bc
        k = np.searchsorted(t_s, tq)
        np.testing.assert_allclose(T_wc[:, :3, 3], p[k], atol=1e-6)
        assert np.abs(log(np.swapaxes(T_wc[:, :3, :3], -1, -2) @ R[k])).max() < 1e-6
        body = recorded_trajectory(path, smoothing_s=0.0).T_world_body(tq) @ T_bc
        assert np.abs(log(np.swapaxes(body[:, :3, :3], -1, -2) @ R[k])).max() > 0.5  # the old reading: elsewhere


def test_recorded_trajectory_from_a_later_start_is_the_same_motion_placed_the_same(tmp_path) -> None:
    """start_s begins later in the file; with placement, the later window is placed as the whole file is (a later
    run through the same places), not re-centred on its own; a start outside the file is refused."""
    from genie4d_core.errors import ConfigError
    from genie4d_core.synth.recorded import recorded_trajectory

    t_s = np.arange(0.0, 20.0, 0.01)
    p = np.stack([np.sin(0.3 * t_s) * 2, 0.5 * t_s, 1.0 + 0.1 * np.cos(t_s)], axis=1)
    path = tmp_path / "traj.txt"
    path.write_text("".join(f"{1.0e9 + t:.4f} {x:.6f} {y:.6f} {z:.6f} 0 0 0 1\n" for t, (x, y, z) in zip(t_s, p,
                                                                                                      strict=True)))
    whole = recorded_trajectory(path, place_in_preset="euroc", smoothing_s=0.0)
    later = recorded_trajectory(path, place_in_preset="euroc", smoothing_s=0.0, start_s=8.0)
    assert later.duration_s == pytest.approx(whole.duration_s - 8.0, abs=0.02)
    assert later.t0_ns == pytest.approx(whole.t0_ns + 8e9, abs=1e7)
    tq = np.array([0.5, 3.0, 7.0])
    np.testing.assert_allclose(later.T_world_body(tq)[:, :3, 3], whole.T_world_body(tq + 8.0)[:, :3, 3], atol=1e-4)
    with pytest.raises(ConfigError, match="outside the file"):
        recorded_trajectory(path, start_s=25.0)


def test_circuit_laps_the_street_from_rest_to_rest() -> None:
    """The circuit: still at the start, laps of the stadium path at the cruise speed, back at rest where it began;
    the camera (mounted as the preset's) looks outward and level-ish; accelerations a hand or a robot makes; the
    ``circuit`` name reaches it through --trajectory's parser, a start offset is refused."""
    from genie4d_core.errors import ConfigError
    from genie4d_core.synth.circuit import CircuitConfig, circuit_trajectory
    from genie4d_core.synth.presets import get_preset
    from genie4d_core.synth.recorded import named_or_recorded_trajectory

    cfg = CircuitConfig(laps=2)
    T_bc = get_preset("euroc").T_body_cam
    traj = circuit_trajectory(T_bc, cfg)
    t = np.arange(0.0, traj.duration_s, 0.05)
    st = traj.evaluate(t)
    speed = np.linalg.norm(st.v_world_mps, axis=1)
    assert speed[t < cfg.still_s - 0.5].max() < 1e-3 and speed[-5:].max() < 1e-2  # at rest at both ends
    assert abs(np.median(speed[speed > 0.5]) - cfg.speed_mps) < 0.05
    path = np.sum(np.linalg.norm(np.diff(st.p_world_m, axis=0), axis=1))
    assert abs(path - cfg.laps * cfg.perimeter_m) < 0.01 * cfg.laps * cfg.perimeter_m
    assert np.linalg.norm(st.p_world_m[-1] - st.p_world_m[0]) < 0.05
    assert np.abs(st.p_world_m[:, 1]).max() < cfg.radius_m + 0.1 and np.abs(st.p_world_m[:, 0]).max() < 27.0
    look = (st.T_world_body @ T_bc)[:, :3, 2]  # the camera's optical axis in the world
    radial = st.p_world_m[:, :2] - np.column_stack([np.clip(st.p_world_m[:, 0], -cfg.half_length_m,
                                                            cfg.half_length_m), np.zeros(len(t))])
    radial /= np.linalg.norm(radial, axis=1, keepdims=True)
    assert np.min(np.sum(look[:, :2] * radial, axis=1) / np.linalg.norm(look[:, :2], axis=1)) > 0.95  # outward
    assert np.all(np.abs(look[:, 2] + np.sin(np.radians(cfg.pitch_down_deg))) < 0.02)  # 10 deg down
    assert np.abs(st.a_world_mps2).max() < 2.0 and np.abs(st.omega_body_radps).max() < 1.0
    assert named_or_recorded_trajectory("circuit", "euroc", False).duration_s > 280.0  # three laps: ~5 min
    with pytest.raises(ConfigError, match="not to the circuit"):
        named_or_recorded_trajectory("circuit", "euroc", False, start_s=5.0)
