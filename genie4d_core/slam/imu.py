"""IMU side of the VIO: GTSAM combined preintegration, IMU-rate state propagation, static initialisation.

Frames: world z up with gravity ``(0, 0, -g)``; body = IMU frame. GTSAM's ``NavState`` holds ``T_world_body`` and
``v_world_mps``; ``imuBias.ConstantBias`` holds (accel_bias_mps2, gyro_bias_radps) in that order.
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import gtsam
import numpy as np

from genie4d_core.types import ImuNoise, ImuSample

GRAVITY_MPS2 = 9.81
"""Gravity magnitude used by the preintegration (EuRoC / synth convention)."""


@dataclass(frozen=True)
class ImuConfig:
    """Preintegration settings beyond the sensor's noise densities."""

    gravity_mps2: float = GRAVITY_MPS2
    """Magnitude of gravity along world -z [m/s²]."""
    noise_inflation: float = 1.0
    """Factor on all four noise densities (real sensors vibrate more than their datasheet says)."""
    integration_sigma: float = 1e-4
    """Continuous-time integration uncertainty of position from velocity [m/s/√Hz] (GTSAM's integrationCovariance)."""
    max_dt_s: float = 0.05
    """Longest interval one sample is integrated over; a longer gap is integrated in steps of this size with the
    last reading held (the covariance grows accordingly instead of one huge, unmodelled step)."""
    max_gap_s: float = 0.1
    """An interval without readings longer than this (an IMU dropout) makes the held-reading preintegration across
    it untrustworthy: the estimator then replaces that keyframe's IMU factor by loose velocity and bias continuity
    and leaves the pose to the visual factors."""


def make_preintegration_params(noise: ImuNoise, config: ImuConfig | None = None) -> gtsam.PreintegrationCombinedParams:
    """GTSAM combined-IMU parameters with world z up. GTSAM expects continuous-time covariances: density² · I."""
    cfg = config or ImuConfig()
    p = gtsam.PreintegrationCombinedParams.MakeSharedU(cfg.gravity_mps2)
    k2 = cfg.noise_inflation**2
    eye = np.eye(3)
    p.setGyroscopeCovariance(k2 * noise.gyro_noise_density**2 * eye)
    p.setAccelerometerCovariance(k2 * noise.accel_noise_density**2 * eye)
    p.setBiasOmegaCovariance(k2 * noise.gyro_random_walk**2 * eye)
    p.setBiasAccCovariance(k2 * noise.accel_random_walk**2 * eye)
    p.setIntegrationCovariance(cfg.integration_sigma**2 * eye)
    return p


def bias_from_arrays(accel_bias_mps2: np.ndarray, gyro_bias_radps: np.ndarray) -> gtsam.imuBias.ConstantBias:
    return gtsam.imuBias.ConstantBias(np.asarray(accel_bias_mps2, float), np.asarray(gyro_bias_radps, float))


class ImuIntegrator:
    """Accumulates IMU samples between two stamps into a ``PreintegratedCombinedMeasurements``.

    Each reading is held constant until the next one (zero-order hold). ``integrate_until(t_ns)`` closes the interval
    exactly at ``t_ns`` (a camera stamp) using the last reading, so factors span keyframe stamps precisely.
    """

    def __init__(self, params: gtsam.PreintegrationCombinedParams, bias: gtsam.imuBias.ConstantBias,
                 start_t_ns: int, last_sample: ImuSample | None = None, max_dt_s: float = 0.05) -> None:
        self.pim = gtsam.PreintegratedCombinedMeasurements(params, bias)
        self.start_t_ns = int(start_t_ns)
        self.t_ns = int(start_t_ns)
        self.max_dt_s = max_dt_s
        self.max_hold_s = 0.0  # longest interval integrated on one held reading (an IMU dropout shows here)
        self._last: ImuSample | None = last_sample

    @property
    def last_sample(self) -> ImuSample | None:
        return self._last

    def _integrate_held(self, until_ns: int) -> None:
        if self._last is None or until_ns <= self.t_ns:
            self.t_ns = max(self.t_ns, until_ns)
            return
        dt_total = (until_ns - self.t_ns) * 1e-9
        self.max_hold_s = max(self.max_hold_s, dt_total)
        steps = max(1, int(np.ceil(dt_total / self.max_dt_s - 1e-9)))
        dt = dt_total / steps
        for _ in range(steps):
            self.pim.integrateMeasurement(self._last.accel_mps2, self._last.gyro_radps, dt)
        self.t_ns = until_ns

    def add(self, sample: ImuSample) -> None:
        """Integrate the held reading up to ``sample.t_ns``, then hold ``sample``."""
        self._integrate_held(sample.t_ns)
        self._last = sample

    def integrate_until(self, t_ns: int) -> None:
        self._integrate_held(int(t_ns))

    @property
    def dt_s(self) -> float:
        return (self.t_ns - self.start_t_ns) * 1e-9


