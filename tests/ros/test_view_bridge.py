"""`genie4d view`: the Foxglove bridge serves the graph's topics; a WebSocket client (stdlib sockets, loopback only)
subscribes to the advertised channels and decodes the protobuf messages with the schemas the server advertises."""
from __future__ import annotations

import base64
import hashlib
import json
import os
import socket
import struct
import threading
import time

import numpy as np
import pytest

pytestmark = pytest.mark.ros
pytest.importorskip("foxglove")

WS_GUID = "258EAFA5-E914-47DA-95CA-C5AB0DC85B11"


class WsClient:
    """Just enough RFC 6455 for the Foxglove WebSocket protocol: handshake, masked text frames out, frames in."""

    def __init__(self, port: int) -> None:
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=5)
        key = base64.b64encode(os.urandom(16)).decode()
        self.sock.sendall((f"GET / HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                           f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n"
                           "Sec-WebSocket-Protocol: foxglove.sdk.v1, foxglove.websocket.v1\r\n\r\n").encode())
        head = b""
        while b"\r\n\r\n" not in head:
            chunk = self.sock.recv(4096)
            assert chunk, "connection closed during the handshake"
            head += chunk
        head, self.buf = head.split(b"\r\n\r\n", 1)
        lines = head.decode().split("\r\n")
        assert " 101 " in lines[0], lines[0]
        accept = base64.b64encode(hashlib.sha1((key + WS_GUID).encode()).digest()).decode()
        assert any(line.lower() == f"sec-websocket-accept: {accept}".lower() for line in lines)
        self.protocol = next((line.split(":", 1)[1].strip() for line in lines
                              if line.lower().startswith("sec-websocket-protocol")), "")

    def _read(self, n: int) -> bytes:
        while len(self.buf) < n:
            chunk = self.sock.recv(65536)
            if not chunk:
                raise ConnectionError("closed")
            self.buf += chunk
        out, self.buf = self.buf[:n], self.buf[n:]
        return out

    def _send(self, opcode: int, payload: bytes) -> None:
        mask = os.urandom(4)
        n = len(payload)
        head = bytes([0x80 | opcode]) + (bytes([0x80 | n]) if n < 126 else
                                         bytes([0x80 | 126]) + struct.pack(">H", n) if n < 65536 else
                                         bytes([0x80 | 127]) + struct.pack(">Q", n))
        self.sock.sendall(head + mask + bytes(b ^ mask[i % 4] for i, b in enumerate(payload)))

    def send_json(self, obj: dict) -> None:
        self._send(0x1, json.dumps(obj).encode())

    def recv(self) -> tuple[int, bytes]:
        """(opcode, payload) of the next data message (pings are answered, fragments joined)."""
        parts, opcode = [], None
        while True:
            b0, b1 = self._read(2)
            n = b1 & 0x7F
            if n == 126:
                n = struct.unpack(">H", self._read(2))[0]
            elif n == 127:
                n = struct.unpack(">Q", self._read(8))[0]
            payload = self._read(n)
            op = b0 & 0x0F
            if op == 0x9:
                self._send(0xA, payload)
                continue
            if op == 0x8:
                raise ConnectionError("server closed the connection")
            opcode = opcode if op == 0 else op
            parts.append(payload)
            if b0 & 0x80:
                return opcode, b"".join(parts)

    def close(self) -> None:
        self.sock.close()


# --- protobuf wire format, and field numbers from the advertised FileDescriptorSet --------------------------------
def varint(buf: bytes, i: int) -> tuple[int, int]:
    shift = value = 0
    while True:
        b = buf[i]
        i += 1
        value |= (b & 0x7F) << shift
        shift += 7
        if not b & 0x80:
            return value, i


def pb_fields(buf: bytes) -> dict[int, list]:
    out: dict[int, list] = {}
    i = 0
    while i < len(buf):
        key, i = varint(buf, i)
        wire = key & 7
        if wire == 0:
            v, i = varint(buf, i)
        elif wire == 1:
            v, i = buf[i:i + 8], i + 8
        elif wire == 2:
            n, i = varint(buf, i)
            v, i = buf[i:i + n], i + n
        elif wire == 5:
            v, i = buf[i:i + 4], i + 4
        else:
            raise ValueError(f"wire type {wire}")
        out.setdefault(key >> 3, []).append(v)
    return out


FIXED = {1: "<d", 2: "<f", 6: "<Q", 7: "<I", 15: "<i", 16: "<q"}  # FieldDescriptorProto.Type -> struct format


