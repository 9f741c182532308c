"""genie4d/node_state on real DDS: a node reports loading, then ready with its counters; a watcher that joins late
still gets each node's newest state (transient local), and an unchanged state is re-published (heartbeat); 'busy'
holds while input is pending and for the quiet period after the last change; process_age_s is this process's age."""
from __future__ import annotations

import time

import pytest

pytestmark = pytest.mark.ros


def test_state_reaches_a_late_watcher_and_tracks_the_counters(ros_env, rclpy_context) -> None:
    import rclpy
    from rclpy.executors import SingleThreadedExecutor

    from genie4d_ros.health import HealthCounts, NodeHealth, StateWatcher

    counts = {"c": HealthCounts()}
    worker = rclpy.create_node("worker_a", context=rclpy_context)
    health = NodeHealth(worker, lambda: counts["c"])
    executor = SingleThreadedExecutor(context=rclpy_context)
    executor.add_node(worker)

    def spin(seconds: float, until=lambda: False) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end and not until():
            executor.spin_once(timeout_sec=0.02)

    watcher_node = rclpy.create_node("watcher", context=rclpy_context)
    executor.add_node(watcher_node)
    watcher = StateWatcher(watcher_node)
    spin(10, lambda: "worker_a" in watcher.states)
    assert watcher.not_ready(["worker_a", "nobody"]) == {"worker_a": "loading", "nobody": "never seen"}

    health.ready()
    spin(10, lambda: not watcher.not_ready(["worker_a"]))
    assert watcher.not_ready(["worker_a"]) == {}
    assert float(watcher.states["worker_a"]["ready_after_s"]) > 0

    counts["c"] = HealthCounts(messages_in=3, messages_out=2, dropped=1, pending=1)
    spin(5, lambda: watcher.states["worker_a"]["messages_in"] == "3")
    st = watcher.states["worker_a"]
    assert (st["messages_out"], st["dropped"], st["pending"]) == ("2", "1", "1")
    assert watcher.busy(["worker_a"], quiet_s=0.0) == ["worker_a"]  # input pending
    counts["c"] = HealthCounts(messages_in=3, messages_out=3, dropped=1, pending=0)
    spin(5, lambda: watcher.states["worker_a"]["pending"] == "0")
    assert watcher.busy(["worker_a"], quiet_s=5.0) == ["worker_a"]  # changed less than 5 s ago
    spin(0.6)
    assert watcher.busy(["worker_a"], quiet_s=0.5) == []

    # a second watcher that joins now gets the newest state at once (transient local, depth 1 per publisher)
    late_node = rclpy.create_node("late_watcher", context=rclpy_context)
    executor.add_node(late_node)
    late = StateWatcher(late_node)
    spin(10, lambda: "worker_a" in late.states)
    assert late.states["worker_a"]["state"] == "ready" and late.states["worker_a"]["messages_out"] == "3"

    # with nothing changing, the state is still re-published (a heartbeat repairs a latched state that was missed)
    from diagnostic_msgs.msg import DiagnosticStatus

    from genie4d_ros.health import HEARTBEAT_S, STATE_TOPIC, WATCH_QOS
    beats: list[float] = []
    late_node.create_subscription(DiagnosticStatus, STATE_TOPIC, lambda m: beats.append(time.monotonic()), WATCH_QOS)
    spin(1.0)
    n0 = len(beats)
    spin(3 * HEARTBEAT_S + 0.5)
    assert len(beats) - n0 >= 3
    executor.shutdown()
    for n in (worker, watcher_node, late_node):
        n.destroy_node()


def test_process_age_is_this_process_age() -> None:
    from genie4d_ros.health import process_age_s

    a = process_age_s()
    time.sleep(0.2)
    assert 0.15 < process_age_s() - a < 1.0 and a > 0
