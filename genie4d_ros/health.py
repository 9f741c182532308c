"""Node readiness and health on one latched topic, ``genie4d/node_state`` (diagnostic_msgs/DiagnosticStatus).

Every genie4d node owns a :class:`NodeHealth`. It publishes ``state = loading`` as soon as the node exists (before a
model or torch is imported), ``state = ready`` once the node processes input, and then a new message whenever its
counters change (checked every 0.2 s), and at least every :data:`HEARTBEAT_S` seconds even without a change. The QoS
is transient local with depth 1 per publisher, so a late subscriber gets each node's newest state at once; the
heartbeat repairs a latched state that discovery missed. ``name`` is the node name; ``level`` is OK when ready,
WARN while loading; ``values`` hold:

- ``state``: ``loading`` | ``ready``
- ``ready_after_s``: seconds from the process start to ready (empty while loading)
- ``messages_in`` / ``messages_out``: inputs taken / outputs published so far
- ``dropped``: inputs dropped so far (queue full, bad input), also counted by cause on ``/diagnostics``
- ``pending``: inputs received and not yet processed (queued or in flight)
- ``pid``

:class:`StateWatcher` is the reading side: the bag replay waits on it until the graph is ready, and waits after the
replay until the graph is idle (every node ``pending == 0`` and no counter moved for a quiet period).
"""
from __future__ import annotations

import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

from diagnostic_msgs.msg import DiagnosticStatus, KeyValue
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

STATE_TOPIC = "genie4d/node_state"
STATE_QOS = QoSProfile(depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL, reliability=ReliabilityPolicy.RELIABLE)
WATCH_QOS = QoSProfile(depth=50, durability=DurabilityPolicy.TRANSIENT_LOCAL, reliability=ReliabilityPolicy.RELIABLE)
TICK_S = 0.2
HEARTBEAT_S = 1.0  # the state is re-published at least this often


@dataclass(frozen=True)
class HealthCounts:
    """What a node reports about its work so far."""

    messages_in: int = 0
    messages_out: int = 0
    dropped: int = 0
    pending: int = 0


def process_age_s() -> float:
    """Seconds since this process started (Linux /proc; the time since this module was imported elsewhere)."""
    try:
        with open("/proc/self/stat") as fh:
            start_ticks = float(fh.read().rpartition(")")[2].split()[19])
        with open("/proc/uptime") as fh:
            uptime_s = float(fh.read().split()[0])
        return max(0.0, uptime_s - start_ticks / os.sysconf("SC_CLK_TCK"))
    except (OSError, ValueError, IndexError):
        return time.monotonic() - _IMPORTED_AT


_IMPORTED_AT = time.monotonic()


class NodeHealth:
    """Publishes one node's state on :data:`STATE_TOPIC`. ``counts()`` is called from the executor thread."""

    def __init__(self, node, counts: Callable[[], HealthCounts]) -> None:
        self._node, self._counts = node, counts
        self._pub = node.create_publisher(DiagnosticStatus, STATE_TOPIC, STATE_QOS)
        self._lock = threading.Lock()
        self.ready_after_s: float | None = None
        self._last: tuple | None = None
        self._published_at = 0.0
        self._publish("loading", HealthCounts())

    def ready(self) -> None:
        """The node processes input from now on (call at the end of its set-up)."""
        self.ready_after_s = round(process_age_s(), 2)
        self._node.get_logger().info(f"ready after {self.ready_after_s:.1f} s")
        self._publish("ready", self._counts())
        self._node.create_timer(TICK_S, self._tick)

    def _tick(self) -> None:
        counts = self._counts()
        if ((counts.messages_in, counts.messages_out, counts.dropped, counts.pending) != self._last
                or time.monotonic() - self._published_at >= HEARTBEAT_S):
            self._publish("ready", counts)

    def _publish(self, state: str, c: HealthCounts) -> None:
        with self._lock:
            self._last = (c.messages_in, c.messages_out, c.dropped, c.pending)
            values = {"state": state, "ready_after_s": "" if self.ready_after_s is None else self.ready_after_s,
                      "messages_in": c.messages_in, "messages_out": c.messages_out, "dropped": c.dropped,
                      "pending": c.pending, "pid": os.getpid()}
            msg = DiagnosticStatus(level=DiagnosticStatus.OK if state == "ready" else DiagnosticStatus.WARN,
                                   name=self._node.get_name(), message=state, hardware_id=str(os.getpid()),
                                   values=[KeyValue(key=k, value=str(v)) for k, v in values.items()])
            self._pub.publish(msg)
            self._published_at = time.monotonic()


def state_values(msg: DiagnosticStatus) -> dict[str, str]:
    """The ``values`` of a node_state message as a dict."""
    return {kv.key: kv.value for kv in msg.values}


class StateWatcher:
    """Subscribes to :data:`STATE_TOPIC` and keeps the newest state of every node (thread-safe)."""

    def __init__(self, node) -> None:
        self._lock = threading.Lock()
        self.states: dict[str, dict[str, str]] = {}
        self.changed_at: dict[str, float] = {}  # monotonic time of each node's last change
        node.create_subscription(DiagnosticStatus, STATE_TOPIC, self._on_state, WATCH_QOS)

    def _on_state(self, msg: DiagnosticStatus) -> None:
        values = state_values(msg)
        with self._lock:
            if self.states.get(msg.name) != values:
                self.changed_at[msg.name] = time.monotonic()
            self.states[msg.name] = values

    def not_ready(self, names: list[str]) -> dict[str, str]:
        """Nodes of ``names`` that are not ready: name -> their last state ('never seen' when none arrived)."""
        with self._lock:
            return {n: self.states.get(n, {}).get("state", "never seen") for n in names
                    if self.states.get(n, {}).get("state") != "ready"}

    def busy(self, names: list[str], quiet_s: float) -> list[str]:
        """Nodes of ``names`` with pending input, or whose counters changed in the last ``quiet_s`` seconds."""
        now = time.monotonic()
        with self._lock:
            return [n for n in names if self.states.get(n, {}).get("pending", "0") != "0"
                    or now - self.changed_at.get(n, -1e9) < quiet_s]
