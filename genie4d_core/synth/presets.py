"""Sensor presets for synthetic sequences: ``euroc`` (MAV, mono), ``tum-dynamic`` (hand-held RGB-D, many movers),
``phone`` (hand-held phone, fast IMU).

Every preset is a frozen :class:`SynthPreset`; change fields with ``dataclasses.replace`` or ``generate(**overrides)``.
Camera intrinsics are in pixels for the full-resolution image (``resolution_scale`` scales them); distortion is
radial-tangential (OpenCV k1 k2 p1 p2) and used only when ``distort`` is on; ``T_body_cam_rows`` is the pose of the
camera optical frame (x right, y down, z forward) in the body = IMU frame, row-major (EuRoC ``T_BS``).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np

from genie4d_core.errors import ConfigError
from genie4d_core.geometry.so3 import so3_exp
from genie4d_core.types import CameraModel, ImuNoise

Rows4x4 = tuple[tuple[float, float, float, float], ...]


def _rows(R: np.ndarray, t: tuple[float, float, float]) -> Rows4x4:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return tuple(tuple(float(round(x, 12)) for x in row) for row in T)  # type: ignore[return-value]


@dataclass(frozen=True)
class SynthPreset:
    """Everything that differs between synthetic sensor setups. Units and frames are in the names."""

    name: str
    """Preset name (key of ``PRESETS``)."""
    image_sensor: str
    """Sensor name of the colour / mono image stream (``cam0`` for EuRoC-like, ``rgb`` otherwise)."""
    encoding: str
    """Image encoding: ``mono8`` or ``rgb8``."""
    width: int
    """Image width [px] at resolution_scale 1."""
    height: int
    """Image height [px] at resolution_scale 1."""
    fx: float
    """Focal length x [px]."""
    fy: float
    """Focal length y [px]."""
    cx: float
    """Principal point x [px] (pixel centres at integer coordinates, OpenCV convention)."""
    cy: float
    """Principal point y [px]."""
    distortion_radtan: tuple[float, ...]
    """Radial-tangential coefficients k1 k2 p1 p2 of the lens (applied only when ``distort``)."""
    frame_rate_hz: float
    """Camera frame rate [Hz]."""
    T_body_cam_rows: Rows4x4
    """(4, 4) row-major pose of the camera optical frame in the body (IMU) frame."""
    imu_noise: ImuNoise
    """Continuous-time IMU noise densities and the IMU rate (``imu_noise.rate_hz``)."""
    t0_ns: int
    """Stamp [ns] of the first sample (a realistic epoch, so that stamps look like the real dataset's)."""
    gyro_bias_init_std_radps: float = 2.0e-3
    """Std. dev. of the initial gyro bias drawn per axis [rad/s]."""
    accel_bias_init_std_mps2: float = 2.0e-2
    """Std. dev. of the initial accelerometer bias drawn per axis [m/s²]."""
    depth_is_sensor: bool = False
    """True when the preset's device has a depth camera (TUM: registered 32FC1 depth is sensor data, not only GT)."""
    distort: bool = False
    """Render through the radtan lens model (images, depth and labels as the distorted camera sees them)."""
    distortion_method: str = "rays"
    """``rays``: cast one ray per distorted pixel (exact); ``remap``: render a wider pinhole canvas, then cv2.remap
    (linear for the image, nearest for depth / labels / instances)."""
    exposure_variation: float = 0.0
    """Relative amplitude of slow auto-exposure gain changes (0 = constant exposure)."""
    motion_blur: bool = False
    """Blur each image along the image motion during ``exposure_time_s``."""
    exposure_time_s: float = 0.005
    """Exposure time used by motion blur [s]."""
    noise_sigma_dn: float = 0.0
    """Std. dev. of additive Gaussian sensor noise [digital numbers, 0..255 scale]."""
    resolution_scale: float = 1.0
    """Scale of image size and intrinsics (e.g. 0.5 for fast tests)."""
    traj_center_m: tuple[float, float, float] = (0.0, -3.0, 1.5)
    """Mean body position of the default SmoothTrajectory [m] (on the road, facing the north façade)."""
    traj_amplitude_m: tuple[float, float, float] = (2.0, 0.6, 0.4)
    """Bound of the position excursion per world axis [m]."""
    traj_angle_mean_rad: tuple[float, float, float] = (math.pi / 2, 0.1, 0.0)
    """Mean (yaw, pitch, roll) of the viewing direction [rad] (yaw π/2 = looking at the north façade, +y)."""
    traj_angle_amplitude_rad: tuple[float, float, float] = (0.5, 0.15, 0.1)
    """Bound of the (yaw, pitch, roll) oscillation [rad]."""
    traj_period_range_s: tuple[float, float] = (3.0, 12.0)
    """Range of the sinusoid periods [s]."""
    traj_still_s: float = 0.0
    """Seconds at rest at the start (helps static IMU initialisation)."""
    traj_ramp_s: float = 1.0
    """Seconds over which the motion fades in after the still phase."""
    n_cyclists: int = 1
    """Number of rigid movers (cyclist-sized)."""
    n_walkers: int = 1
    """Number of articulated walkers (swinging arms and legs)."""
    n_static_track_points: int = 600
    """Ground-truth 3D track points sampled on the static scene."""
    n_track_points_per_object: int = 48
    """Ground-truth 3D track points sampled on each dynamic object."""
    near_m: float = 0.05
    """Near clipping distance of the renderer [m]."""

    @property
    def T_body_cam(self) -> np.ndarray:
        """(4, 4) pose of the camera optical frame in the body frame."""
        return np.array(self.T_body_cam_rows, dtype=float)

    @property
    def imu_rate_hz(self) -> float:
        """IMU sample rate [Hz]."""
        return float(self.imu_noise.rate_hz)

    @property
    def image_size(self) -> tuple[int, int]:
        """(width, height) [px] after resolution_scale."""
        return (max(8, round(self.width * self.resolution_scale)),
                max(8, round(self.height * self.resolution_scale)))

    def camera_model(self) -> CameraModel:
        """The rendered camera: intrinsics scaled by resolution_scale; radtan only when ``distort`` is on."""
        w, h = self.image_size
        sx, sy = w / self.width, h / self.height
        # Scale about the pixel-centre origin so that (cx + 0.5) scales with the image edges.
        return CameraModel(
            name=self.image_sensor, width=w, height=h, fx=self.fx * sx, fy=self.fy * sy,
            cx=(self.cx + 0.5) * sx - 0.5, cy=(self.cy + 0.5) * sy - 0.5,
            distortion_model="radtan" if self.distort else "none",
            distortion=tuple(self.distortion_radtan) if self.distort else (),
            T_body_cam=self.T_body_cam,
        )

    def validate(self) -> None:
        """Raise ConfigError naming the field when a value is out of range."""
        def bad(field_name: str, expected: str) -> ConfigError:
            return ConfigError(f"synth preset {self.name!r}: {field_name}={getattr(self, field_name)!r}; "
                               f"expected {expected}")

        if self.encoding not in ("mono8", "rgb8"):
            raise bad("encoding", "'mono8' or 'rgb8'")
        if self.distortion_method not in ("rays", "remap"):
            raise bad("distortion_method", "'rays' or 'remap'")
        for name in ("width", "height"):
            if int(getattr(self, name)) < 8:
                raise bad(name, "an integer >= 8")
        for name in ("fx", "fy", "frame_rate_hz", "resolution_scale", "near_m"):
            if not float(getattr(self, name)) > 0:
                raise bad(name, "a positive number")
        if not self.imu_noise.rate_hz > 0:
            raise bad("imu_noise", "rate_hz > 0")
        for name in ("exposure_variation", "exposure_time_s", "noise_sigma_dn", "traj_still_s", "traj_ramp_s",
                     "gyro_bias_init_std_radps", "accel_bias_init_std_mps2"):
            if float(getattr(self, name)) < 0:
                raise bad(name, "a number >= 0")
        for name in ("n_cyclists", "n_walkers", "n_static_track_points", "n_track_points_per_object"):
            if int(getattr(self, name)) < 0:
                raise bad(name, "an integer >= 0")
        if len(self.distortion_radtan) not in (4, 5):
            raise bad("distortion_radtan", "4 (or 5) radtan coefficients k1 k2 p1 p2 [k3]")
        T = self.T_body_cam
        if T.shape != (4, 4) or not np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-6):
            raise bad("T_body_cam_rows", "a 4x4 rigid transform")


