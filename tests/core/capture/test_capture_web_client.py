"""The phone web client in a real headless Chromium (fake camera, synthetic DeviceMotion events), driven over the
DevTools protocol: it opens, locks the intrinsics, streams JPEG frames and IMU batches that the server accepts."""
from __future__ import annotations

import time

import pytest
from helpers import CHROMIUM, close_browser, open_capture_page, start_phone_stream

from genie4d_core.capture import WEB_CLIENT_DIR as WEB
from genie4d_core.capture.config import CaptureConfig
from genie4d_core.capture.server import CaptureServer
from genie4d_core.capture.session import CollectingSink

TOKEN = "browser-token-123456"
pytestmark = pytest.mark.skipif(CHROMIUM is None, reason="no chromium (apt-get install chromium)")


def test_web_client_streams_camera_and_motion() -> None:
    sink = CollectingSink()
    srv = CaptureServer(CaptureConfig(port=0, token=TOKEN, static_dir=WEB, max_frame_bytes=4 * 1024 * 1024), sink)
    srv.start()
    proc, profile, cdp = open_capture_page(srv.port, TOKEN)
    try:
        assert cdp.js("document.getElementById('token').value") == TOKEN  # from the URL fragment, never sent
        start_phone_stream(cdp)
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
        close_browser(proc, profile)
        srv.stop()
    info = sink.started[0]
    assert not info.vision_only and info.imu_rate_hz == 100
    sid = info.session_id
    frames, imu = sink.frames[sid], sink.imu_samples[sid]
    assert frames[0].encoding == "rgb8" and frames[0].image.shape == (info.camera.height, info.camera.width, 3)
    assert int(counters_on_page) >= len(frames)
    assert abs(imu[0].accel_mps2[1] - 9.7) < 1e-4 and abs(imu[0].gyro_radps[0] - 0.349066) < 1e-4
    assert srv.finished[0]["end"] == "bye" and srv.finished[0].get("messages_rejected", 0) == 0
