"""genie4d_ros.conversions: round trips for every encoding, PointCloud2 with odd layouts, malformed input."""
from __future__ import annotations

import numpy as np
import pytest

from genie4d_core.io.calibration import euroc_cam0
from genie4d_core.io.errors import SourceError, UnsupportedEncodingError
from genie4d_core.types import ImageFrame, ImuSample

pytestmark = pytest.mark.ros


@pytest.mark.parametrize("encoding,array", [
    ("mono8", np.arange(12, dtype=np.uint8).reshape(3, 4)),
    ("rgb8", np.arange(36, dtype=np.uint8).reshape(3, 4, 3)),
    ("16UC1", np.arange(12, dtype=np.uint16).reshape(3, 4) * 700),
    ("32FC1", np.linspace(0, 3, 12, dtype=np.float32).reshape(3, 4)),
])
def test_image_round_trip(encoding, array) -> None:
    from genie4d_ros import conversions as conv

    frame = ImageFrame(1_234_567_890_123, array, encoding, "cam0", "cam0")
    msg = conv.image_to_msg(frame)
    back = conv.msg_to_image(msg)
    assert back.t_ns == frame.t_ns and back.encoding == encoding and np.array_equal(back.image, array)


def test_bgr8_rgba8_padding_and_big_endian_messages() -> None:
    from sensor_msgs.msg import Image

    from genie4d_ros import conversions as conv

    rgb = np.arange(2 * 3 * 3, dtype=np.uint8).reshape(2, 3, 3)
    bgr = np.zeros((2, 12), np.uint8)  # 9 bytes of pixels + 3 bytes of padding per row
    bgr[:, :9] = rgb[..., ::-1].reshape(2, 9)
    msg = Image(height=2, width=3, encoding="bgr8", step=12, data=bgr.tobytes())
    assert np.array_equal(conv.msg_to_image(msg).image, rgb)
    rgba = np.concatenate([rgb, np.full((2, 3, 1), 255, np.uint8)], axis=2)
    msg = Image(height=2, width=3, encoding="rgba8", step=12, data=rgba.tobytes())
    assert np.array_equal(conv.msg_to_image(msg).image, rgb)
    depth = np.array([[1, 2], [3, 4]], np.uint16)
    msg = Image(height=2, width=2, encoding="16UC1", is_bigendian=1, step=4, data=depth.astype(">u2").tobytes())
    assert np.array_equal(conv.msg_to_image(msg).image, depth)


def test_malformed_images_raise_clear_errors() -> None:
    from sensor_msgs.msg import Image

    from genie4d_ros import conversions as conv

    with pytest.raises(UnsupportedEncodingError, match="yuv422"):
        conv.msg_to_image(Image(height=2, width=2, encoding="yuv422", step=4, data=bytes(8)), topic="/cam")
    with pytest.raises(SourceError, match="too short"):
        conv.msg_to_image(Image(height=4, width=4, encoding="mono8", step=4, data=bytes(5)))
    with pytest.raises(SourceError, match="too short"):
        conv.msg_to_image(Image(height=2, width=4, encoding="mono8", step=2, data=bytes(8)))  # step < row


def test_camera_info_and_imu_round_trip() -> None:
    from genie4d_ros import conversions as conv

    cam = euroc_cam0()
    info = conv.camera_to_info(cam, 10)
    assert info.distortion_model == "plumb_bob" and len(info.d) == 5 and info.p[0] == cam.fx
    back = conv.info_to_camera(info, "cam0", cam.T_body_cam)
    assert (back.fx, back.fy, back.cx, back.cy) == (cam.fx, cam.fy, cam.cx, cam.cy)
    assert back.distortion[:4] == cam.distortion
    s = ImuSample(99, np.array([0.1, -0.2, 0.3]), np.array([9.8, 0.1, -0.1]), "imu_link")
    m = conv.imu_to_msg(s)
    assert m.orientation_covariance[0] == -1.0
    b = conv.msg_to_imu(m)
    assert b.t_ns == 99 and np.array_equal(b.gyro_radps, s.gyro_radps) and np.array_equal(b.accel_mps2, s.accel_mps2)
    accel_only = conv.imu_to_msg(ImuSample(1, np.full(3, np.nan), np.ones(3)))
    assert accel_only.angular_velocity_covariance[0] == -1.0
    assert np.isnan(conv.msg_to_imu(accel_only).gyro_radps).all()


