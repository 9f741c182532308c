"""The only module that touches ROS message layouts: rclpy messages <-> genie4d_core types and numpy.

Image decoding/encoding reuses :mod:`genie4d_core.io.images` (the same code reads bags), so a node and the
offline pipeline see identical arrays. Reading is zero-copy where the layout allows.
"""
from __future__ import annotations

import array

import numpy as np
from builtin_interfaces.msg import Time
from geometry_msgs.msg import Quaternion, TransformStamped, Vector3
from sensor_msgs.msg import CameraInfo, Image, Imu, PointCloud2, PointField

from genie4d_core.geometry import make_T, matrix_to_quat_xyzw, quat_xyzw_to_matrix
from genie4d_core.io.calibration import camera_from_info, camera_info_fields
from genie4d_core.io.images import decode_image, encode_image
from genie4d_core.types import CameraModel, ImageFrame, ImuSample

NO_ORIENTATION = [-1.0] + [0.0] * 8  # REP-145: orientation not provided
UNKNOWN_COVARIANCE = [0.0] * 9


def time_from_ns(t_ns: int) -> Time:
    sec, nsec = divmod(int(t_ns), 1_000_000_000)
    return Time(sec=sec, nanosec=nsec)


def ns_from_time(stamp: Time) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


# --- images ----------------------------------------------------------------------------------------------------
def image_to_msg(frame: ImageFrame, frame_id: str | None = None) -> Image:
    height, width, encoding, step, data = encode_image(frame.image, frame.encoding)
    msg = Image(height=int(height), width=int(width), encoding=str(encoding), is_bigendian=0, step=int(step),
                check_fields=True)
    msg.header.stamp = time_from_ns(frame.t_ns)
    msg.header.frame_id = frame.frame_id if frame_id is None else frame_id
    msg.data = byte_array(data)
    return msg


def byte_array(data: np.ndarray) -> array.array:
    """The bytes of ``data`` (any contiguous or strided array) as an ``array.array('B')``, copied once.

    The generated ``uint8[]`` setters of rclpy messages built with ``check_fields=True`` keep an ``array.array('B')``
    as is; ``bytes`` (or any message built without it) get copied into a new array, a second full copy."""
    out = array.array("B")
    out.frombytes(np.ascontiguousarray(data).reshape(-1).view(np.uint8))
    return out


def msg_to_image(msg: Image, sensor: str = "cam0", topic: str | None = None, index: int | None = None) -> ImageFrame:
    """Image -> ImageFrame (RGB order, no padding). Raises SourceError / UnsupportedEncodingError on bad input."""
    img, enc = decode_image(msg.height, msg.width, msg.encoding, msg.is_bigendian, msg.step,
                            np.frombuffer(msg.data, np.uint8), topic=topic, index=index)
    return ImageFrame(ns_from_time(msg.header.stamp), img, enc, sensor, msg.header.frame_id)


# --- camera info -----------------------------------------------------------------------------------------------
def camera_to_info(cam: CameraModel, t_ns: int, frame_id: str | None = None) -> CameraInfo:
    f = camera_info_fields(cam)
    msg = CameraInfo(height=f["height"], width=f["width"], distortion_model=f["distortion_model"])
    msg.d, msg.k, msg.r, msg.p = f["d"].tolist(), f["k"], f["r"], f["p"]
    msg.header.stamp = time_from_ns(t_ns)
    msg.header.frame_id = cam.frame_id if frame_id is None else frame_id
    return msg


def info_to_camera(msg: CameraInfo, name: str = "cam0", T_body_cam: np.ndarray | None = None) -> CameraModel:
    return camera_from_info(name, msg.width, msg.height, msg.distortion_model, msg.d, msg.k, msg.header.frame_id,
                            T_body_cam)


# --- IMU -------------------------------------------------------------------------------------------------------
def imu_to_msg(sample: ImuSample, frame_id: str | None = None) -> Imu:
    msg = Imu()
    msg.header.stamp = time_from_ns(sample.t_ns)
    msg.header.frame_id = sample.frame_id if frame_id is None else frame_id
    msg.orientation_covariance = NO_ORIENTATION
    no_gyro = bool(np.isnan(sample.gyro_radps).all())
    g = np.zeros(3) if no_gyro else sample.gyro_radps
    msg.angular_velocity = Vector3(x=float(g[0]), y=float(g[1]), z=float(g[2]))
    msg.angular_velocity_covariance = NO_ORIENTATION if no_gyro else UNKNOWN_COVARIANCE
    a = sample.accel_mps2
    msg.linear_acceleration = Vector3(x=float(a[0]), y=float(a[1]), z=float(a[2]))
    msg.linear_acceleration_covariance = UNKNOWN_COVARIANCE
    return msg


def msg_to_imu(msg: Imu) -> ImuSample:
    w, a = msg.angular_velocity, msg.linear_acceleration
    gyro = np.array([w.x, w.y, w.z]) if msg.angular_velocity_covariance[0] != -1.0 else np.full(3, np.nan)
    return ImuSample(ns_from_time(msg.header.stamp), gyro, np.array([a.x, a.y, a.z]), msg.header.frame_id)


# --- covariances ------------------------------------------------------------------------------------------------
UNKNOWN_ODOMETRY_COVARIANCE = [-1.0 if i % 7 == 0 else 0.0 for i in range(36)]
"""Odometry pose/twist covariance when none is known: -1 on the diagonal (a variance no estimate can have, as the
REP-145 'not provided' marker of sensor_msgs/Imu), zeros elsewhere."""


