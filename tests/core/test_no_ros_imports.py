"""genie4d_core must import with no ROS 2 on the machine: every module is imported in a fresh interpreter
whose import system refuses rclpy, rosidl, ament and every *_msgs / *_srvs package."""
from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]

BLOCKER = textwrap.dedent(
    """
    import importlib.abc, pkgutil, sys

    BLOCKED_PREFIXES = ("rclpy", "rosidl", "rpyutils", "ament_index_python", "builtin_interfaces",
                        "rosgraph_msgs", "genie4d_ros")
    BLOCKED_SUFFIXES = ("_msgs", "_srvs", "_interfaces")

    class RosBlocker(importlib.abc.MetaPathFinder):
        def find_spec(self, name, path=None, target=None):
            top = name.split(".")[0]
            if top.startswith(BLOCKED_PREFIXES) or top.endswith(BLOCKED_SUFFIXES):
                raise ImportError(f"genie4d_core imported the ROS module {name!r}")
            return None

    sys.meta_path.insert(0, RosBlocker())
    import genie4d_core
    names = [m.name for m in pkgutil.walk_packages(genie4d_core.__path__, "genie4d_core.")]
    for name in names:
        __import__(name)
    print(len(names) + 1, "modules")
    """
)


def test_genie4d_core_imports_without_ros() -> None:
    proc = subprocess.run([sys.executable, "-c", BLOCKER], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert "modules" in proc.stdout


def test_blocker_really_blocks() -> None:
    """The blocker would catch a ROS import (so the test above can fail)."""
    code = BLOCKER.replace("import genie4d_core\n", "import genie4d_core\nimport std_msgs.msg\n", 1)
    proc = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert proc.returncode != 0
    assert "imported the ROS module 'std_msgs'" in proc.stderr
