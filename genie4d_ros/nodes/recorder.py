"""``recorder`` node: records topics to an MCAP file as they arrive, without deserialising them.

Every topic the graph discovers (or the ``topics`` given) is subscribed with ``raw=True``; the CDR bytes go
straight into a chunked, zstd-compressed MCAP (ROS 2 profile, ``ros2msg`` schemas from the Kilted typestore plus
genie4d_msgs), so the file opens with rosbags, mcap and ``ros2 bag``. The subscription matches each publisher's
durability and reliability (``/tf_static`` stays latched). Chunks are closed as they fill, so a recorder killed
mid-run leaves a file that ``genie4d`` recovers up to the last complete chunk. An unwritable output is refused
at start with a clear error.
"""
from __future__ import annotations

import importlib
import sys
import threading
from collections import Counter
from pathlib import Path

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from mcap.writer import CompressionType
from mcap.writer import Writer as McapRawWriter
from rcl_interfaces.msg import ParameterDescriptor, ParameterType
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

from genie4d_core.errors import Genie4DError
from genie4d_core.io.typestore import ros2_typestore
from genie4d_ros.health import HealthCounts, NodeHealth
from genie4d_ros.nodes._main import run_node

DEFAULT_EXCLUDE = ("/rosout", "/parameter_events")


LARGE_TYPES = frozenset({"sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage", "sensor_msgs/msg/PointCloud2",
                         "genie4d_msgs/msg/Keyframe"})
"""Message types recorded with a shallow reader history (they are big); everything else gets a deep one."""