def covariance6_to_msg(P: np.ndarray | None) -> list[float]:
    """(6, 6) covariance in the ROS order (x y z rot_x rot_y rot_z) -> the row-major 36 floats of nav_msgs; None or a
    non-finite / asymmetric / not positive-semidefinite matrix -> :data:`UNKNOWN_ODOMETRY_COVARIANCE`."""
    if P is None:
        return list(UNKNOWN_ODOMETRY_COVARIANCE)
    P = np.asarray(P, dtype=float)
    if P.shape != (6, 6) or not np.all(np.isfinite(P)) or not np.allclose(P, P.T, rtol=1e-6, atol=1e-12):
        return list(UNKNOWN_ODOMETRY_COVARIANCE)
    if np.linalg.eigvalsh(0.5 * (P + P.T)).min() < -1e-12 * max(1.0, float(np.abs(P).max())):
        return list(UNKNOWN_ODOMETRY_COVARIANCE)
    return (0.5 * (P + P.T)).reshape(-1).tolist()


# --- transforms ------------------------------------------------------------------------------------------------
def matrix_to_transform(T_parent_child: np.ndarray, parent: str, child: str, t_ns: int) -> TransformStamped:
    q = matrix_to_quat_xyzw(T_parent_child[:3, :3])
    msg = TransformStamped(child_frame_id=child)
    msg.header.stamp = time_from_ns(t_ns)
    msg.header.frame_id = parent
    tr = T_parent_child[:3, 3]
    msg.transform.translation = Vector3(x=float(tr[0]), y=float(tr[1]), z=float(tr[2]))
    msg.transform.rotation = Quaternion(x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3]))
    return msg


def transform_to_matrix(msg: TransformStamped) -> np.ndarray:
    t, q = msg.transform.translation, msg.transform.rotation
    return make_T(quat_xyzw_to_matrix(np.array([q.x, q.y, q.z, q.w])), np.array([t.x, t.y, t.z]))


# --- point clouds ----------------------------------------------------------------------------------------------
_NP_TO_FIELD = {np.dtype("int8"): PointField.INT8, np.dtype("uint8"): PointField.UINT8,
                np.dtype("int16"): PointField.INT16, np.dtype("uint16"): PointField.UINT16,
                np.dtype("int32"): PointField.INT32, np.dtype("uint32"): PointField.UINT32,
                np.dtype("float32"): PointField.FLOAT32, np.dtype("float64"): PointField.FLOAT64}
_FIELD_TO_NP = {v: k for k, v in _NP_TO_FIELD.items()}


def structured_to_cloud(points: np.ndarray, frame_id: str, t_ns: int) -> PointCloud2:
    """(N,) structured array (any scalar fields, any offsets/padding) -> PointCloud2, one copy of the bytes
    (:func:`byte_array`)."""
    if points.dtype.names is None:
        raise ValueError("structured_to_cloud needs a structured array (dtype with named fields)")
    fields = []
    for name in points.dtype.names:
        dt, offset = points.dtype.fields[name][:2]
        base = dt.base if dt.shape else dt
        if base.newbyteorder("=") not in _NP_TO_FIELD:
            raise ValueError(f"field {name!r} has unsupported dtype {dt}")
        count = int(np.prod(dt.shape)) if dt.shape else 1
        fields.append(PointField(name=name, offset=offset, datatype=_NP_TO_FIELD[base.newbyteorder("=")],
                                 count=count))
    # check_fields=True: the generated setter then keeps an array.array('B') as is, where the default mode copies
    # it again (array.array('B', value)); the other fields are scalars and 8-odd PointFields, cheap to check.
    msg = PointCloud2(height=1, width=len(points), fields=fields, is_bigendian=False,
                      point_step=points.dtype.itemsize, row_step=points.dtype.itemsize * len(points), is_dense=True,
                      check_fields=True)
    msg.header.stamp = time_from_ns(t_ns)
    msg.header.frame_id = frame_id
    msg.data = byte_array(points)
    return msg


def cloud_to_structured(msg: PointCloud2) -> np.ndarray:
    """PointCloud2 -> (height*width,) structured array with the message's own layout (zero-copy view)."""
    names, formats, offsets = [], [], []
    order = ">" if msg.is_bigendian else "<"
    for f in msg.fields:
        if f.datatype not in _FIELD_TO_NP:
            raise ValueError(f"field {f.name!r} has unknown datatype {f.datatype}")
        dt = _FIELD_TO_NP[f.datatype].newbyteorder(order)
        names.append(f.name)
        formats.append(dt if f.count <= 1 else (dt, (f.count,)))
        offsets.append(f.offset)
    dtype = np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": msg.point_step})
    n = msg.width * msg.height
    buf = np.frombuffer(msg.data, np.uint8)
    if msg.row_step != msg.point_step * msg.width or buf.size < n * msg.point_step:
        if buf.size < msg.row_step * (msg.height - 1) + msg.point_step * msg.width:
            raise ValueError(f"PointCloud2 data too short: {buf.size} bytes for {n} points of {msg.point_step} B")
        rows = [buf[r * msg.row_step: r * msg.row_step + msg.point_step * msg.width] for r in range(msg.height)]
        buf = np.concatenate(rows)
    return buf[: n * msg.point_step].view(dtype)
