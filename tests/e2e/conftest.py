from __future__ import annotations

import itertools
import os

import pytest

_counter = itertools.count()


@pytest.fixture
def ros_env(monkeypatch: pytest.MonkeyPatch, tmp_path) -> dict[str, str]:
    """A private ROS domain with localhost discovery for one end-to-end run."""
    monkeypatch.setenv("ROS_DOMAIN_ID", str(1 + (os.getpid() * 11 + next(_counter) + 50) % 100))
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    monkeypatch.setenv("ROS_LOG_DIR", str(tmp_path / "ros_log"))
    return dict(os.environ)
