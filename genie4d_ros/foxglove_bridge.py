"""Bridge of the running graph to Foxglove (app or web app) through the ``foxglove-sdk`` WebSocket server.

Each ROS topic is subscribed and re-logged on a Foxglove channel of the same name in a Foxglove well-known schema
(protobuf), so the Foxglove Image / 3D panels show it with no ROS install on the viewer's side:

=========================== ============================ ==========================
ROS topic                   ROS type                     Foxglove schema
=========================== ============================ ==========================
camera/image_raw            sensor_msgs/Image            foxglove.RawImage
camera/depth/image_raw      sensor_msgs/Image            foxglove.RawImage
camera/camera_info          sensor_msgs/CameraInfo       foxglove.CameraCalibration
genie4d/odometry, /pose     nav_msgs/Odometry, PoseSt.   foxglove.PoseInFrame
genie4d/path                nav_msgs/Path                foxglove.PosesInFrame
/tf, /tf_static             tf2_msgs/TFMessage           foxglove.FrameTransforms
ground_truth/transform      geometry_msgs/Transform...   foxglove.FrameTransforms
genie4d/map, points4d,      sensor_msgs/PointCloud2      foxglove.PointCloud (fields passed through: x y z
rollout                                                  t label track_id rgb ... colour by any of them)
=========================== ============================ ==========================

Topics are subscribed whether or not they exist yet (the map, 4D points and rollouts appear when their nodes run).
Messages are stamped with their header stamp (sensor time), so replays keep their own clock.
"""
from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass

log = logging.getLogger("genie4d.view")

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8765


@dataclass(frozen=True)
class BridgeTopic:
    ros_topic: str
    ros_type: str  # "pkg/msg/Name"
    channel: str  # Foxglove channel class name in foxglove.channels
    qos: str  # "sensor", "reliable", "latched"


TOPICS: tuple[BridgeTopic, ...] = (
    BridgeTopic("camera/image_raw", "sensor_msgs/msg/Image", "RawImageChannel", "sensor"),
    BridgeTopic("camera/depth/image_raw", "sensor_msgs/msg/Image", "RawImageChannel", "sensor"),
    BridgeTopic("camera/camera_info", "sensor_msgs/msg/CameraInfo", "CameraCalibrationChannel", "sensor"),
    BridgeTopic("genie4d/odometry", "nav_msgs/msg/Odometry", "PoseInFrameChannel", "reliable"),
    BridgeTopic("genie4d/pose", "geometry_msgs/msg/PoseStamped", "PoseInFrameChannel", "reliable"),
    BridgeTopic("genie4d/path", "nav_msgs/msg/Path", "PosesInFrameChannel", "reliable"),
    BridgeTopic("/tf", "tf2_msgs/msg/TFMessage", "FrameTransformsChannel", "reliable"),
    BridgeTopic("/tf_static", "tf2_msgs/msg/TFMessage", "FrameTransformsChannel", "latched"),
    BridgeTopic("ground_truth/transform", "geometry_msgs/msg/TransformStamped", "FrameTransformsChannel", "reliable"),
    BridgeTopic("genie4d/map", "sensor_msgs/msg/PointCloud2", "PointCloudChannel", "latched"),
    BridgeTopic("genie4d/points4d", "sensor_msgs/msg/PointCloud2", "PointCloudChannel", "reliable"),
    BridgeTopic("genie4d/rollout", "sensor_msgs/msg/PointCloud2", "PointCloudChannel", "reliable"),
)


def channel_name(ros_topic: str, namespace: str = "/") -> str:
    """The Foxglove channel of a ROS topic: its fully qualified name (``camera/image_raw`` -> ``/camera/image_raw``)."""
    if ros_topic.startswith("/"):
        return ros_topic
    return "/" + "/".join(p for p in (namespace.strip("/"), ros_topic) if p)


# --- ROS message -> Foxglove message -----------------------------------------------------------------------------
def _ts(stamp):
    from foxglove.messages import Timestamp

    return Timestamp(int(stamp.sec), int(stamp.nanosec))


def _stamp_ns(stamp) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def _pose(p):
    from foxglove.messages import Pose, Quaternion, Vector3

    return Pose(position=Vector3(x=p.position.x, y=p.position.y, z=p.position.z),
                orientation=Quaternion(x=p.orientation.x, y=p.orientation.y, z=p.orientation.z, w=p.orientation.w))


def image(msg):
    from foxglove.messages import RawImage

    return RawImage(timestamp=_ts(msg.header.stamp), frame_id=msg.header.frame_id, width=msg.width,
                    height=msg.height, encoding=msg.encoding, step=msg.step, data=bytes(msg.data))


def camera_info(msg):
    from foxglove.messages import CameraCalibration

    return CameraCalibration(timestamp=_ts(msg.header.stamp), frame_id=msg.header.frame_id, width=msg.width,
                             height=msg.height, distortion_model=msg.distortion_model, D=list(msg.d), K=list(msg.k),
                             R=list(msg.r), P=list(msg.p))


def pose_in_frame(msg):
    from foxglove.messages import PoseInFrame

    pose = msg.pose.pose if hasattr(msg.pose, "pose") else msg.pose  # Odometry: PoseWithCovariance
    return PoseInFrame(timestamp=_ts(msg.header.stamp), frame_id=msg.header.frame_id, pose=_pose(pose))


def path(msg):
    from foxglove.messages import PosesInFrame

    return PosesInFrame(timestamp=_ts(msg.header.stamp), frame_id=msg.header.frame_id,
                        poses=[_pose(p.pose) for p in msg.poses])