def message_fields(descriptor_set: bytes) -> dict[str, dict[str, tuple[int, int]]]:
    """``{"foxglove.RawImage": {"width": (number, type), ...}, ...}`` from a FileDescriptorSet."""
    out: dict[str, dict[str, tuple[int, int]]] = {}
    for file in pb_fields(descriptor_set).get(1, []):
        f = pb_fields(file)
        package = f.get(2, [b""])[0].decode()
        for msg in f.get(4, []):
            m = pb_fields(msg)
            fields = {}
            for fd in m.get(2, []):
                d = pb_fields(fd)
                fields[d[1][0].decode()] = (d[3][0], d[5][0])
            out[f"{package}.{m[1][0].decode()}"] = fields
    return out


class Decoder:
    """Top-level fields of one message by name; fixed-width scalars unpacked, the rest as bytes / varints."""

    def __init__(self, schemas: dict[str, dict[str, tuple[int, int]]]) -> None:
        self.schemas = schemas

    def __call__(self, type_name: str, buf: bytes) -> dict:
        raw = pb_fields(buf)
        out = {}
        for name, (num, kind) in self.schemas[type_name].items():
            vals = raw.get(num, [])
            if kind in FIXED:
                vals = [struct.unpack(FIXED[kind], v)[0] if isinstance(v, bytes) else v for v in vals]
            out[name] = vals
        return out


