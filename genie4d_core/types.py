"""Typed samples that flow between genie4d stages.

Stamps are integer nanoseconds (``t_ns``) on one clock per source. Frames are named in every field:
``T_a_b`` maps points in frame b to frame a (``p_a = T_a_b @ p_b``). Quaternions name their order
(``quat_xyzw`` / ``quat_wxyz``) and are converted only at the boundaries (readers, writers).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

# Canonical in-memory image encodings: colour is always RGB order; depth is metres (float32) or millimetres (uint16).
COLOR_ENCODINGS = ("mono8", "rgb8")
DEPTH_ENCODINGS = ("32FC1", "16UC1")
LABEL_ENCODINGS = ("mono16", "16UC1", "mono8")


@dataclass(frozen=True)
class ImuSample:
    """One IMU reading in the IMU's own frame (``frame_id``), as the sensor reports it (no gravity removed).

    gyro_radps: (3,) angular rate [rad/s]; accel_mps2: (3,) specific force [m/s²] (≈ +9.81 up at rest).
    """

    t_ns: int
    gyro_radps: np.ndarray
    accel_mps2: np.ndarray
    frame_id: str = "imu_link"


@dataclass(frozen=True)
class ImageFrame:
    """One camera image.

    image: (H, W) for mono8 / depth / labels, (H, W, 3) RGB for rgb8; C-contiguous, rows unpadded.
    encoding: one of COLOR_ENCODINGS, DEPTH_ENCODINGS (32FC1 = metres, 16UC1 = millimetres) or LABEL_ENCODINGS.
    sensor: role name within the source (``cam0``, ``rgb``, ``depth``, ``labels``...); frame_id: the optical frame.
    """

    t_ns: int
    image: np.ndarray
    encoding: str
    sensor: str = "cam0"
    frame_id: str = "camera_optical_frame"

    @property
    def height(self) -> int:
        return int(self.image.shape[0])

    @property
    def width(self) -> int:
        return int(self.image.shape[1])


@dataclass(frozen=True)
class CameraModel:
    """Pinhole camera with optional radial-tangential distortion, and its mount on the body (IMU) frame.

    distortion_model: ``none`` or ``radtan`` (OpenCV / ROS ``plumb_bob``: k1 k2 p1 p2 [k3]).
    T_body_cam: (4, 4) pose of the camera optical frame in the body frame (EuRoC ``T_BS``).
    """

    name: str
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    distortion_model: str = "none"
    distortion: tuple[float, ...] = ()
    T_body_cam: np.ndarray = field(default_factory=lambda: np.eye(4))
    frame_id: str = "camera_optical_frame"

    @property
    def K(self) -> np.ndarray:
        """(3, 3) intrinsic matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def scaled_K(self, width: int, height: int) -> np.ndarray:
        """(3, 3) intrinsics resampled to ``width`` x ``height`` pixels (pixel centres at integers)."""
        sx, sy = width / self.width, height / self.height
        return np.array([[self.fx * sx, 0, (self.cx + 0.5) * sx - 0.5],
                         [0, self.fy * sy, (self.cy + 0.5) * sy - 0.5], [0, 0, 1.0]])

    def undistorter(self):
        """(pinhole camera with the same K and no distortion, ``undistort(image, nearest=False)``): the function
        remaps an image of this camera onto the pinhole (bilinear; ``nearest`` for depth and label images). The
        identity for a camera without distortion."""
        if self.distortion_model != "radtan":
            return self, (lambda img, nearest=False: img)
        from dataclasses import replace

        import cv2

        K = self.K
        mx, my = cv2.initUndistortRectifyMap(K, np.array(self.distortion, float), None, K, (self.width, self.height),
                                             cv2.CV_32FC1)

        def undistort(img: np.ndarray, nearest: bool = False) -> np.ndarray:
            return cv2.remap(img, mx, my, cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR)

        return replace(self, distortion_model="none", distortion=()), undistort


@dataclass(frozen=True)
class ImuNoise:
    """Continuous-time IMU noise model (Kalibr / EuRoC sensor.yaml conventions)."""

    gyro_noise_density: float = 1.6968e-04  # rad/s/√Hz
    gyro_random_walk: float = 1.9393e-05  # rad/s²/√Hz
    accel_noise_density: float = 2.0e-3  # m/s²/√Hz
    accel_random_walk: float = 3.0e-3  # m/s³/√Hz
    rate_hz: float = 200.0


@dataclass(frozen=True)
class PoseSample:
    """Ground-truth or estimated pose of ``child_frame`` in ``parent_frame`` at ``t_ns``.

    p_parent_m: (3,) position [m]; quat_xyzw: (4,) orientation (Hamilton, x y z w).
    """

    t_ns: int
    p_parent_m: np.ndarray
    quat_xyzw: np.ndarray
    parent_frame: str = "world"
    child_frame: str = "body"


@dataclass(frozen=True)
class GroundTruthState:
    """Full body state as in EuRoC's ``state_groundtruth_estimate0`` (body = IMU frame, world z up)."""

    t_ns: int
    p_world_m: np.ndarray  # (3,)
    quat_world_body_wxyz: np.ndarray  # (4,) w first, as the EuRoC CSV
    v_world_mps: np.ndarray  # (3,)
    gyro_bias_radps: np.ndarray  # (3,)
    accel_bias_mps2: np.ndarray  # (3,)


Sample = ImuSample | ImageFrame | PoseSample