class ImuPropagator:
    """IMU-rate prediction of the latest state: anchored at an optimised (NavState, bias) at ``anchor_t_ns``,
    integrates every sample after it so a pose can be published at IMU rate between camera frames."""

    def __init__(self, params: gtsam.PreintegrationCombinedParams, max_dt_s: float = 0.05) -> None:
        self.params = params
        self.max_dt_s = max_dt_s
        self.anchor: gtsam.NavState | None = None
        self.bias = gtsam.imuBias.ConstantBias()
        self._integrator: ImuIntegrator | None = None
        self._buffer: list[ImuSample] = []  # samples after the anchor (for re-anchoring in the past)
        self._held_at_anchor: ImuSample | None = None  # the reading in force at the anchor

    def reset(self, state: gtsam.NavState, bias: gtsam.imuBias.ConstantBias, t_ns: int,
              held_sample: ImuSample | None = None) -> None:
        """Re-anchor at an optimised state and re-integrate the buffered samples that came after ``t_ns``."""
        self.anchor, self.bias = state, bias
        later = [s for s in self._buffer if s.t_ns > t_ns]
        earlier = [s for s in self._buffer if s.t_ns <= t_ns]
        held = earlier[-1] if earlier else held_sample
        self._held_at_anchor = held
        self._integrator = ImuIntegrator(self.params, bias, t_ns, held, self.max_dt_s)
        self._buffer = later
        for s in later:
            self._integrator.add(s)

    def add(self, sample: ImuSample) -> None:
        if self._buffer and sample.t_ns <= self._buffer[-1].t_ns:
            return  # replayed (initialisation) or stale sample: already buffered
        self._buffer.append(sample)
        if len(self._buffer) > 4000:  # ~20 s at 200 Hz without a re-anchor: keep memory bounded
            self._buffer = self._buffer[-2000:]
        if self._integrator is not None:
            self._integrator.add(sample)

    def predict(self, t_ns: int | None = None) -> gtsam.NavState | None:
        """State at ``t_ns`` (default: the last IMU stamp; a later stamp extrapolates with the held reading, an
        earlier one — an image older than IMU already received — is integrated from the anchor up to it; one at or
        before the anchor returns the anchor); None before the first anchor."""
        if self.anchor is None or self._integrator is None:
            return None
        if t_ns is not None and t_ns > self._integrator.t_ns:
            self._integrator.integrate_until(t_ns)
        elif t_ns is not None and t_ns < self._integrator.t_ns:
            start = self._integrator.start_t_ns
            if t_ns <= start:
                return self.anchor
            past = ImuIntegrator(self.params, self.bias, start, self._held_at_anchor, self.max_dt_s)
            for s in self._buffer:
                if s.t_ns > t_ns:
                    break
                past.add(s)
            past.integrate_until(t_ns)
            return past.pim.predict(self.anchor, self.bias)
        return self._integrator.pim.predict(self.anchor, self.bias)

    @property
    def t_ns(self) -> int | None:
        return None if self._integrator is None else self._integrator.t_ns


