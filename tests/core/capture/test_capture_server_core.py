"""The ROS-free capture server: complete delivery, clock alignment, and bad input rejected or counted while
another session keeps streaming."""
from __future__ import annotations

import os
import socket
import struct
import time

import numpy as np
import pytest

from genie4d_core.capture import protocol as wire
from genie4d_core.capture.client import (
    CaptureClient,
    CaptureClientError,
    RecordingClock,
    first_stamp_ns,
    intrinsics_from_camera,
    recording_samples,
    stream_samples,
)
from genie4d_core.capture.clock import ClockAligner
from genie4d_core.capture.config import CaptureConfig, RecordingConfig, RetentionPolicy
from genie4d_core.capture.protocol import CameraIntrinsics
from genie4d_core.capture.server import CaptureServer
from genie4d_core.capture.session import CollectingSink

BAG = os.path.join(os.path.dirname(__file__), "..", "..", "..", "bags", "euroc_synth_10s.mcap")
TOKEN = "core-test-token-42"
CAM = CameraIntrinsics(8, 6, 10.0, 10.0, 4.0, 3.0)


@pytest.fixture
def server():
    sink = CollectingSink()
    srv = CaptureServer(CaptureConfig(port=0, token=TOKEN, max_sessions=4, max_frame_bytes=4096, frame_queue_depth=64,
                                      hello_timeout_s=2.0), sink, stamp_mode="device").start()
    yield srv, sink
    srv.stop()


def client(srv, token=TOKEN, cam=CAM, rate=100.0) -> CaptureClient:
    return CaptureClient(srv.ws_url, token, cam, imu_rate_hz=rate, frame_encoding="mono8")


def mono(t: int) -> tuple[int, bytes]:
    return t, bytes([t % 256]) * (CAM.width * CAM.height)


def test_bag_streams_completely_with_device_stamps(tmp_path) -> None:
    sink = CollectingSink()
    rec = RecordingConfig(tmp_path / "rec", RetentionPolicy(None, None))
    with CaptureServer(CaptureConfig(port=0, token=TOKEN, frame_queue_depth=300, recording=rec), sink,
                       stamp_mode="device") as srv:
        cam, rate, samples = recording_samples(BAG)
        samples = list(samples)
        c = CaptureClient(srv.ws_url, TOKEN, intrinsics_from_camera(cam), imu_rate_hz=rate, frame_encoding="mono8")
        c.connect()
        stream_samples(c, samples, rate=0)
        result = c.close()
    sid = sink.started[0].session_id
    frames = [s for s in samples if not hasattr(s, "gyro_radps")]
    imu = [s for s in samples if hasattr(s, "gyro_radps")]
    assert [f.t_ns for f in sink.frames[sid]] == [f.t_ns for f in frames]
    assert [s.t_ns for s in sink.imu_samples[sid]] == [s.t_ns for s in imu]
    assert result.summary["frames_published"] == len(frames) and result.summary["imu_published"] == len(imu)
    np.testing.assert_array_equal(sink.frames[sid][50].image, frames[50].image)
    # the recording holds what was published
    from genie4d_core.io import open_source

    (path,) = (tmp_path / "rec").glob("capture_*.mcap")
    with open_source(path) as src:
        stored = list(src)
    assert sum(1 for s in stored if hasattr(s, "gyro_radps")) == len(imu)
    assert sum(1 for s in stored if getattr(s, "sensor", "") == "cam0") == len(frames)


def test_host_stamps_one_consistent_mapping() -> None:
    """A device clock 3 s behind the host and 80 ppm fast: one mapping for frames and IMU, monotonic, close to
    host time, and the differences between stamps preserved within the slew limit."""
    sink = CollectingSink()
    with CaptureServer(CaptureConfig(port=0, token=TOKEN, frame_queue_depth=100), sink, stamp_mode="host") as srv:
        t0_host = time.time_ns()
        dev0 = 5_000_000_000

        def dev_clock():
            return dev0 + int((time.time_ns() - t0_host) * (1 + 80e-6))

        c = CaptureClient(srv.ws_url, TOKEN, CAM, imu_rate_hz=200.0, frame_encoding="mono8", device_clock_ns=dev_clock)
        c.connect()
        sent_frames, sent_imu = [], []
        for _ in range(150):  # 1.5 s
            t = dev_clock()
            imu_t = [t - 5_000_000 + i * 1_000_000 for i in range(5)]
            imu_t = [x for x in imu_t if not sent_imu or x > sent_imu[-1]]
            c.send_imu([_imu(x) for x in imu_t])
            sent_imu += imu_t
            c.send_frame(*mono(t), CAM.width, CAM.height)
            sent_frames.append(t)
            time.sleep(0.01)
        c.close()
    sid = sink.started[0].session_id
    pub_f = np.array([f.t_ns for f in sink.frames[sid]])
    pub_i = np.array([s.t_ns for s in sink.imu_samples[sid]])
    assert len(pub_f) == len(sent_frames) and len(pub_i) == len(sent_imu)
    assert np.all(np.diff(pub_f) > 0) and np.all(np.diff(pub_i) > 0)
    off = np.concatenate([pub_f - np.array(sent_frames), pub_i - np.array(sent_imu)])
    true_offset = t0_host - dev0
    assert abs(np.median(off) - true_offset) < 50_000_000  # within 50 ms of the true device->host offset
    assert off.max() - off.min() < 10_000_000  # slewed, never jumped


