"""``genie4d doctor``: is this machine ready to run genie4d?

Checks, in order: Python, the ROS-free libraries (numpy, torch, GTSAM, OpenCV, rosbags, mcap), the ROS log
directory, the RMW implementation, rclpy, the message packages (ours and tf2_msgs included), and a
publish/subscribe round trip over DDS between two processes. Everything ROS runs in a child process
(:mod:`genie4d_ros.ros_probe`) because rcl *exits the process* on some misconfigurations (an unknown
``RMW_IMPLEMENTATION`` makes ``import rclpy`` call ``exit(102)``); the doctor turns that into a finding.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from dataclasses import asdict, dataclass
from pathlib import Path

from genie4d_core import envinfo

MIN_PYTHON = (3, 10)


@dataclass(frozen=True)
class Check:
    """One line of the doctor's report."""

    name: str
    ok: bool
    detail: str


def installed_rmw_implementations() -> list[str]:
    """RMW implementations registered in the ament index of this prefix and of ``AMENT_PREFIX_PATH``."""
    prefixes = [Path(sys.prefix)] + [Path(p) for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]
    found: set[str] = set()
    for prefix in prefixes:
        index = prefix / "share" / "ament_index" / "resource_index" / "rmw_typesupport"
        if index.is_dir():
            found.update(p.name for p in index.iterdir() if p.name.startswith("rmw_"))
    found.discard("rmw_implementation")  # the dispatcher, not an implementation
    return sorted(found)


def check_python() -> Check:
    ok = sys.version_info[:2] >= MIN_PYTHON
    need = ".".join(map(str, MIN_PYTHON))
    return Check("python", ok, envinfo.python_version() + ("" if ok else f" (genie4d needs >= {need})"))


def check_core_libraries() -> list[Check]:
    return [
        Check(s.name, s.ok, s.version if s.ok else f"{s.error} (pip install {s.distribution})")
        for s in envinfo.core_library_statuses()
    ]


def check_log_dir() -> Check:
    if os.environ.get("ROS_LOG_DIR"):
        return Check("ros log dir", True, f"ROS_LOG_DIR={os.environ['ROS_LOG_DIR']}")
    if os.environ.get("ROS_HOME"):
        return Check("ros log dir", True, f"ROS_HOME={os.environ['ROS_HOME']}")
    if os.environ.get("HOME"):
        return Check("ros log dir", True, f"{os.environ['HOME']}/.ros/log")
    return Check("ros log dir", False, "neither HOME nor ROS_LOG_DIR is set: rclpy.init() would fail; set one of them")


def check_rmw_choice() -> Check:
    installed = installed_rmw_implementations()
    wanted = os.environ.get("RMW_IMPLEMENTATION")
    if wanted is None:
        listed = ", ".join(installed) or "none found in the ament index"
        return Check("rmw choice", True, f"default (installed: {listed})")
    if installed and wanted not in installed:
        return Check(
            "rmw choice",
            False,
            f"RMW_IMPLEMENTATION={wanted} is not installed (installed: {', '.join(installed)}); "
            f"unset it or install ros-{wanted.replace('_', '-')}",
        )
    return Check("rmw choice", True, f"RMW_IMPLEMENTATION={wanted}")


def run_ros_probe(timeout_s: float) -> list[Check]:
    """Run :mod:`genie4d_ros.ros_probe` in a child process and turn its JSON lines (or its death) into checks."""
    cmd = [sys.executable, "-m", "genie4d_ros.ros_probe", "--timeout-s", str(timeout_s)]
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s + 30.0)
    except subprocess.TimeoutExpired:
        return [Check("ros probe", False, f"no answer within {timeout_s + 30.0:.0f} s (DDS hung?)")]
    checks: list[Check] = []
    for line in proc.stdout.splitlines():
        if line.startswith("{"):
            try:
                checks.append(Check(**json.loads(line)))
            except (TypeError, ValueError):
                continue
    if proc.returncode != 0 and all(c.ok for c in checks):
        tail = " | ".join(line.strip() for line in proc.stderr.strip().splitlines()[-3:])
        checks.append(Check("ros probe", False, f"the ROS probe process exited with {proc.returncode}: {tail}"))
    return checks


def run_checks(timeout_s: float = 20.0) -> list[Check]:
    checks = [check_python(), *check_core_libraries(), check_log_dir(), check_rmw_choice()]
    checks.extend(run_ros_probe(timeout_s))
    return checks


def format_report(checks: list[Check]) -> str:
    width = max(len(c.name) for c in checks)
    lines = [f"{'ok' if c.ok else 'FAIL':<4} {c.name:<{width}}  {c.detail}" for c in checks]
    failed = [c.name for c in checks if not c.ok]
    if failed:
        lines.append(f"genie4d doctor: {len(failed)} check(s) failed: {', '.join(failed)}")
    else:
        lines.append(f"genie4d doctor: all {len(checks)} checks passed")
    return "\n".join(lines)


def cmd_doctor(args: argparse.Namespace) -> int:
    checks = run_checks(args.timeout_s)
    if args.json:
        print(json.dumps([asdict(c) for c in checks], indent=2))
    else:
        print(format_report(checks))
    return 0 if all(c.ok for c in checks) else 1


def register(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--timeout-s", type=float, default=20.0, help="time allowed for the DDS round trip (seconds)")
    parser.add_argument("--json", action="store_true", help="print the checks as JSON instead of a table")
    parser.set_defaults(func=cmd_doctor)
