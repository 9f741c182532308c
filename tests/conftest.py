"""Shared fixtures. For tests that use real rclpy over real DDS (tests/ros, tests/e2e): no import of rclpy here,
so tests/core runs without ROS.

Every test gets its own ROS_DOMAIN_ID and localhost-only discovery, so parallel runs on one machine never
see each other's traffic.
"""
from __future__ import annotations

import itertools
import os
from collections.abc import Iterator

import pytest

_counter = itertools.count()


def _next_domain_id() -> int:
    # 1..100 lie in the range every OS supports; mixing in the pid keeps two pytest runs apart
    return 1 + (os.getpid() * 7 + next(_counter)) % 100


@pytest.fixture
def ros_env(monkeypatch: pytest.MonkeyPatch, tmp_path) -> Iterator[dict[str, str]]:
    """Environment (also set in this process) with a private domain id; pass it to child processes."""
    monkeypatch.setenv("ROS_DOMAIN_ID", str(_next_domain_id()))
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    monkeypatch.setenv("ROS_LOG_DIR", str(tmp_path / "ros_log"))
    monkeypatch.delenv("RMW_IMPLEMENTATION", raising=False)
    yield dict(os.environ)


@pytest.fixture
def rclpy_context(ros_env):
    """An initialised rclpy context for this test, shut down afterwards."""
    import rclpy
    from rclpy.context import Context

    context = Context()
    rclpy.init(context=context)
    try:
        yield context
    finally:
        rclpy.try_shutdown(context=context)
