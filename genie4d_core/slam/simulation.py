"""A minimal landmark world for back-end tests and benchmarks that need no images: an analytic body trajectory
(optionally still for the first seconds), IMU synthesised from it with white noise and constant biases, and
perfectly associated projections of random 3D points (feature tracks in normalised coordinates).

This is not the renderer (``genie4d_core.synth``); it exercises the estimator in isolation, fast.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from genie4d_core.geometry.so3 import so3_exp, so3_log
from genie4d_core.types import CameraModel, GroundTruthState, ImuNoise, ImuSample

EUROC_T_BODY_CAM = np.array([
    [0.0148655429818, -0.999880929698, 0.00414029679422, -0.0216401454975],
    [0.999557249008, 0.0149672133247, 0.025715529948, -0.064676986768],
    [-0.0257744366974, 0.00375618835797, 0.999660727178, 0.00981073058949],
    [0.0, 0.0, 0.0, 1.0]])
"""EuRoC cam0 → body (IMU) extrinsic."""

GRAVITY_WORLD = np.array([0.0, 0.0, -9.81])


def euroc_like_camera(distorted: bool = False) -> CameraModel:
    return CameraModel("cam0", 752, 480, 458.654, 457.296, 367.215, 248.375,
                       "radtan" if distorted else "none",
                       (-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05) if distorted else (),
                       EUROC_T_BODY_CAM.copy())


@dataclass(frozen=True)
class LandmarkWorldConfig:
    """Trajectory, sensor and world settings of the landmark simulation."""

    duration_s: float = 10.0
    """Sequence length [s]."""
    still_s: float = 1.5
    """Initial still period [s] (0 for a moving start)."""
    imu_rate_hz: float = 200.0
    """IMU rate [Hz]."""
    camera_rate_hz: float = 20.0
    """Camera rate [Hz]."""
    amplitude_m: tuple[float, float, float] = (1.5, 1.0, 0.4)
    """Position oscillation amplitudes per world axis [m]."""
    omega_radps: tuple[float, float, float] = (0.9, 1.3, 1.7)
    """Position oscillation angular frequencies [rad/s]."""
    yaw_amplitude_rad: float = 0.6
    """Yaw oscillation amplitude [rad]."""
    tilt_amplitude_rad: float = 0.1
    """Roll / pitch oscillation amplitude [rad]."""
    n_landmarks: int = 600
    """Points on a shell around the trajectory."""
    shell_radius_m: tuple[float, float] = (3.0, 8.0)
    """Landmark distance range from the origin [m]."""
    pixel_sigma_px: float = 0.5
    """Projection noise [px]."""
    max_tracks: int = 120
    """Most observations per frame (the nearest to the image centre are dropped last)."""
    accel_bias_mps2: tuple[float, float, float] = (0.05, -0.03, 0.04)
    """True constant accelerometer bias [m/s²]."""
    gyro_bias_radps: tuple[float, float, float] = (0.002, -0.003, 0.001)
    """True constant gyro bias [rad/s]."""
    imu_noise: ImuNoise = field(default_factory=ImuNoise)
    """White-noise densities of the synthesised IMU (random walks are not simulated: biases are constant)."""
    seed: int = 0
    """Random seed."""


class LandmarkWorld:
    """Deterministic world: ``imu()``, ``tracks()`` (list of (t_ns, ids, norm)), ``states()`` ground truth."""

    def __init__(self, config: LandmarkWorldConfig | None = None, camera: CameraModel | None = None) -> None:
        self.config = cfg = config or LandmarkWorldConfig()
        self.camera = camera or euroc_like_camera()
        self.imu_noise = cfg.imu_noise
        rng = np.random.default_rng(cfg.seed)
        d = rng.normal(size=(cfg.n_landmarks, 3))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        r = rng.uniform(*cfg.shell_radius_m, size=(cfg.n_landmarks, 1))
        self.points_world = d * r
        self._rng = rng
        # Base orientation as a parked EuRoC MAV: body x up, body z (the camera axis) horizontal along world x.
        self.R0 = np.array([[0.0, 0.0, 1.0], [0.0, -1.0, 0.0], [1.0, 0.0, 0.0]])

    # --- trajectory ----------------------------------------------------------------------------------------------
    def _tau(self, t: np.ndarray) -> np.ndarray:
        return np.maximum(np.asarray(t, float) - self.config.still_s, 0.0)

    def position(self, t: np.ndarray) -> np.ndarray:
        cfg = self.config
        tau = self._tau(t)[..., None]
        a, w = np.array(cfg.amplitude_m), np.array(cfg.omega_radps)
        return a * (1.0 - np.cos(w * tau))

    def velocity(self, t: np.ndarray) -> np.ndarray:
        cfg = self.config
        tau = self._tau(t)[..., None]
        a, w = np.array(cfg.amplitude_m), np.array(cfg.omega_radps)
        return a * w * np.sin(w * tau)

    def acceleration(self, t: np.ndarray) -> np.ndarray:
        cfg = self.config
        tau = self._tau(t)[..., None]
        a, w = np.array(cfg.amplitude_m), np.array(cfg.omega_radps)
        moving = (np.asarray(t, float)[..., None] > cfg.still_s)
        return np.where(moving, a * w * w * np.cos(w * tau), 0.0)

    def rotation(self, t: float) -> np.ndarray:
        cfg = self.config
        tau = float(self._tau(np.array(t)))
        yaw = cfg.yaw_amplitude_rad * (1.0 - np.cos(0.7 * tau))
        pitch = cfg.tilt_amplitude_rad * (1.0 - np.cos(1.1 * tau))
        roll = cfg.tilt_amplitude_rad * (1.0 - np.cos(1.5 * tau))
        return so3_exp(np.array([0, 0, yaw])) @ so3_exp(np.array([0, pitch, 0])) @ so3_exp(
            np.array([roll, 0, 0])) @ self.R0

    def omega_body(self, t: float) -> np.ndarray:
        h = 1e-5
        return so3_log(self.rotation(t - h).T @ self.rotation(t + h)) / (2 * h)

    # --- sensors -------------------------------------------------------------------------------------------------
    def imu(self) -> list[ImuSample]:
        cfg = self.config
        n = int(cfg.duration_s * cfg.imu_rate_hz) + 1
        ts = np.arange(n) / cfg.imu_rate_hz
        acc_w = self.acceleration(ts)
        sg = cfg.imu_noise.gyro_noise_density * np.sqrt(cfg.imu_rate_hz)
        sa = cfg.imu_noise.accel_noise_density * np.sqrt(cfg.imu_rate_hz)
        rng = np.random.default_rng(cfg.seed + 1)
        out = []
        for i, t in enumerate(ts):
            R = self.rotation(t)
            f = R.T @ (acc_w[i] - GRAVITY_WORLD) + np.array(cfg.accel_bias_mps2) + sa * rng.normal(size=3)
            w = self.omega_body(t) + np.array(cfg.gyro_bias_radps) + sg * rng.normal(size=3)
            out.append(ImuSample(int(np.rint(t * 1e9)), w, f))
        return out

    def T_world_body(self, t: float) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3] = self.rotation(t)
        T[:3, 3] = self.position(np.array(t))
        return T

    def tracks(self) -> list[tuple[int, np.ndarray, np.ndarray]]:
        cfg = self.config
        cam = self.camera
        n = int(cfg.duration_s * cfg.camera_rate_hz) + 1
        rng = np.random.default_rng(cfg.seed + 2)
        out = []
        for i in range(n):
            t = i / cfg.camera_rate_hz
            T_wc = self.T_world_body(t) @ cam.T_body_cam
            pc = (self.points_world - T_wc[:3, 3]) @ T_wc[:3, :3]
            ok = pc[:, 2] > 0.3
            nrm = pc[:, :2] / np.where(ok, pc[:, 2], 1.0)[:, None]
            u = cam.fx * nrm[:, 0] + cam.cx
            v = cam.fy * nrm[:, 1] + cam.cy
            ok &= (u > 5) & (u < cam.width - 5) & (v > 5) & (v < cam.height - 5)
            ids = np.flatnonzero(ok)
            if len(ids) > cfg.max_tracks:
                ids = ids[:cfg.max_tracks]  # stable choice keeps tracks alive
            noise = rng.normal(scale=cfg.pixel_sigma_px, size=(len(ids), 2)) / np.array([cam.fx, cam.fy])
            out.append((int(np.rint(t * 1e9)), ids.astype(np.int64), nrm[ids] + noise))
        return out

    def states(self, rate_hz: float = 200.0) -> list[GroundTruthState]:
        cfg = self.config
        n = int(cfg.duration_s * rate_hz) + 1
        from genie4d_core.geometry.so3 import matrix_to_quat_xyzw, quat_xyzw_to_wxyz
        out = []
        for i in range(n):
            t = i / rate_hz
            q = quat_xyzw_to_wxyz(matrix_to_quat_xyzw(self.rotation(t)))
            out.append(GroundTruthState(int(np.rint(t * 1e9)), self.position(np.array(t)), q,
                                        self.velocity(np.array(t)), np.array(cfg.gyro_bias_radps),
                                        np.array(cfg.accel_bias_mps2)))
        return out