def test_foxglove_bridge_serves_decodable_channels(ros_env, rclpy_context) -> None:
    import rclpy
    from geometry_msgs.msg import PoseStamped, TransformStamped
    from nav_msgs.msg import Odometry, Path
    from rclpy.executors import SingleThreadedExecutor
    from sensor_msgs.msg import Image
    from tf2_msgs.msg import TFMessage

    from genie4d_ros.conversions import structured_to_cloud, time_from_ns
    from genie4d_ros.foxglove_bridge import FoxgloveBridge

    t_ns = 1_700_000_000_123_456_789
    bridge_node = rclpy.create_node("genie4d_view", context=rclpy_context)
    pub_node = rclpy.create_node("view_test_pub", context=rclpy_context)
    bridge = FoxgloveBridge(bridge_node, "127.0.0.1", 0)
    assert bridge.url().startswith("ws://127.0.0.1:") and bridge.port > 0
    executor = SingleThreadedExecutor(context=rclpy_context)
    executor.add_node(bridge_node)
    executor.add_node(pub_node)
    stop = threading.Event()
    spinner = threading.Thread(target=lambda: [executor.spin_once(timeout_sec=0.05) for _ in iter(stop.is_set, True)],
                               daemon=True)
    spinner.start()

    img = Image(height=3, width=4, encoding="mono8", step=4, data=bytes(range(12)))
    img.header.stamp, img.header.frame_id = time_from_ns(t_ns), "camera_optical_frame"
    odom = Odometry(child_frame_id="base_link")
    odom.header.stamp, odom.header.frame_id = time_from_ns(t_ns), "odom"
    odom.pose.pose.position.x, odom.pose.pose.orientation.w = 1.25, 1.0
    path = Path()
    path.header.stamp, path.header.frame_id = time_from_ns(t_ns), "odom"
    for k in range(3):
        ps = PoseStamped()
        ps.pose.position.y, ps.pose.orientation.w = 0.5 * k, 1.0
        path.poses.append(ps)
    tf = TransformStamped(child_frame_id="base_link")
    tf.header.stamp, tf.header.frame_id = time_from_ns(t_ns), "odom"
    tf.transform.translation.z, tf.transform.rotation.w = 2.0, 1.0
    pts = np.zeros(5, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("t", "<f4"), ("label", "<u2")])
    pts["x"] = np.arange(5)
    cloud = structured_to_cloud(pts, "map", t_ns)
    pubs = [(pub_node.create_publisher(Image, "camera/image_raw", 10), img),
            (pub_node.create_publisher(Odometry, "genie4d/odometry", 10), odom),
            (pub_node.create_publisher(Path, "genie4d/path", 10), path),
            (pub_node.create_publisher(TFMessage, "/tf", 10), TFMessage(transforms=[tf])),
            (pub_node.create_publisher(type(cloud), "genie4d/points4d", 10), cloud)]
    wanted = {"/camera/image_raw": "foxglove.RawImage", "/genie4d/odometry": "foxglove.PoseInFrame",
              "/genie4d/path": "foxglove.PosesInFrame", "/tf": "foxglove.FrameTransforms",
              "/genie4d/points4d": "foxglove.PointCloud"}
    client = WsClient(bridge.port)
    try:
        channels: dict[str, dict] = {}
        server_info = None
        deadline = time.monotonic() + 10
        while len(channels) < len(wanted) and time.monotonic() < deadline:
            op, payload = client.recv()
            if op == 0x1:
                msg = json.loads(payload)
                if msg["op"] == "serverInfo":
                    server_info = msg
                elif msg["op"] == "advertise":
                    channels.update({c["topic"]: c for c in msg["channels"] if c["topic"] in wanted})
        assert server_info is not None and set(channels) == set(wanted)
        schemas: dict[str, dict[str, tuple[int, int]]] = {}
        for topic, c in channels.items():
            assert c["encoding"] == "protobuf" and c["schemaName"] == wanted[topic]
            schemas.update(message_fields(base64.b64decode(c["schema"])))
        decode = Decoder(schemas)
        sub_ids = {i + 1: topic for i, topic in enumerate(channels)}
        client.send_json({"op": "subscribe",
                          "subscriptions": [{"id": i, "channelId": channels[t]["id"]} for i, t in sub_ids.items()]})
        got: dict[str, tuple[int, bytes]] = {}
        deadline = time.monotonic() + 20
        next_pub = 0.0
        client.sock.settimeout(0.2)
        while len(got) < len(wanted) and time.monotonic() < deadline:
            if time.monotonic() > next_pub:  # until DDS matched and the subscription is active
                for pub, m in pubs:
                    pub.publish(m)
                next_pub = time.monotonic() + 0.3
            try:
                op, payload = client.recv()
            except TimeoutError:
                continue
            if op == 0x2 and payload[0] == 0x01:
                sub, log_time = struct.unpack_from("<IQ", payload, 1)
                got.setdefault(sub_ids[sub], (log_time, payload[13:]))
        assert set(got) == set(wanted), f"received {sorted(got)}; bridge counts {bridge.counts}"
    finally:
        client.close()
        stop.set()
        spinner.join(timeout=5)
        bridge.close()
        executor.shutdown()
        bridge_node.destroy_node()
        pub_node.destroy_node()

    for _topic, (log_time, _) in got.items():
        assert log_time == t_ns, "messages are logged at their header stamp"
    im = decode("foxglove.RawImage", got["/camera/image_raw"][1])
    assert im["width"] == [4] and im["height"] == [3] and im["step"] == [4]
    assert im["encoding"] == [b"mono8"] and im["frame_id"] == [b"camera_optical_frame"]
    assert im["data"] == [bytes(range(12))]
    ts = decode("google.protobuf.Timestamp", im["timestamp"][0])
    assert ts["seconds"] == [t_ns // 10**9] and ts["nanos"] == [t_ns % 10**9]
    pose = decode("foxglove.PoseInFrame", got["/genie4d/odometry"][1])
    assert pose["frame_id"] == [b"odom"]
    pos = decode("foxglove.Vector3", decode("foxglove.Pose", pose["pose"][0])["position"][0])
    assert pos["x"] == [1.25]
    poses = decode("foxglove.PosesInFrame", got["/genie4d/path"][1])["poses"]
    assert len(poses) == 3
    assert decode("foxglove.Vector3", decode("foxglove.Pose", poses[2])["position"][0])["y"] == [1.0]
    tfs = decode("foxglove.FrameTransforms", got["/tf"][1])["transforms"]
    t0 = decode("foxglove.FrameTransform", tfs[0])
    assert t0["parent_frame_id"] == [b"odom"] and t0["child_frame_id"] == [b"base_link"]
    assert decode("foxglove.Vector3", t0["translation"][0])["z"] == [2.0]
    pc = decode("foxglove.PointCloud", got["/genie4d/points4d"][1])
    assert pc["point_stride"] == [pts.dtype.itemsize] and pc["frame_id"] == [b"map"]
    names = [decode("foxglove.PackedElementField", f)["name"][0] for f in pc["fields"]]
    assert names == [b"x", b"y", b"z", b"t", b"label"]
    back = np.frombuffer(pc["data"][0], dtype=pts.dtype)
    assert np.array_equal(back["x"], pts["x"])


def test_layout_and_rviz_config_name_bridged_topics() -> None:
    from pathlib import Path

    import yaml

    from genie4d_ros.foxglove_bridge import TOPICS, channel_name

    root = Path(__file__).resolve().parents[2] / "config"
    bridged = {channel_name(t.ros_topic) for t in TOPICS}
    layout = json.loads((root / "foxglove_layout.json").read_text())
    used = set(layout["configById"]["3D!world"]["topics"]) | {
        v["imageMode"]["imageTopic"] for k, v in layout["configById"].items() if k.startswith("Image!")}
    assert used <= bridged, used - bridged
    rviz = yaml.safe_load((root / "genie4d.rviz").read_text())
    topics = {d["Topic"]["Value"] for d in rviz["Visualization Manager"]["Displays"] if "Topic" in d}
    assert topics <= bridged and {"/genie4d/path", "/camera/image_raw", "/genie4d/map"} <= topics