class RecorderNode(Node):
    def __init__(self, **kwargs):
        super().__init__("recorder", **kwargs)
        self.declare_parameter("output", "", ParameterDescriptor(description="MCAP file to write (must not exist)"))
        self.declare_parameter("topics", [""], ParameterDescriptor(
            type=ParameterType.PARAMETER_STRING_ARRAY, description="topics to record (empty: every topic)"))
        self.declare_parameter("exclude", list(DEFAULT_EXCLUDE), ParameterDescriptor(
            type=ParameterType.PARAMETER_STRING_ARRAY, description="topics never recorded"))
        self.declare_parameter("discovery_period_s", 0.5, ParameterDescriptor(description="topic scan period"))
        self.declare_parameter("chunk_size", 1 << 20, ParameterDescriptor(description="MCAP chunk size [bytes]"))
        output = self.get_parameter("output").value
        if not output:
            raise Genie4DError("recorder: parameter 'output' (an .mcap path) is required")
        self.output = Path(output)
        if self.output.suffix != ".mcap":
            raise Genie4DError(f"recorder: output must end in .mcap: {self.output}")
        if self.output.exists():
            raise Genie4DError(f"recorder: refusing to overwrite {self.output}")
        try:
            self.output.parent.mkdir(parents=True, exist_ok=True)
            self._file = open(self.output, "wb")  # closed in close()
        except OSError as exc:
            raise Genie4DError(f"recorder: cannot write {self.output}: {exc.strerror or exc}") from None
        self.wanted = {t for t in self.get_parameter("topics").value if t}
        self.exclude = set(self.get_parameter("exclude").value)
        self.store = ros2_typestore()
        self._mcap = McapRawWriter(self._file, chunk_size=int(self.get_parameter("chunk_size").value),
                                   compression=CompressionType.ZSTD)
        self._mcap.start(profile="ros2", library="genie4d recorder")
        self._lock = threading.Lock()
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._subs: dict[str, object] = {}
        self.counts: Counter = Counter()
        self.skipped_types: set[str] = set()
        self.write_error: str | None = None
        self._closed = False
        self.create_timer(float(self.get_parameter("discovery_period_s").value), self._discover)
        self.create_timer(1.0, self._publish_diagnostics)
        self.pub_diag = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self.health = NodeHealth(self, lambda: HealthCounts(messages_in=sum(self.counts.values())))
        self._discover()
        self.get_logger().info(f"recording to {self.output}")
        self.health.ready()

    def _qos_for(self, topic: str, msgtype: str) -> QoSProfile:
        """The publishers' reliability and durability; a deep reader history for small high-rate messages (IMU,
        clock, TF: 10 s of IMU at 200 Hz) so a recorder that stalls for a moment on a busy machine loses nothing,
        a shallower one for large messages (images, clouds: bounded memory)."""
        infos = self.get_publishers_info_by_topic(topic)
        latched = any(i.qos_profile.durability == DurabilityPolicy.TRANSIENT_LOCAL for i in infos)
        best_effort = infos and all(i.qos_profile.reliability == ReliabilityPolicy.BEST_EFFORT for i in infos)
        large = msgtype in LARGE_TYPES
        return QoSProfile(depth=10 if latched else (100 if large else 2000),
                          durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE,
                          reliability=ReliabilityPolicy.BEST_EFFORT if best_effort else ReliabilityPolicy.RELIABLE)

    def _discover(self) -> None:
        for topic, types in self.get_topic_names_and_types():
            if topic in self._subs or topic in self.exclude or (self.wanted and topic not in self.wanted):
                continue
            msgtype = types[0]
            if msgtype not in self.store.types:
                if msgtype not in self.skipped_types:
                    self.get_logger().warning(f"not recording {topic}: type {msgtype} has no known definition")
                    self.skipped_types.add(msgtype)
                continue
            pkg, kind, name = msgtype.split("/")
            try:
                cls = getattr(importlib.import_module(f"{pkg}.{kind}"), name)
            except (ImportError, AttributeError):
                self.skipped_types.add(msgtype)
                continue
            with self._lock:
                if msgtype not in self._schemas:
                    msgdef, _ = self.store.generate_msgdef(msgtype, ros_version=2)
                    self._schemas[msgtype] = self._mcap.register_schema(msgtype, "ros2msg", msgdef.encode())
                self._channels[topic] = self._mcap.register_channel(topic, "cdr", self._schemas[msgtype])
            self._subs[topic] = self.create_subscription(cls, topic, self._writer_for(topic),
                                                         self._qos_for(topic, msgtype), raw=True)
            self.get_logger().info(f"recording {topic} [{msgtype}]")

    def _writer_for(self, topic: str):
        def on_message(data: bytes, info) -> None:  # two parameters: rclpy passes the MessageInfo
            self._write(topic, data, info)

        return on_message

    def _write(self, topic: str, data: bytes, info) -> None:
        if self._closed or self.write_error:
            return
        # log_time: when DDS received the message (what latencies are measured on; the callback may run later,
        # and out of order across topics, on a busy machine), else the node's clock at the callback
        received = int(info.get("received_timestamp", 0)) if isinstance(info, dict) else 0
        log_time = received if received > 0 else self.get_clock().now().nanoseconds
        publish_time = int(info.get("source_timestamp", log_time)) if isinstance(info, dict) else log_time
        try:
            with self._lock:
                self._mcap.add_message(self._channels[topic], log_time=log_time, data=data,
                                       publish_time=publish_time, sequence=self.counts[topic])
            self.counts[topic] += 1
        except OSError as exc:  # disk full: stop writing, say so, keep the node (and the graph) alive
            self.write_error = f"{exc.strerror or exc}"
            self.get_logger().error(f"recording stopped, cannot write {self.output}: {self.write_error}")

    def _publish_diagnostics(self) -> None:
        level = DiagnosticStatus.ERROR if self.write_error else DiagnosticStatus.OK
        status = DiagnosticStatus(level=level, name="genie4d/recorder", hardware_id=str(self.output),
                                  message=self.write_error or f"{sum(self.counts.values())} messages")
        status.values = [KeyValue(key=t, value=str(n)) for t, n in sorted(self.counts.items())]
        msg = DiagnosticArray(status=[status])
        msg.header.stamp = self.get_clock().now().to_msg()
        self.pub_diag.publish(msg)

    def close(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
            try:
                self._mcap.finish()
            except OSError as exc:
                self.get_logger().error(f"could not finish {self.output}: {exc}")
            self._file.close()
        self.get_logger().info(f"wrote {sum(self.counts.values())} messages on {len(self.counts)} topics to "
                               f"{self.output}")


def main(argv: list[str] | None = None) -> int:
    return run_node("recorder", RecorderNode, argv)


if __name__ == "__main__":
    sys.exit(main())
