"""IMU synthesis from a trajectory's analytic derivatives (IMU frame = body frame).

gyro  = ω_body + b_g + n_g
accel = R_world_bodyᵀ (a_world − g_world) + b_a + n_a        (g_world = (0, 0, −9.81): ≈ +9.81 up at rest)

Discrete noise (Kalibr convention, rate f = ``noise.rate_hz``): white σ = density · √f per sample; biases are random
walks with per-step σ = random_walk / √f, starting from seeded initial biases. Stamps are integer ns.
"""
from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from genie4d_core.synth.trajectory import GRAVITY_WORLD_MPS2, KinematicState, Trajectory
from genie4d_core.types import ImuNoise, ImuSample


@dataclass(frozen=True, eq=False)
class ImuData:
    """K IMU samples plus the true biases used to make them."""

    t_ns: np.ndarray
    """(K,) int64 stamps [ns]."""
    gyro_radps: np.ndarray
    """(K, 3) measured angular rate, IMU frame [rad/s]."""
    accel_mps2: np.ndarray
    """(K, 3) measured specific force, IMU frame [m/s²]."""
    gyro_bias_radps: np.ndarray
    """(K, 3) true gyro bias at each sample [rad/s]."""
    accel_bias_mps2: np.ndarray
    """(K, 3) true accelerometer bias at each sample [m/s²]."""
    frame_id: str = "imu_link"
    """Frame of the measurements."""

    def __len__(self) -> int:
        return int(self.t_ns.shape[0])

    def sample(self, k: int) -> ImuSample:
        return ImuSample(int(self.t_ns[k]), self.gyro_radps[k].copy(), self.accel_mps2[k].copy(), self.frame_id)

    def samples(self) -> Iterator[ImuSample]:
        for k in range(len(self)):
            yield self.sample(k)


def sample_times_ns(t0_ns: int, duration_s: float, rate_hz: float) -> np.ndarray:
    """(K,) stamps t0 + round(k · 1e9 / rate) for every k with stamp offset <= duration (integer ns, no drift)."""
    duration_ns = round(duration_s * 1e9)
    n = int(np.floor(duration_ns * rate_hz / 1e9 + 1e-9)) + 1
    k = np.arange(n, dtype=np.int64)
    offs = np.rint(k.astype(np.float64) * (1e9 / rate_hz)).astype(np.int64)
    return int(t0_ns) + offs[offs <= duration_ns]


def ideal_imu(state: KinematicState, gravity_world_mps2: np.ndarray = GRAVITY_WORLD_MPS2
              ) -> tuple[np.ndarray, np.ndarray]:
    """Noiseless (gyro_radps, accel_mps2), each (T, 3), of the body frame along ``state``."""
    f_world = state.a_world_mps2 - np.asarray(gravity_world_mps2, dtype=float)
    accel = np.einsum("tji,tj->ti", state.R_world_body, f_world)  # R^T f
    return state.omega_body_radps.copy(), accel


def synthesize_imu(trajectory: Trajectory, t_ns: np.ndarray, t0_ns: int, *, noise: ImuNoise | None, seed: int,
                   gyro_bias0_radps: np.ndarray | None = None, accel_bias0_mps2: np.ndarray | None = None,
                   bias_init_std: tuple[float, float] = (0.0, 0.0),
                   gravity_world_mps2: np.ndarray = GRAVITY_WORLD_MPS2, frame_id: str = "imu_link") -> ImuData:
    """IMU samples at stamps ``t_ns`` (trajectory time t_s = (t_ns − t0_ns) · 1e-9).

    noise=None gives the noiseless signal with constant biases (zero unless given). Otherwise the initial biases are
    ``*_bias0`` when given, else drawn with std ``bias_init_std = (gyro [rad/s], accel [m/s²])`` from the seed.
    """
    t_ns = np.asarray(t_ns, dtype=np.int64)
    state = trajectory.evaluate((t_ns - int(t0_ns)).astype(np.float64) * 1e-9)
    gyro, accel = ideal_imu(state, gravity_world_mps2)
    k = len(t_ns)
    rng = np.random.default_rng([int(seed), 0x1B0])
    bg0 = rng.normal(0.0, bias_init_std[0], 3) if gyro_bias0_radps is None else np.asarray(gyro_bias0_radps, float)
    ba0 = rng.normal(0.0, bias_init_std[1], 3) if accel_bias0_mps2 is None else np.asarray(accel_bias0_mps2, float)
    if noise is None:
        bg = np.tile(bg0, (k, 1))
        ba = np.tile(ba0, (k, 1))
        return ImuData(t_ns, gyro + bg, accel + ba, bg, ba, frame_id)
    sqrt_rate = np.sqrt(float(noise.rate_hz))
    walk = rng.standard_normal((k, 6))
    walk[0] = 0.0
    bg = bg0 + np.cumsum(walk[:, :3] * (noise.gyro_random_walk / sqrt_rate), axis=0)
    ba = ba0 + np.cumsum(walk[:, 3:] * (noise.accel_random_walk / sqrt_rate), axis=0)
    white = rng.standard_normal((k, 6))
    gyro_m = gyro + bg + white[:, :3] * (noise.gyro_noise_density * sqrt_rate)
    accel_m = accel + ba + white[:, 3:] * (noise.accel_noise_density * sqrt_rate)
    return ImuData(t_ns, gyro_m, accel_m, bg, ba, frame_id)
