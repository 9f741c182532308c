"""Parameters declared from the typed schema (genie4d_ros.params): descriptors with descriptions, ranges and
read-only flags on a real rclpy node; overrides validated; a bad value makes the node exit 2 naming the parameter."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from genie4d_core.config import VigsSlamSettings, flatten
from genie4d_core.errors import ConfigError

pytestmark = pytest.mark.ros

REPO = Path(__file__).resolve().parents[2]


def test_declare_settings_descriptors_and_overrides(rclpy_context) -> None:
    from rclpy.node import Node
    from rclpy.parameter import Parameter

    from genie4d_ros.params import declare_settings

    node = Node("vigs_slam", context=rclpy_context, parameter_overrides=[
        Parameter("map.downscale", Parameter.Type.INTEGER, 4), Parameter("imu_rate_hz", Parameter.Type.DOUBLE, 400.0)])
    try:
        settings = declare_settings(node, VigsSlamSettings)
        assert settings.map.downscale == 4 and settings.imu_rate_hz == 400.0 and settings.map.enable is True
        names = [s.name for s in flatten(VigsSlamSettings)]
        described = node.describe_parameters(names)
        by_name = dict(zip(names, described, strict=True))
        rate = by_name["imu_rate_hz"]
        assert "IMU sample rate" in rate.description and "[Hz]" in rate.description and rate.read_only
        assert rate.floating_point_range[0].from_value == 1.0 and rate.floating_point_range[0].to_value == 1e5
        q = by_name["map.queue_depth"]
        assert q.integer_range[0].from_value == 1 and q.integer_range[0].to_value == 100
        assert node.get_parameter("gyro_noise_density").value == VigsSlamSettings().gyro_noise_density
        # read-only: refused at run time instead of silently ignored
        result = node.set_parameters([Parameter("path_length", Parameter.Type.INTEGER, 10)])[0]
        assert not result.successful
    finally:
        node.destroy_node()


@pytest.mark.parametrize(("override", "message"), [
    (("map.queue_depth", 0), "map.queue_depth"),
    (("imu_rate_hz", 200), "imu_rate_hz: expected float"),
])
def test_declare_settings_refuses_bad_overrides(rclpy_context, override, message) -> None:
    from rclpy.node import Node
    from rclpy.parameter import Parameter

    from genie4d_ros.params import declare_settings

    name, value = override
    kind = Parameter.Type.INTEGER
    node = Node("vigs_slam", context=rclpy_context, parameter_overrides=[Parameter(name, kind, value)])
    try:
        with pytest.raises(ConfigError, match=message.replace(".", r"\.")):
            declare_settings(node, VigsSlamSettings)
    finally:
        node.destroy_node()


def test_node_exits_2_on_a_bad_parameter_and_accepts_the_presets(ros_env) -> None:
    proc = subprocess.run([sys.executable, "-m", "genie4d_ros.nodes.vigs_slam", "--ros-args", "-p",
                           "map.downscale:=0"], env=ros_env, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "map.downscale" in proc.stderr, proc.stderr
    for preset in ("euroc", "tum", "phone"):
        proc = subprocess.run([sys.executable, "-m", "genie4d_ros.nodes.ingest", "--ros-args", "--params-file",
                               str(REPO / "config" / f"{preset}.yaml")], env=ros_env, capture_output=True, text=True,
                              timeout=60)
        # every preset parameter is accepted; the node then stops at the missing recording path
        assert proc.returncode == 2 and "parameter 'path' is required" in proc.stderr, proc.stderr