def _imu(t: int):
    from genie4d_core.types import ImuSample

    return ImuSample(t, np.array([0.0, 0.1, 0.2]), np.array([0.0, 0.0, 9.81]))


def test_clock_aligner_tracks_offset_and_drift() -> None:
    rng = np.random.default_rng(1)
    al = ClockAligner(window_s=1.0, windows=20)
    offset, drift = 1_000_000_000, 50e-6
    for k in range(3000):  # 30 s at 100 Hz, delays 0.2..20 ms
        dev = k * 10_000_000
        host = dev + offset + int(drift * dev) + int(rng.uniform(0.2e6, 20e6))
        al.observe(dev, host)
        al.to_host(dev)
    est = al.estimate()
    assert abs(est.drift_ppm - 50.0) < 15.0
    dev = 3000 * 10_000_000
    assert abs(al.to_host(dev) - (dev + offset + drift * dev)) < 2_000_000


def test_bad_input_rejected_or_counted_while_a_good_session_streams(server) -> None:
    srv, _sink = server
    good = client(srv)
    good.connect()
    for k in range(5):
        good.send_frame(*mono(1000 + k), CAM.width, CAM.height)

    with pytest.raises(CaptureClientError, match="bad_token"):
        client(srv, token="wrong-token-123").connect()
    # first message is not a hello / is malformed JSON
    from websockets.sync.client import connect

    with connect(srv.ws_url, proxy=None, legacy=True) as ws:
        ws.send(wire.encode_frame(0, 1, "mono8", 8, 6, b"\0" * 48))
        msg = wire.parse_server_message(ws.recv(timeout=5))
        assert msg.kind == wire.Kind.ERROR and msg.header["code"] == "hello_expected"
    with connect(srv.ws_url, proxy=None, legacy=True) as ws:
        ws.send(struct.pack("<4sBBHII", b"G4DC", 1, 1, 0, 5, 0) + b"{bad}")
        assert wire.parse_server_message(ws.recv(timeout=5)).header["code"] == "bad_json"
    with connect(srv.ws_url, proxy=None, legacy=True) as ws:
        ws.send("a text frame")
        assert wire.parse_server_message(ws.recv(timeout=5)).header["code"] == "not_binary"

    bad = client(srv)
    bad.connect()
    bad.send_frame(*mono(10), CAM.width, CAM.height)
    bad.send_frame(*mono(10), CAM.width, CAM.height)  # duplicate stamp
    bad.send_frame(*mono(5), CAM.width, CAM.height)  # out of order
    bad.send_frame(11, b"\0" * 20, 5, 4)  # not the locked resolution
    bad.send_imu([_imu(100), _imu(200)])
    bad.send_imu([_imu(200), _imu(150), _imu(300)])  # duplicate + out of order inside a batch
    bad.send_raw(b"G4DC garbage")  # malformed binary: rejected, counted, session goes on
    bad.send_raw(wire.encode(wire.Kind.FRAME, {"seq": 1, "t_ns": "x"}))
    bad.send_frame(*mono(12), CAM.width, CAM.height)
    res = bad.close()
    s = res.summary
    assert s["frames_published"] == 2 and s["frames_dropped_duplicate"] == 1 and s["frames_dropped_out_of_order"] == 1
    assert s["frames_dropped_size_mismatch"] == 1
    assert s["imu_published"] == 3 and s["imu_dropped_duplicate"] == 1 and s["imu_dropped_out_of_order"] == 1
    assert s["messages_rejected"] == 2 and s["rejected_truncated"] == 1 and s["rejected_bad_field"] == 1
    assert {e["code"] for e in res.errors} == {"truncated", "bad_field"}

    # oversized frame: the WebSocket layer refuses it (1009) and the session ends, counted
    big = client(srv)
    big.connect()
    with pytest.raises(Exception):  # noqa: B017 - the connection is closed under the sender
        for _ in range(3):
            big.send_frame(20, b"\0" * 30000, 8, 6)
            time.sleep(0.2)
    big.close(timeout=2)

    # a client that disconnects in the middle of a WebSocket frame
    cut = client(srv)
    cut.connect()
    cut.send_frame(*mono(30), CAM.width, CAM.height)
    sock = cut._ws.socket
    sock.sendall(bytes([0x82, 0x80 | 126]) + struct.pack(">H", 1000) + b"mask" + b"\0" * 100)  # 100 of 1000 bytes
    sock.shutdown(socket.SHUT_RDWR)
    sock.close()

    for k in range(5, 10):  # the good session kept working throughout
        good.send_frame(*mono(1000 + k), CAM.width, CAM.height)
    assert good.close().summary["frames_published"] == 10
    assert srv.wait_sessions_ended(4, timeout=10)
    ends = {f["session"]: f["end"] for f in srv.finished}
    assert sorted(ends.values()) == ["bye", "bye", "disconnected", "too_large"]
    cut_session = next(f for f in srv.finished if f["end"] == "disconnected")
    assert cut_session["frames_published"] == 1  # what arrived before the cut was still delivered
    assert srv.rejected["bad_token"] == 1 and srv.rejected["hello_expected"] == 1
    assert srv.rejected["bad_json"] == 1 and srv.rejected["not_binary"] == 1 and srv.rejected["too_large"] == 1


