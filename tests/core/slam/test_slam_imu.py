"""Preintegration against GTSAM's ScenarioRunner, IMU-rate prediction, static initialisation."""
from __future__ import annotations

import gtsam
import numpy as np
import pytest

from genie4d_core.slam.imu import (
    ImuIntegrator,
    ImuPropagator,
    StaticInitConfig,
    gravity_aligned_rotation,
    is_still,
    make_preintegration_params,
    static_initialise,
)
from genie4d_core.types import ImuNoise, ImuSample


def _scenario_samples(scenario: gtsam.Scenario, params: gtsam.PreintegrationCombinedParams, duration_s: float,
                      rate_hz: float = 200.0) -> list[ImuSample]:
    runner = gtsam.ScenarioRunner(scenario, params, 1.0 / rate_hz, gtsam.imuBias.ConstantBias())
    n = int(np.rint(duration_s * rate_hz))
    return [ImuSample(int(np.rint(k / rate_hz * 1e9)), runner.measuredAngularVelocity(k / rate_hz),
                      runner.measuredSpecificForce(k / rate_hz)) for k in range(n + 1)]


@pytest.mark.parametrize("w, v", [((0.0, 0.0, 0.5), (1.0, 0.0, 0.0)), ((0.3, -0.2, 0.4), (0.5, 0.2, -0.1))])
def test_preintegration_matches_constant_twist_scenario(w, v):
    params = make_preintegration_params(ImuNoise())
    nTb0 = gtsam.Pose3(gtsam.Rot3.Ypr(0.3, -0.1, 0.2), np.array([1.0, 2.0, 3.0]))
    scenario = gtsam.ConstantTwistScenario(np.array(w), np.array(v), nTb0)
    samples = _scenario_samples(scenario, params, 1.0)
    integ = ImuIntegrator(params, gtsam.imuBias.ConstantBias(), 0)
    for s in samples:
        integ.add(s)
    integ.integrate_until(int(1e9))
    assert integ.dt_s == pytest.approx(1.0)
    pred = integ.pim.predict(scenario.navState(0.0), gtsam.imuBias.ConstantBias())
    truth = scenario.navState(1.0)
    # Zero-order hold at 200 Hz: a few mm after 1 s against the continuous scenario.
    assert np.linalg.norm(pred.position() - truth.position()) < 5e-3
    assert np.linalg.norm(pred.velocity() - truth.velocity()) < 5e-3
    dR = pred.attitude().between(truth.attitude())
    assert np.linalg.norm(gtsam.Rot3.Logmap(dR)) < 2e-3


def test_propagator_predicts_at_imu_rate_and_reanchors():
    params = make_preintegration_params(ImuNoise())
    scenario = gtsam.ConstantTwistScenario(np.array([0.0, 0.0, 0.3]), np.array([1.0, 0.0, 0.0]))
    samples = _scenario_samples(scenario, params, 1.0)
    prop = ImuPropagator(params)
    assert prop.predict() is None
    for s in samples[:11]:
        prop.add(s)
    prop.reset(scenario.navState(0.0), gtsam.imuBias.ConstantBias(), 0)
    for s in samples[11:101]:
        prop.add(s)
    nav = prop.predict(int(0.5e9))  # one IMU period past the last sample: held reading
    assert np.linalg.norm(nav.position() - scenario.navState(0.5).position()) < 5e-3
    for s in samples[101:]:
        prop.add(s)
    nav = prop.predict()
    assert np.linalg.norm(nav.position() - scenario.navState(1.0).position()) < 5e-3
    # Re-anchor in the past (an optimised keyframe at 0.5 s): buffered later samples are re-integrated.
    prop.reset(scenario.navState(0.5), gtsam.imuBias.ConstantBias(), int(0.5e9))
    nav = prop.predict(int(1e9))
    assert np.linalg.norm(nav.position() - scenario.navState(1.0).position()) < 5e-3


def _still_samples(R_world_body: np.ndarray, gyro_bias: np.ndarray, seconds: float, seed: int = 0,
                   noise: ImuNoise | None = None) -> list[ImuSample]:
    noise = noise or ImuNoise()
    rng = np.random.default_rng(seed)
    rate = noise.rate_hz
    sa, sg = noise.accel_noise_density * np.sqrt(rate), noise.gyro_noise_density * np.sqrt(rate)
    f_body = R_world_body.T @ np.array([0.0, 0.0, 9.81])
    return [ImuSample(int(k * 1e9 / rate), gyro_bias + sg * rng.normal(size=3), f_body + sa * rng.normal(size=3))
            for k in range(int(seconds * rate))]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_static_init_recovers_gravity_and_gyro_bias(seed):
    rng = np.random.default_rng(100 + seed)
    R_true = gtsam.Rot3.Expmap(rng.normal(scale=1.0, size=3)).matrix()
    bg = rng.normal(scale=0.01, size=3)
    samples = _still_samples(R_true, bg, 2.0, seed)
    init = static_initialise(samples)
    assert init is not None
    up_est = init.R_world_body.T @ np.array([0, 0, 1.0])
    up_true = R_true.T @ np.array([0, 0, 1.0])
    assert np.degrees(np.arccos(np.clip(up_est @ up_true, -1, 1))) < 1.0
    assert np.linalg.norm(init.gyro_bias_radps - bg) < 1e-3
    assert np.allclose(init.R_world_body @ init.R_world_body.T, np.eye(3), atol=1e-9)
    assert np.linalg.det(init.R_world_body) == pytest.approx(1.0)


def test_static_init_refuses_motion():
    samples = _still_samples(np.eye(3), np.zeros(3), 2.0)
    moving = [ImuSample(s.t_ns, s.gyro_radps + np.array([0, 0, 0.5 * np.sin(k / 20)]), s.accel_mps2)
              for k, s in enumerate(samples)]
    assert static_initialise(moving) is None
    assert not is_still(moving, StaticInitConfig())
    assert static_initialise(samples[:50]) is None  # window too short


def test_gravity_aligned_rotation_maps_up():
    for a in ([9.81, 0, 0], [0, 0, 9.81], [0.1, 9.8, 0.3]):
        R = gravity_aligned_rotation(np.array(a))
        assert np.allclose(R @ (np.array(a) / np.linalg.norm(a)), [0, 0, 1], atol=1e-12)
