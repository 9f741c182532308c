"""The phone web client in a real headless Chromium (fake camera, synthetic DeviceMotion events), driven over the
DevTools protocol: it opens, locks the intrinsics, streams JPEG frames and IMU batches that the server accepts."""
from __future__ import annotations

import json
import shutil
import subprocess
import tempfile
import time
import urllib.request
from pathlib import Path

import pytest

from genie4d_core.capture.config import CaptureConfig
from genie4d_core.capture.server import CaptureServer
from genie4d_core.capture.session import CollectingSink

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser") or shutil.which("google-chrome")
WEB = Path(__file__).resolve().parents[3] / "genie4d_ros" / "web"
TOKEN = "browser-token-123456"
pytestmark = pytest.mark.skipif(CHROMIUM is None, reason="no chromium (apt-get install chromium)")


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


def test_web_client_streams_camera_and_motion() -> None:
    sink = CollectingSink()
    srv = CaptureServer(CaptureConfig(port=0, token=TOKEN, static_dir=WEB, max_frame_bytes=4 * 1024 * 1024), sink)
    srv.start()
    profile = tempfile.mkdtemp(prefix="g4d-chromium-")
    proc = subprocess.Popen([CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu",
                             "--use-fake-device-for-media-stream", "--use-fake-ui-for-media-stream",
                             "--disable-background-networking", "--disable-component-update", "--no-first-run",
                             "--remote-debugging-port=0", "--remote-debugging-address=127.0.0.1",
                             f"--user-data-dir={profile}", "about:blank"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        port_file = Path(profile) / "DevToolsActivePort"
        deadline = time.monotonic() + 30
        while not (port_file.exists() and port_file.read_text().strip()) and time.monotonic() < deadline:
            time.sleep(0.1)
        port = int(port_file.read_text().split()[0])
        pages = json.loads(urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=10).read())
        cdp = Cdp(next(p for p in pages if p["type"] == "page")["webSocketDebuggerUrl"])
        cdp.call("Page.enable")
        cdp.call("Page.navigate", url=f"http://127.0.0.1:{srv.port}/#token={TOKEN}")
        deadline = time.monotonic() + 15
        while cdp.js("document.readyState + (window.genie4dCapture ? '1' : '0')") != "complete1":
            assert time.monotonic() < deadline, "page did not load"
            time.sleep(0.1)
        assert cdp.js("document.getElementById('token').value") == TOKEN  # from the URL fragment, never sent
        # synthetic DeviceMotion at 100 Hz (what a phone's sensor fires), then the user's clicks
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
        deadline = time.monotonic() + 20
        while sink.counts["frames"] < 10 or sink.counts["imu"] < 50:
            assert time.monotonic() < deadline, (dict(sink.counts), srv.rejected,
                                                 cdp.js("document.getElementById('error').textContent"))
            time.sleep(0.2)
        cdp.js("document.getElementById('stop').click(); true")
        assert srv.wait_sessions_ended(1, timeout=10)
        counters_on_page = cdp.js("document.getElementById('frames').textContent")
        cdp.ws.close()
    finally:
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
        srv.stop()
        shutil.rmtree(profile, ignore_errors=True)
    info = sink.started[0]
    assert not info.vision_only and info.imu_rate_hz == 100
    sid = info.session_id
    frames, imu = sink.frames[sid], sink.imu_samples[sid]
    assert frames[0].encoding == "rgb8" and frames[0].image.shape == (info.camera.height, info.camera.width, 3)
    assert int(counters_on_page) >= len(frames)
    assert abs(imu[0].accel_mps2[1] - 9.7) < 1e-4 and abs(imu[0].gyro_radps[0] - 0.349066) < 1e-4
    assert srv.finished[0]["end"] == "bye" and srv.finished[0].get("messages_rejected", 0) == 0