# --- static initialisation -----------------------------------------------------------------------------------------
@dataclass(frozen=True)
class StaticInitConfig:
    """When a window of IMU samples counts as "still" and how long it must be."""

    window_s: float = 1.0
    """Length of the still window used for the averages [s]."""
    max_accel_std_mps2: float = 0.6
    """Largest per-axis standard deviation of the specific force in a still window [m/s²] (rotor vibration on a
    parked MAV reaches a few tenths)."""
    max_gyro_std_radps: float = 0.05
    """Largest per-axis standard deviation of the angular rate in a still window [rad/s]."""
    max_gravity_error_mps2: float = 0.5
    """Largest | |mean accel| - g | in a still window [m/s²]."""
    max_gyro_mean_radps: float = 0.1
    """Largest |mean angular rate| in a still window [rad/s] (a gyro bias stays far below; a steady turn, whose
    rate varies little, would otherwise pass as still and be taken for the bias)."""


@dataclass(frozen=True)
class StaticInit:
    """Result of a static initialisation."""

    R_world_body: np.ndarray
    """(3, 3) orientation with world z up (yaw chosen so that the body x axis projects on world x)."""
    gyro_bias_radps: np.ndarray
    """(3,) mean angular rate over the still window."""
    accel_mean_mps2: np.ndarray
    """(3,) mean specific force in the body frame."""
    t_ns: int
    """Stamp of the last sample of the window (the state's stamp)."""
    samples: int


def gravity_aligned_rotation(accel_body_mps2: np.ndarray) -> np.ndarray:
    """R_world_body that maps the measured specific force (pointing up at rest) onto world +z, with zero yaw
    in the sense that the body x axis (or y when x is near vertical) projects onto the world x-z half plane."""
    up_body = np.asarray(accel_body_mps2, float)
    up_body = up_body / np.linalg.norm(up_body)
    ref = np.array([1.0, 0.0, 0.0]) if abs(up_body[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x_body = ref - up_body * (ref @ up_body)
    x_body /= np.linalg.norm(x_body)
    y_body = np.cross(up_body, x_body)
    # Rows: the world axes expressed in the body frame.
    return np.stack([x_body, y_body, up_body])


def is_still(samples: Sequence[ImuSample], config: StaticInitConfig | None = None,
             gravity_mps2: float = GRAVITY_MPS2) -> bool:
    cfg = config or StaticInitConfig()
    if len(samples) < 5:
        return False
    acc = np.array([s.accel_mps2 for s in samples])
    gyr = np.array([s.gyro_radps for s in samples])
    return bool(acc.std(axis=0).max() <= cfg.max_accel_std_mps2 and gyr.std(axis=0).max() <= cfg.max_gyro_std_radps
                and np.linalg.norm(gyr.mean(axis=0)) <= cfg.max_gyro_mean_radps
                and abs(np.linalg.norm(acc.mean(axis=0)) - gravity_mps2) <= cfg.max_gravity_error_mps2)


def static_initialise(samples: Sequence[ImuSample], config: StaticInitConfig | None = None,
                      gravity_mps2: float = GRAVITY_MPS2) -> StaticInit | None:
    """Gravity direction and gyro bias from the last ``window_s`` of ``samples`` if they are still, else None.

    The accelerometer bias is not separable from tilt at rest; it is left to the estimator (prior at zero)."""
    cfg = config or StaticInitConfig()
    if not samples:
        return None
    t_end = samples[-1].t_ns
    window = [s for s in samples if s.t_ns >= t_end - int(cfg.window_s * 1e9)]
    if (window[-1].t_ns - window[0].t_ns) < 0.8 * cfg.window_s * 1e9 or not is_still(window, cfg, gravity_mps2):
        return None
    acc = np.mean([s.accel_mps2 for s in window], axis=0)
    gyr = np.mean([s.gyro_radps for s in window], axis=0)
    return StaticInit(gravity_aligned_rotation(acc), gyr, acc, t_end, len(window))
