"""The genie4d CLI and `genie4d doctor`, run as a user runs them (the console script, a real DDS self-test)."""
from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from genie4d_ros import cli, doctor

pytestmark = pytest.mark.ros

GENIE4D = shutil.which("genie4d") or str(Path(sys.executable).with_name("genie4d"))


def run_cli(args: list[str], env: dict[str, str], timeout: float = 120.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run([GENIE4D, *args], env=env, capture_output=True, text=True, timeout=timeout)


def test_help_on_every_subcommand(ros_env) -> None:
    top = run_cli(["--help"], ros_env)
    assert top.returncode == 0
    for name in cli.SUBCOMMANDS:
        assert name in top.stdout
        sub = run_cli([name, "--help"], ros_env)
        assert sub.returncode == 0, sub.stderr
        assert f"genie4d {name}" in sub.stdout


def test_unknown_subcommand_is_refused(ros_env) -> None:
    proc = run_cli(["no-such-command"], ros_env)
    assert proc.returncode == 2
    assert "invalid choice" in proc.stderr


def test_doctor_passes_here(ros_env) -> None:
    proc = run_cli(["doctor"], ros_env)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "all" in proc.stdout and "checks passed" in proc.stdout
    for name in ("torch", "gtsam", "cv2", "rclpy", "rmw", "genie4d_msgs.msg", "tf2_msgs.msg", "dds self-test"):
        assert any(line.startswith(f"ok   {name} ") for line in proc.stdout.splitlines()), name


def test_doctor_fails_clearly_on_unknown_rmw(ros_env) -> None:
    proc = run_cli(["doctor"], {**ros_env, "RMW_IMPLEMENTATION": "rmw_nonexistent"})
    assert proc.returncode == 1
    assert "FAIL rmw choice" in proc.stdout
    assert "RMW_IMPLEMENTATION=rmw_nonexistent is not installed" in proc.stdout
    assert "check(s) failed" in proc.stdout


def test_doctor_fails_clearly_without_home(ros_env) -> None:
    env = {k: v for k, v in ros_env.items() if k not in ("HOME", "ROS_LOG_DIR", "ROS_HOME")}
    proc = run_cli(["doctor"], env)
    assert proc.returncode == 1
    assert "neither HOME nor ROS_LOG_DIR is set" in proc.stdout


def test_doctor_json_output(ros_env) -> None:
    import json

    proc = run_cli(["doctor", "--json"], ros_env)
    checks = json.loads(proc.stdout)
    assert {"name", "ok", "detail"} <= set(checks[0])
    assert proc.returncode == (0 if all(c["ok"] for c in checks) else 1)


def test_format_report_counts_failures() -> None:
    report = doctor.format_report([doctor.Check("a", True, "fine"), doctor.Check("b", False, "broken")])
    assert report.splitlines()[1].startswith("FAIL b")
    assert report.endswith("1 check(s) failed: b")


def test_installed_rmw_implementations_lists_fastrtps() -> None:
    assert "rmw_fastrtps_cpp" in doctor.installed_rmw_implementations()