def _transform(t):
    from foxglove.messages import FrameTransform, Quaternion, Vector3

    tr, q = t.transform.translation, t.transform.rotation
    return FrameTransform(timestamp=_ts(t.header.stamp), parent_frame_id=t.header.frame_id,
                          child_frame_id=t.child_frame_id, translation=Vector3(x=tr.x, y=tr.y, z=tr.z),
                          rotation=Quaternion(x=q.x, y=q.y, z=q.z, w=q.w))


def transforms(msg):
    from foxglove.messages import FrameTransforms

    items = msg.transforms if hasattr(msg, "transforms") else [msg]
    return FrameTransforms(transforms=[_transform(t) for t in items])


# sensor_msgs/PointField datatypes -> PackedElementFieldNumericType names
_POINT_TYPES = {1: "Int8", 2: "Uint8", 3: "Int16", 4: "Uint16", 5: "Int32", 6: "Uint32", 7: "Float32", 8: "Float64"}


def point_cloud(msg):
    """PointCloud2 -> foxglove.PointCloud with the same bytes and fields (Foxglove colours by any field)."""
    from foxglove.messages import PackedElementField, PackedElementFieldNumericType, PointCloud, Pose, Quaternion

    fields = [PackedElementField(name=f.name, offset=f.offset,
                                 type=getattr(PackedElementFieldNumericType, _POINT_TYPES.get(f.datatype, "Unknown")))
              for f in msg.fields if f.count <= 1]
    data = bytes(msg.data)
    if msg.row_step != msg.width * msg.point_step and msg.height > 1:  # rows padded: repack densely
        data = b"".join(data[r * msg.row_step:r * msg.row_step + msg.width * msg.point_step] for r in range(msg.height))
    return PointCloud(timestamp=_ts(msg.header.stamp), frame_id=msg.header.frame_id,
                      pose=Pose(orientation=Quaternion(w=1.0)), point_stride=msg.point_step, fields=fields, data=data)


CONVERTERS: dict[str, Callable] = {
    "RawImageChannel": image, "CameraCalibrationChannel": camera_info, "PoseInFrameChannel": pose_in_frame,
    "PosesInFrameChannel": path, "FrameTransformsChannel": transforms, "PointCloudChannel": point_cloud,
}


def _stamp_of(msg) -> int | None:
    header = getattr(msg, "header", None)
    if header is None and getattr(msg, "transforms", None):
        header = msg.transforms[0].header
    return _stamp_ns(header.stamp) if header is not None else None


def _msg_class(ros_type: str):
    import importlib

    pkg, kind, name = ros_type.split("/")
    return getattr(importlib.import_module(f"{pkg}.{kind}"), name)


def _qos(kind: str):
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy, qos_profile_sensor_data

    if kind == "sensor":
        return qos_profile_sensor_data
    if kind == "latched":
        return QoSProfile(depth=10, durability=DurabilityPolicy.TRANSIENT_LOCAL, reliability=ReliabilityPolicy.RELIABLE)
    return QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE)


class FoxgloveBridge:
    """Subscribes ``topics`` on ``node`` and serves them on a Foxglove WebSocket server at ``host:port``.

    ``port=0`` picks a free port (see :attr:`port`). ``stamp_time``: log with the header stamp (sensor time), else
    with the arrival time. Call :meth:`close` to stop the server."""

    def __init__(self, node, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT,
                 topics: Sequence[BridgeTopic] = TOPICS, stamp_time: bool = True, name: str = "genie4d") -> None:
        import foxglove
        from foxglove import channels

        self.node = node
        self.host = host
        self.stamp_time = stamp_time
        self.context = foxglove.Context()  # this bridge's own channels only (tests may run several)
        self.counts: dict[str, int] = {}
        self.errors: dict[str, int] = {}
        self.channels: dict[str, object] = {}
        ns = node.get_namespace()
        for t in topics:
            topic = channel_name(t.ros_topic, ns)
            channel = getattr(channels, t.channel)(topic, context=self.context)
            self.channels[topic] = channel
            self.counts[topic] = 0
            node.create_subscription(_msg_class(t.ros_type), t.ros_topic, self._callback(topic, channel, t.channel),
                                     _qos(t.qos))
        self.server = foxglove.start_server(name=name, host=host, port=port, context=self.context)

    @property
    def port(self) -> int:
        return int(self.server.port)

    def url(self) -> str:
        """The WebSocket URL a viewer on this machine connects to."""
        host = "127.0.0.1" if self.host in ("0.0.0.0", "::", "") else self.host
        return f"ws://{host}:{self.port}"

    def app_url(self) -> str:
        """Foxglove web app link that opens this server."""
        return f"https://app.foxglove.dev/~/view?ds=foxglove-websocket&ds.url={self.url()}"

    def _callback(self, topic: str, channel, kind: str) -> Callable:
        convert = CONVERTERS[kind]

        def on_msg(msg) -> None:
            try:
                out = convert(msg)
            except Exception as exc:  # a malformed message must not stop the bridge
                self.errors[topic] = self.errors.get(topic, 0) + 1
                log.warning("view: could not convert a message on %s: %s", topic, exc)
                return
            stamp = _stamp_of(msg) if self.stamp_time else None
            if stamp:
                channel.log(out, log_time=stamp)
            else:
                channel.log(out)
            self.counts[topic] += 1

        return on_msg

    def close(self) -> None:
        self.server.stop()
