"""`genie4d capture --video FILE` streams a video through the protocol (vision-only: no IMU); a camera that cannot
be opened is a clear error."""
from __future__ import annotations

import json
import subprocess
import sys

import cv2
import numpy as np

from genie4d_core.capture.config import CaptureConfig
from genie4d_core.capture.server import CaptureServer
from genie4d_core.capture.session import CollectingSink

TOKEN = "video-token-123456789"


def capture(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "genie4d_core.cli", "capture", *args], capture_output=True, text=True,
                          timeout=120)


def test_video_file_is_streamed_vision_only(tmp_path) -> None:
    path = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 20.0, (160, 120))
    assert writer.isOpened()
    rng = np.random.default_rng(0)
    for _ in range(15):
        writer.write(rng.integers(0, 256, (120, 160, 3), dtype=np.uint8))
    writer.release()
    sink = CollectingSink()
    # --rate 0 sends as fast as the encoder goes: a queue that holds the whole clip, so that a slow host (the live
    # policy drops the oldest frame) does not decide the count
    srv = CaptureServer(CaptureConfig(port=0, token=TOKEN, frame_queue_depth=32), sink)
    srv.start()
    try:
        proc = capture("--video", str(path), "--server", f"ws://127.0.0.1:{srv.port}", "--token", TOKEN,
                       "--rate", "0")
        assert srv.wait_sessions_ended(1, timeout=20)
    finally:
        srv.stop()
    assert proc.returncode == 0, proc.stderr
    result = json.loads(proc.stdout)
    assert result["frames_sent"] == 15 and result["imu_sent"] == 0
    assert result["server"]["frames_published"] == 15, result["server"]
    info = sink.started[0]
    assert info.vision_only and (info.camera.width, info.camera.height) == (160, 120)
    frames = sink.frames[info.session_id]
    assert len(frames) == 15 and frames[0].image.shape == (120, 160, 3)


def test_unopenable_camera_is_a_clear_error() -> None:
    proc = capture("--camera", "97", "--server", "ws://127.0.0.1:9", "--token", TOKEN)
    assert proc.returncode == 2 and "cannot open camera 97" in proc.stderr
