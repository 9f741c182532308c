"""Build the package the ROS way: `colcon build --base-paths msg_defs .` (colcon from PyPI, against the venv's
ROS 2 wheels) in a temporary workspace, then import the installed result from that workspace."""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = [pytest.mark.ros, pytest.mark.colcon]

REPO = Path(__file__).resolve().parents[2]


def tracked_files() -> list[str]:
    proc = subprocess.run(["git", "ls-files", "--cached", "--others", "--exclude-standard"], cwd=REPO,
                          capture_output=True, text=True, check=True)
    return [line for line in proc.stdout.splitlines() if line and (REPO / line).is_file()]


def test_colcon_build_and_import(tmp_path) -> None:
    if shutil.which("git") is None:
        pytest.skip("git is needed to list the package's files")
    src = tmp_path / "src" / "genie4d"
    for rel in tracked_files():
        (src / rel).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(REPO / rel, src / rel)
    venv = Path(sys.prefix)
    env = {**os.environ, "PATH": f"{venv / 'bin'}{os.pathsep}{os.environ['PATH']}",
           "CMAKE_PREFIX_PATH": str(venv), "AMENT_PREFIX_PATH": str(venv)}
    build = subprocess.run(
        [str(venv / "bin" / "colcon"), "build", "--base-paths", str(src / "msg_defs"), str(src),
         "--cmake-args", f"-DPython3_EXECUTABLE={sys.executable}", "-DBUILD_TESTING=OFF"],
        cwd=tmp_path, env=env, capture_output=True, text=True, timeout=900)
    assert build.returncode == 0, build.stdout[-4000:] + build.stderr[-4000:]
    assert "2 packages finished" in build.stdout
    install = tmp_path / "install"
    check = subprocess.run(
        ["bash", "-c", f"source {install}/setup.bash && python -c "
         "'import genie4d_msgs.msg as m, genie4d_ros.cli as c; from tf2_msgs.msg import TFMessage; "
         "print(m.__file__); print(c.__file__); print(m.ActionToken(action=1).action)' && "
         f"{install}/genie4d/lib/genie4d/genie4d --help"],
        cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120)
    assert check.returncode == 0, check.stderr
    lines = check.stdout.splitlines()
    assert lines[0].startswith(str(install / "genie4d_msgs")), lines[0]
    assert lines[1].startswith(str(install / "genie4d")), lines[1]
    assert lines[2] == "1"
    assert "usage: genie4d" in check.stdout
    assert (install / "genie4d" / "share" / "ament_index" / "resource_index" / "packages" / "genie4d").exists()