def test_transform_round_trip() -> None:
    from genie4d_ros import conversions as conv

    T = euroc_cam0().T_body_cam
    msg = conv.matrix_to_transform(T, "imu_link", "cam0", 5)
    assert msg.header.frame_id == "imu_link" and msg.child_frame_id == "cam0"
    assert np.allclose(conv.transform_to_matrix(msg), T, atol=1e-12)


def test_point_cloud_odd_layouts() -> None:
    from genie4d_ros import conversions as conv

    # padding between fields and at the end, a uint8 and a 3-vector field
    dtype = np.dtype({"names": ["x", "y", "z", "label", "rgb3", "t"],
                      "formats": ["<f4", "<f4", "<f4", "u1", ("<f4", (3,)), "<f8"],
                      "offsets": [0, 4, 8, 13, 16, 32], "itemsize": 48})
    pts = np.zeros(5, dtype)
    pts["x"], pts["label"], pts["t"] = np.arange(5), [1, 2, 3, 4, 5], np.linspace(0, 1, 5)
    pts["rgb3"] = np.arange(15).reshape(5, 3)
    msg = conv.structured_to_cloud(pts, "odom", 7)
    assert msg.point_step == 48 and [f.offset for f in msg.fields] == [0, 4, 8, 13, 16, 32]
    back = conv.cloud_to_structured(msg)
    for name in dtype.names:
        assert np.array_equal(back[name], pts[name])
    with pytest.raises(ValueError, match="structured"):
        conv.structured_to_cloud(np.zeros(3), "odom", 0)
    msg.data = bytes(10)
    with pytest.raises(ValueError, match="too short"):
        conv.cloud_to_structured(msg)


def test_point_cloud_with_row_padding() -> None:
    from sensor_msgs.msg import PointCloud2, PointField

    from genie4d_ros import conversions as conv

    rows = np.zeros((2, 20), np.uint8)  # 2 rows of 2 float32-x points (8 B) + 12 B of row padding
    rows[0, :8] = np.array([1.0, 2.0], "<f4").view(np.uint8)
    rows[1, :8] = np.array([3.0, 4.0], "<f4").view(np.uint8)
    msg = PointCloud2(height=2, width=2, point_step=4, row_step=20, data=rows.tobytes(),
                      fields=[PointField(name="x", offset=0, datatype=PointField.FLOAT32, count=1)])
    assert conv.cloud_to_structured(msg)["x"].tolist() == [1.0, 2.0, 3.0, 4.0]


def test_packing_copies_the_bytes_once_into_the_message() -> None:
    import array

    from genie4d_core.slam.gaussians import POINTCLOUD_DTYPE
    from genie4d_ros import conversions as conv

    pts = np.zeros(1000, POINTCLOUD_DTYPE)
    pts["x"] = np.arange(1000)
    msg = conv.structured_to_cloud(pts, "odom", 0)
    assert isinstance(msg.data, array.array) and msg.data.typecode == "B"
    assert bytes(msg.data) == pts.tobytes()
    data = conv.byte_array(pts)
    msg.data = data
    assert msg.data is data, "the message keeps the array it is given (no second copy)"
    pts["x"][0] = 7.0
    assert conv.cloud_to_structured(msg)["x"][0] == 0.0, "the message owns its bytes (not a view of the input)"
    strided = np.arange(24, dtype=np.uint8).reshape(4, 6)[:, ::2]  # not contiguous
    assert bytes(conv.byte_array(strided)) == np.ascontiguousarray(strided).tobytes()


def test_covariance_to_msg_and_unknown_fallback() -> None:
    from genie4d_ros import conversions as conv

    A = np.random.default_rng(0).normal(size=(6, 6))
    P = A @ A.T + 1e-3 * np.eye(6)
    flat = conv.covariance6_to_msg(P)
    assert len(flat) == 36 and np.allclose(np.array(flat).reshape(6, 6), P)  # row-major
    unknown = conv.UNKNOWN_ODOMETRY_COVARIANCE
    assert np.array_equal(np.diag(np.array(unknown).reshape(6, 6)), -np.ones(6))
    for bad in (None, np.full((6, 6), np.nan), np.triu(P), -P, np.eye(3)):
        assert conv.covariance6_to_msg(bad) == unknown