def test_busy_and_hello_timeout(server) -> None:
    srv, _ = server
    clients = [client(srv) for _ in range(4)]
    for c in clients:
        c.connect()
    with pytest.raises(CaptureClientError, match="busy"):
        client(srv).connect()
    for c in clients:
        c.close()
    from websockets.sync.client import connect

    with connect(srv.ws_url, proxy=None, legacy=True) as ws:
        msg = wire.parse_server_message(ws.recv(timeout=5))
        assert msg.header["code"] == "hello_timeout"


def test_backpressure_drops_frames_never_imu() -> None:
    class SlowSink(CollectingSink):
        def frame(self, info, frame):
            time.sleep(0.02)
            super().frame(info, frame)

    sink = SlowSink()
    with CaptureServer(CaptureConfig(port=0, token=TOKEN, frame_queue_depth=2), sink, stamp_mode="device") as srv:
        c = client(srv)
        c.connect()
        for k in range(100):
            c.send_imu([_imu(10 * k + 1), _imu(10 * k + 2)])
            c.send_frame(*mono(10 * k + 3), CAM.width, CAM.height)
        s = c.close().summary
    assert s["imu_published"] == 200 and s["frames_dropped_backpressure"] > 0
    assert s["frames_published"] + s["frames_dropped_backpressure"] == 100


def test_tls_session(tmp_path) -> None:
    from genie4d_core.capture.config import TlsConfig
    from genie4d_core.capture.tls import client_ssl_context, generate_self_signed_cert

    cert, key = generate_self_signed_cert(tmp_path / "c.pem", tmp_path / "k.pem", ["localhost", "127.0.0.1"])
    sink = CollectingSink()
    with CaptureServer(CaptureConfig(port=0, token=TOKEN, tls=TlsConfig(cert, key)), sink) as srv:
        assert srv.ws_url.startswith("wss://") and srv.url.startswith("https://")
        c = CaptureClient(srv.ws_url, TOKEN, CAM, frame_encoding="mono8", ssl_context=client_ssl_context(cert))
        c.connect()
        assert c.result.welcome["vision_only"]
        c.send_frame(*mono(1), CAM.width, CAM.height)
        assert c.close().summary["frames_published"] == 1
        with pytest.raises(CaptureClientError):  # an unverified certificate is refused by default
            CaptureClient(srv.ws_url, TOKEN, CAM).connect()


def test_recording_clock_and_first_stamp() -> None:
    t0 = first_stamp_ns(BAG)
    clk = RecordingClock(t0, 2.0)
    a = clk()
    time.sleep(0.05)
    assert a >= t0 and 0.08e9 < clk() - a < 0.3e9


def test_a_recorded_session_pushes_back_instead_of_dropping_frames(tmp_path) -> None:
    """With a recording, a slow host makes the server stop reading (TCP backpressure) rather than drop the
    oldest frame, so the live sink and the MCAP both get every frame; without lossless recording it drops."""
    from genie4d_core.io import open_source
    from genie4d_core.types import ImageFrame

    class SlowSink(CollectingSink):
        def frame(self, info, frame):
            time.sleep(0.02)
            super().frame(info, frame)

    summaries = {}
    for lossless in (True, False):
        rec = RecordingConfig(tmp_path / f"rec_{lossless}", RetentionPolicy(None, None))
        cfg = CaptureConfig(port=0, token=TOKEN, frame_queue_depth=2, recording=rec, lossless_recording=lossless)
        with CaptureServer(cfg, SlowSink(), stamp_mode="device") as srv:
            c = client(srv)
            c.connect()
            for k in range(60):
                c.send_imu([_imu(10 * k + 1), _imu(10 * k + 2)])
                c.send_frame(*mono(10 * k + 3), CAM.width, CAM.height)
            summaries[lossless] = c.close().summary
    s = summaries[True]
    assert s["frames_published"] == 60 and s.get("frames_dropped_backpressure", 0) == 0 and s["imu_published"] == 120, s
    (mcap,) = sorted((tmp_path / "rec_True").rglob("*.mcap"))
    with open_source(mcap, require_calibration=False) as src:
        assert sum(isinstance(x, ImageFrame) for x in src) == 60
    assert summaries[False]["frames_dropped_backpressure"] > 0, summaries[False]