EUROC_T_BS_CAM0: Rows4x4 = (
    (0.0148655429818, -0.999880929698, 0.00414029679422, -0.0216401454975),
    (0.999557249008, 0.0149672133247, 0.025715529948, -0.064676986768),
    (-0.0257744366974, 0.00375618835797, 0.999660727178, 0.00981073058949),
    (0.0, 0.0, 0.0, 1.0),
)

# Optical axes in a REP-103 body (x forward, y left, z up), with a small mounting misalignment.
_R_FORWARD = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
# Phone: IMU frame of Android (x right, y up, z out of the screen); rear camera looks along -z, held landscape.
_R_PHONE = np.array([[0.0, -1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])

PRESETS: dict[str, SynthPreset] = {
    "euroc": SynthPreset(
        name="euroc", image_sensor="cam0", encoding="mono8", width=752, height=480,
        fx=458.654, fy=457.296, cx=367.215, cy=248.375,
        distortion_radtan=(-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05),
        frame_rate_hz=20.0, T_body_cam_rows=EUROC_T_BS_CAM0, imu_noise=ImuNoise(),  # ADIS16448, 200 Hz
        t0_ns=1_403_636_579_763_555_584,  # MH_01_easy's first stamp
        distort=True, exposure_variation=0.12, motion_blur=True, exposure_time_s=0.003, noise_sigma_dn=1.5,
        traj_center_m=(0.0, -3.0, 1.6), traj_amplitude_m=(3.0, 0.8, 0.6),
        traj_angle_mean_rad=(math.pi / 2, 0.1, 0.0), traj_angle_amplitude_rad=(0.6, 0.2, 0.15),
        traj_period_range_s=(3.0, 10.0), traj_still_s=1.0, traj_ramp_s=1.5,
        n_cyclists=1, n_walkers=1,
    ),
    "tum-dynamic": SynthPreset(
        name="tum-dynamic", image_sensor="rgb", encoding="rgb8", width=640, height=480,
        fx=535.4, fy=539.2, cx=320.1, cy=247.6, distortion_radtan=(0.0, 0.0, 0.0, 0.0),
        frame_rate_hz=30.0,
        T_body_cam_rows=_rows(_R_FORWARD @ so3_exp(np.array([0.004, -0.006, 0.003])), (0.02, -0.025, 0.01)),
        imu_noise=ImuNoise(gyro_noise_density=5.0e-4, gyro_random_walk=2.0e-5, accel_noise_density=4.0e-3,
                           accel_random_walk=2.0e-4, rate_hz=200.0),  # consumer MEMS
        t0_ns=1_341_846_313_592_026_000,  # fr3/walking_xyz's first RGB stamp
        gyro_bias_init_std_radps=3.0e-3, accel_bias_init_std_mps2=3.0e-2,
        depth_is_sensor=True, distort=False, exposure_variation=0.1, motion_blur=True, exposure_time_s=0.01,
        noise_sigma_dn=2.0,
        traj_center_m=(0.0, -3.5, 1.5), traj_amplitude_m=(1.2, 0.4, 0.25),
        traj_angle_mean_rad=(math.pi / 2, 0.15, 0.0), traj_angle_amplitude_rad=(0.5, 0.15, 0.08),
        traj_period_range_s=(4.0, 14.0), traj_still_s=0.0, traj_ramp_s=1.0,
        n_cyclists=1, n_walkers=3,
    ),
    "phone": SynthPreset(
        name="phone", image_sensor="rgb", encoding="rgb8", width=640, height=360,
        fx=480.0, fy=480.0, cx=319.5, cy=179.5, distortion_radtan=(0.08, -0.15, 0.0005, -0.0003),
        frame_rate_hz=30.0, T_body_cam_rows=_rows(_R_PHONE, (0.012, 0.05, -0.004)),
        imu_noise=ImuNoise(gyro_noise_density=2.0e-3, gyro_random_walk=5.0e-5, accel_noise_density=1.5e-2,
                           accel_random_walk=5.0e-4, rate_hz=400.0),  # phone-grade, 5-10x the ADIS16448
        t0_ns=1_700_000_000_000_000_000,  # 2023-11-14T22:13:20Z
        gyro_bias_init_std_radps=5.0e-3, accel_bias_init_std_mps2=5.0e-2,
        distort=False, exposure_variation=0.2, motion_blur=True, exposure_time_s=0.008, noise_sigma_dn=3.0,
        traj_center_m=(0.0, -3.5, 1.4), traj_amplitude_m=(1.5, 0.5, 0.3),
        traj_angle_mean_rad=(math.pi / 2, 0.1, 0.0), traj_angle_amplitude_rad=(0.6, 0.2, 0.2),
        traj_period_range_s=(2.0, 8.0), traj_still_s=0.0, traj_ramp_s=0.5,
        n_cyclists=1, n_walkers=2,
    ),
}
"""The shipped presets, by name."""


def get_preset(name: str) -> SynthPreset:
    """The preset called ``name``; ConfigError listing the valid names otherwise."""
    try:
        return PRESETS[name]
    except (KeyError, TypeError):
        raise ConfigError(f"unknown synth preset {name!r}; valid presets: {', '.join(sorted(PRESETS))}") from None


def preset_with_overrides(preset: SynthPreset, **overrides: object) -> SynthPreset:
    """``dataclasses.replace`` with a ConfigError (listing the valid fields) for an unknown field, then validate."""
    import dataclasses

    valid = [f.name for f in fields(SynthPreset)]
    unknown = sorted(set(overrides) - set(valid))
    if unknown:
        raise ConfigError(f"unknown synth preset field(s) {', '.join(unknown)}; valid fields: {', '.join(valid)}")
    out = dataclasses.replace(preset, **overrides)  # type: ignore[arg-type]
    out.validate()
    return out
