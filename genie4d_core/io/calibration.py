"""Calibration of the datasets genie4d reads (published values), EuRoC ``sensor.yaml`` files, and CameraInfo.

EuRoC bags carry no CameraInfo: their camera model comes from here. TUM fr1/fr2/fr3 intrinsics likewise.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import yaml

from genie4d_core.io.errors import CalibrationError
from genie4d_core.types import CameraModel, ImuNoise

EUROC_T_BODY_CAM0 = np.array([
    [0.0148655429818, -0.999880929698, 0.00414029679422, -0.0216401454975],
    [0.999557249008, 0.0149672133247, 0.025715529948, -0.064676986768],
    [-0.0257744366974, 0.00375618835797, 0.999660727178, 0.00981073058949],
    [0.0, 0.0, 0.0, 1.0],
])
EUROC_T_BODY_CAM1 = np.array([
    [0.0125552670891, -0.999755099723, 0.0182237714554, -0.0198435579556],
    [0.999598781151, 0.0130119051815, 0.0251588363115, 0.0453689425024],
    [-0.0253898008918, 0.0179005838253, 0.999517347078, 0.00786212447038],
    [0.0, 0.0, 0.0, 1.0],
])


def euroc_cam0() -> CameraModel:
    return CameraModel("cam0", 752, 480, 458.654, 457.296, 367.215, 248.375, "radtan",
                       (-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05), EUROC_T_BODY_CAM0.copy(), "cam0")


def euroc_cam1() -> CameraModel:
    return CameraModel("cam1", 752, 480, 457.587, 456.134, 379.999, 255.238, "radtan",
                       (-0.28368365, 0.07451284, -0.00010473, -3.55590700e-05), EUROC_T_BODY_CAM1.copy(), "cam1")


EUROC_IMU_NOISE = ImuNoise()  # the defaults are the ADIS16448 values of EuRoC's imu0/sensor.yaml

# TUM RGB-D: fx fy cx cy and k1 k2 p1 p2 k3 per camera (fr3 is already undistorted)
TUM_INTRINSICS = {
    "fr1": ((517.306408, 516.469215, 318.643040, 255.313989), (0.262383, -0.953104, -0.005358, 0.002628, 1.163314)),
    "fr2": ((520.908620, 521.007327, 325.141442, 249.701764), (0.231222, -0.784899, -0.003257, -0.000105, 0.917205)),
    "fr3": ((535.4, 539.2, 320.1, 247.6), ()),
}
TUM_DEPTH_SCALE = 5000.0  # depth PNG value per metre


def tum_camera(freiburg: str = "fr3", name: str = "rgb", frame_id: str = "openni_rgb_optical_frame") -> CameraModel:
    if freiburg not in TUM_INTRINSICS:
        raise CalibrationError(f"unknown TUM camera {freiburg!r} (known: {', '.join(TUM_INTRINSICS)})")
    (fx, fy, cx, cy), dist = TUM_INTRINSICS[freiburg]
    return CameraModel(name, 640, 480, fx, fy, cx, cy, "radtan" if dist else "none", dist, np.eye(4), frame_id)


def camera_from_info(name: str, width: int, height: int, distortion_model: str, d, k, frame_id: str,
                     T_body_cam: np.ndarray | None = None) -> CameraModel:
    """Build a CameraModel from CameraInfo fields (ROS 2 ``d k`` or ROS 1 ``D K``, same values)."""
    k = np.asarray(k, dtype=float).reshape(-1)
    if k.size != 9 or k[0] <= 0 or k[4] <= 0:
        raise CalibrationError(f"CameraInfo of {name!r} has no valid K matrix: {k.tolist()}")
    d = tuple(float(x) for x in d)
    model = "none"
    if any(abs(x) > 0 for x in d):
        if distortion_model not in ("plumb_bob", "rational_polynomial", "radtan", ""):
            raise CalibrationError(f"unsupported distortion model {distortion_model!r} for camera {name!r}")
        model = "radtan"
    return CameraModel(name, int(width), int(height), float(k[0]), float(k[4]), float(k[2]), float(k[5]), model,
                       d if model == "radtan" else (), np.eye(4) if T_body_cam is None else T_body_cam, frame_id)


def camera_info_fields(cam: CameraModel) -> dict:
    """CameraInfo field values (lower-case ROS 2 names) for a CameraModel; ROS 1 writers rename to D K R P."""
    d = list(cam.distortion) if cam.distortion_model == "radtan" else []
    if cam.distortion_model == "radtan":
        d = (d + [0.0] * 5)[:5]
    k = cam.K.reshape(-1)
    p = np.zeros(12)
    p[[0, 2, 5, 6, 10]] = [cam.fx, cam.cx, cam.fy, cam.cy, 1.0]
    return {"width": cam.width, "height": cam.height, "distortion_model": "plumb_bob", "d": np.asarray(d, float),
            "k": k, "r": np.eye(3).reshape(-1), "p": p}


def read_euroc_sensor_yaml(path: str | Path, name: str) -> CameraModel | ImuNoise:
    """Read ``mav0/<sensor>/sensor.yaml`` (camera: intrinsics, distortion, resolution, T_BS; IMU: noise)."""
    path = Path(path)
    try:
        # EuRoC files start with OpenCV's "%YAML:1.0", which is not a YAML 1.1 directive PyYAML accepts
        text = "\n".join(ln for ln in path.read_text(encoding="utf-8").splitlines() if not ln.startswith("%YAML"))
        data = yaml.safe_load(text)
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as exc:
        raise CalibrationError(f"cannot read calibration: {exc}", path=path) from None
    if not isinstance(data, dict):
        raise CalibrationError("calibration is not a YAML mapping", path=path)
    T = data.get("T_BS", {})
    try:
        T_BS = np.asarray(T.get("data", np.eye(4).reshape(-1)) if isinstance(T, dict) else np.eye(4), float)
        T_BS = T_BS.reshape(4, 4)
    except (ValueError, TypeError) as exc:
        raise CalibrationError(f"T_BS must hold 16 numbers ({exc})", path=path) from None
    if data.get("sensor_type") == "imu" or "gyroscope_noise_density" in data:
        try:
            return ImuNoise(float(data["gyroscope_noise_density"]), float(data["gyroscope_random_walk"]),
                            float(data["accelerometer_noise_density"]), float(data["accelerometer_random_walk"]),
                            float(data.get("rate_hz", 200.0)))
        except (KeyError, ValueError, TypeError) as exc:
            raise CalibrationError(f"IMU calibration lacks or mangles {exc}", path=path) from None
    try:
        fu, fv, cu, cv = (float(x) for x in data["intrinsics"])
        width, height = (int(x) for x in data["resolution"])
        dist = tuple(float(x) for x in data.get("distortion_coefficients", []))
    except (KeyError, ValueError, TypeError) as exc:
        raise CalibrationError(f"camera calibration lacks intrinsics/resolution/distortion ({exc})",
                               path=path) from None
    model = "radtan" if dist and data.get("distortion_model", "radial-tangential") in (
        "radial-tangential", "radtan", "plumb_bob") and any(dist) else "none"
    return CameraModel(name, width, height, fu, fv, cu, cv, model, dist if model == "radtan" else (), T_BS, name)


def write_euroc_sensor_yaml(path: str | Path, sensor: CameraModel | ImuNoise, T_BS: np.ndarray | None = None,
                            rate_hz: float | None = None) -> None:
    """Write an EuRoC-style ``sensor.yaml`` for a camera or the IMU."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if isinstance(sensor, ImuNoise):
        T = np.eye(4) if T_BS is None else T_BS
        body = {
            "sensor_type": "imu", "comment": "genie4d", "T_BS": {"cols": 4, "rows": 4, "data": T.reshape(-1).tolist()},
            "rate_hz": float(sensor.rate_hz), "gyroscope_noise_density": sensor.gyro_noise_density,
            "gyroscope_random_walk": sensor.gyro_random_walk, "accelerometer_noise_density": sensor.accel_noise_density,
            "accelerometer_random_walk": sensor.accel_random_walk,
        }
    else:
        body = {
            "sensor_type": "camera", "comment": "genie4d",
            "T_BS": {"cols": 4, "rows": 4, "data": np.asarray(sensor.T_body_cam).reshape(-1).tolist()},
            "rate_hz": float(rate_hz or 20.0), "resolution": [sensor.width, sensor.height],
            "camera_model": "pinhole", "intrinsics": [sensor.fx, sensor.fy, sensor.cx, sensor.cy],
            "distortion_model": "radial-tangential",
            "distortion_coefficients": list(sensor.distortion[:4]) if sensor.distortion_model == "radtan" else
            [0.0, 0.0, 0.0, 0.0],
        }
    path.write_text("%YAML:1.0\n" + yaml.safe_dump(body, sort_keys=False), encoding="utf-8")
