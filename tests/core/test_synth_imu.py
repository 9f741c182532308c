"""IMU synthesis against GTSAM's ScenarioRunner (the oracle) and the Kalibr noise convention."""
from __future__ import annotations

import gtsam
import numpy as np
import pytest

from genie4d_core.synth import ConstantTwistTrajectory, ideal_imu, sample_times_ns, synthesize_imu
from genie4d_core.types import ImuNoise

CASES = [
    (np.array([0.1, -0.2, 0.3]), np.array([1.0, 0.2, -0.5])),
    (np.array([0.0, 0.0, 0.0]), np.array([0.5, 0.0, 0.0])),  # straight line
    (np.array([0.0, 0.0, 1.2]), np.array([2.0, 0.0, 0.0])),  # circle (centripetal acceleration)
    (np.array([0.8, 0.5, -0.3]), np.array([0.0, 0.0, 0.0])),  # pure rotation
]


def _noiseless_params() -> gtsam.PreintegrationParams:
    params = gtsam.PreintegrationParams.MakeSharedU(9.81)
    zero = np.zeros((3, 3))
    params.setGyroscopeCovariance(zero)
    params.setAccelerometerCovariance(zero)
    params.setIntegrationCovariance(zero)
    return params


@pytest.mark.parametrize(("w", "v"), CASES)
def test_noiseless_imu_matches_gtsam_scenario_runner(w: np.ndarray, v: np.ndarray) -> None:
    T0 = gtsam.Pose3(gtsam.Rot3.Ypr(0.3, -0.2, 0.1), gtsam.Point3(1.0, 2.0, 3.0))
    scenario = gtsam.ConstantTwistScenario(w, v, T0)
    acc_bias, gyro_bias = np.array([0.01, -0.02, 0.03]), np.array([0.001, 0.002, -0.003])
    runner = gtsam.ScenarioRunner(scenario, _noiseless_params(), 0.005, gtsam.imuBias.ConstantBias(acc_bias, gyro_bias))

    traj = ConstantTwistTrajectory(w, v, T0.matrix())
    t0_ns = 1_000_000_000
    t_ns = sample_times_ns(t0_ns, 4.0, 200.0)
    imu = synthesize_imu(traj, t_ns, t0_ns, noise=None, seed=0, gyro_bias0_radps=gyro_bias, accel_bias0_mps2=acc_bias)
    t_s = (t_ns - t0_ns) * 1e-9
    for k in range(0, len(t_ns), 37):
        t = float(t_s[k])
        np.testing.assert_allclose(imu.gyro_radps[k], runner.measuredAngularVelocity(t), atol=1e-9)
        np.testing.assert_allclose(imu.accel_mps2[k], runner.measuredSpecificForce(t), atol=1e-9)
        np.testing.assert_allclose(traj.T_world_body(t)[0], scenario.pose(t).matrix(), atol=1e-9)
        np.testing.assert_allclose(traj.v_world_mps(t)[0], scenario.velocity_n(t), atol=1e-9)
        np.testing.assert_allclose(traj.a_world_mps2(t)[0], scenario.acceleration_n(t), atol=1e-9)


def test_at_rest_accelerometer_reads_plus_g_up() -> None:
    traj = ConstantTwistTrajectory(np.zeros(3), np.zeros(3))
    gyro, accel = ideal_imu(traj.evaluate(np.array([0.0, 1.0])))
    np.testing.assert_allclose(accel, [[0.0, 0.0, 9.81]] * 2)
    np.testing.assert_allclose(gyro, 0.0)


def test_noise_and_bias_walk_follow_the_kalibr_convention() -> None:
    noise = ImuNoise(gyro_noise_density=1.6968e-04, gyro_random_walk=1.9393e-05, accel_noise_density=2.0e-3,
                     accel_random_walk=3.0e-3, rate_hz=200.0)
    traj = ConstantTwistTrajectory(np.zeros(3), np.zeros(3))
    t_ns = sample_times_ns(0, 200.0, noise.rate_hz)
    imu = synthesize_imu(traj, t_ns, 0, noise=noise, seed=7, bias_init_std=(1e-3, 1e-2))
    gyro_white = imu.gyro_radps - imu.gyro_bias_radps
    accel_white = imu.accel_mps2 - imu.accel_bias_mps2 - np.array([0.0, 0.0, 9.81])
    sq = np.sqrt(noise.rate_hz)
    np.testing.assert_allclose(gyro_white.std(axis=0), noise.gyro_noise_density * sq, rtol=0.03)
    np.testing.assert_allclose(accel_white.std(axis=0), noise.accel_noise_density * sq, rtol=0.03)
    np.testing.assert_allclose(np.diff(imu.gyro_bias_radps, axis=0).std(axis=0), noise.gyro_random_walk / sq,
                               rtol=0.03)
    np.testing.assert_allclose(np.diff(imu.accel_bias_mps2, axis=0).std(axis=0), noise.accel_random_walk / sq,
                               rtol=0.03)
    again = synthesize_imu(traj, t_ns, 0, noise=noise, seed=7, bias_init_std=(1e-3, 1e-2))
    np.testing.assert_array_equal(imu.gyro_radps, again.gyro_radps)
    other = synthesize_imu(traj, t_ns, 0, noise=noise, seed=8, bias_init_std=(1e-3, 1e-2))
    assert not np.array_equal(imu.gyro_radps, other.gyro_radps)


def test_sample_times_are_integer_ns_without_drift() -> None:
    t = sample_times_ns(1_341_846_313_592_026_000, 10.0, 30.0)
    assert len(t) == 301 and t.dtype == np.int64
    assert t[-1] - t[0] == 10_000_000_000
    assert set(np.diff(t)) <= {33_333_333, 33_333_334}
