"""Helpers shared by the ROS, end-to-end and fault tests: small recordings, spinning beside a child process."""
from __future__ import annotations

import json
import shutil
import time
from dataclasses import replace

import numpy as np

from genie4d_core.io import open_writer
from genie4d_core.io.calibration import euroc_cam0
from genie4d_core.types import ImageFrame, ImuNoise, ImuSample

T0 = 1_403_636_579_763_555_584


def write_bag(path, n_imu=120, bad_imu_at=None):
    cam = replace(euroc_cam0(), width=64, height=48, fx=45.0, fy=45.0, cx=32.0, cy=24.0)
    rng = np.random.default_rng(0)
    imu, images = [], []
    with open_writer("mcap", path, {"cam0": cam}, ImuNoise()) as w:
        for i in range(n_imu):
            t = T0 + i * 5_000_000
            gyro = np.array([np.nan, 0, 0]) if i == bad_imu_at else rng.normal(size=3)
            s = ImuSample(t, gyro, rng.normal(size=3), "imu0")
            w.write(s)
            if i != bad_imu_at:
                imu.append(s)
            if i % 10 == 0:
                f = ImageFrame(t, rng.integers(0, 256, (48, 64), dtype=np.uint8), "mono8", "cam0", "cam0")
                w.write(f)
                w.write(ImageFrame(t, rng.uniform(1, 5, (48, 64)).astype(np.float32), "32FC1", "depth", "cam0"))
                images.append(f)
    return cam, imu, images


def spin_while_running(executor, proc, timeout_s: float, linger_s: float = 1.0) -> None:
    """Spin ``executor`` until the child process ``proc`` exits (or ``timeout_s``), then ``linger_s`` more so that
    the last messages it sent are taken."""
    import time

    deadline = time.monotonic() + timeout_s
    while proc.poll() is None and time.monotonic() < deadline:
        executor.spin_once(timeout_sec=0.05)
    end = time.monotonic() + linger_s
    while time.monotonic() < end:
        executor.spin_once(timeout_sec=0.05)


def run_node_collecting(executor, node, args: list[str], env: dict, timeout_s: float = 60.0,
                        linger_s: float = 1.0) -> tuple[int, str]:
    """Run ``python -m <args>`` as a child process while ``executor`` spins our listener ``node``, then stop it (if
    it has not exited), shut the executor down and destroy the node. Returns (exit code, the child's output)."""
    import subprocess
    import sys

    proc = subprocess.Popen([sys.executable, "-m", *args], env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True)
    try:
        spin_while_running(executor, proc, timeout_s, linger_s)
    finally:
        if proc.poll() is None:
            proc.terminate()
        out = proc.communicate(timeout=10)[0]
        executor.shutdown()
        node.destroy_node()
    return proc.returncode, out


CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser") or shutil.which("google-chrome")


class Cdp:
    def __init__(self, ws_url: str):
        from websockets.sync.client import connect

        self.ws = connect(ws_url, proxy=None, max_size=None, legacy=True)
        self.n = 0

    def call(self, method: str, **params):
        self.n += 1
        self.ws.send(json.dumps({"id": self.n, "method": method, "params": params}))
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline:
            msg = json.loads(self.ws.recv(timeout=20))
            if msg.get("id") == self.n:
                if "error" in msg:
                    raise RuntimeError(f"{method}: {msg['error']}")
                return msg.get("result", {})
        raise TimeoutError(method)

    def js(self, expr: str):
        r = self.call("Runtime.evaluate", expression=expr, awaitPromise=True, returnByValue=True, userGesture=True)
        if "exceptionDetails" in r:
            raise RuntimeError(f"{expr}: {r['exceptionDetails']}")
        return r["result"].get("value")


def open_capture_page(server_port: int, token: str):
    """Headless Chromium (fake camera) on the capture server's web client; returns (process, profile dir, Cdp)."""
    import subprocess
    import tempfile
    import urllib.request
    from pathlib import Path

    profile = tempfile.mkdtemp(prefix="g4d-chromium-")
    proc = subprocess.Popen([CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu",
                             "--use-fake-device-for-media-stream", "--use-fake-ui-for-media-stream",
                             "--disable-background-networking", "--disable-component-update", "--no-first-run",
                             "--remote-debugging-port=0", "--remote-debugging-address=127.0.0.1",
                             f"--user-data-dir={profile}", "about:blank"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    port_file = Path(profile) / "DevToolsActivePort"
    deadline = time.monotonic() + 30
    while not (port_file.exists() and port_file.read_text().strip()) and time.monotonic() < deadline:
        time.sleep(0.1)
    port = int(port_file.read_text().split()[0])
    pages = json.loads(urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=10).read())
    cdp = Cdp(next(p for p in pages if p["type"] == "page")["webSocketDebuggerUrl"])
    cdp.call("Page.enable")
    cdp.call("Page.navigate", url=f"http://127.0.0.1:{server_port}/#token={token}")
    deadline = time.monotonic() + 15
    while cdp.js("document.readyState + (window.genie4dCapture ? '1' : '0')") != "complete1":
        assert time.monotonic() < deadline, "page did not load"
        time.sleep(0.1)
    return proc, profile, cdp


def start_phone_stream(cdp) -> None:
    """Inject DeviceMotion at 100 Hz (accel y 9.7 m/s², rates 10/20/30 deg/s), press start, wait, lock intrinsics."""
    cdp.js("""window.__motion = setInterval(() => window.dispatchEvent(new DeviceMotionEvent('devicemotion', {
                accelerationIncludingGravity: {x: 0.1, y: 9.7, z: 0.3}, rotationRate: {alpha: 10, beta: 20,
                gamma: 30}, interval: 10})), 10); true""")
    cdp.js("document.getElementById('start').click(); true")
    deadline = time.monotonic() + 15
    while cdp.js("document.getElementById('intrinsics').disabled"):
        assert time.monotonic() < deadline, cdp.js("document.getElementById('error').textContent")
        time.sleep(0.1)
    assert float(cdp.js("document.getElementById('fx').value")) > 0
    cdp.js("document.getElementById('lock').click(); true")


def close_browser(proc, profile: str) -> None:
    import subprocess

    proc.terminate()
    try:
        proc.wait(10)
    except subprocess.TimeoutExpired:
        proc.kill()
    shutil.rmtree(profile, ignore_errors=True)


def write_video(path, frames: int = 12, size=(96, 64), fps: float = 20.0) -> list[np.ndarray]:
    """Write an MJPG .avi whose frame k has mean brightness growing with k (so order can be checked after decoding)."""
    import cv2

    w, h = size
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, (w, h))
    assert writer.isOpened()
    out = []
    for k in range(frames):
        img = np.full((h, w, 3), 10 + 18 * k, np.uint8)
        img[:, : w // 2, 2] = 200  # a red left half (BGR), to check the channel order
        writer.write(img)
        out.append(img)
    writer.release()
    return out
