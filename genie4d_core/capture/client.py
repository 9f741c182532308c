"""Desktop capture client: streams a camera, a video file or a recording through the capture protocol.

The recording mode keeps the recording's own stamps as device stamps and paces them at ``rate`` x real time, so
the server's output can be compared sample for sample with the input (the end-to-end test does exactly that).
A camera or video has no IMU: the hello says ``imu.rate_hz = 0`` and the server marks the stream vision-only.
"""
from __future__ import annotations

import logging
import threading
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field

import cv2
import numpy as np

from genie4d_core.capture import protocol as wire
from genie4d_core.capture.protocol import CameraIntrinsics, Hello, Kind, ProtocolError
from genie4d_core.errors import Genie4DError
from genie4d_core.types import CameraModel, ImageFrame, ImuSample

log = logging.getLogger("genie4d.capture.client")


class CaptureClientError(Genie4DError):
    """The server refused the session or the connection failed."""


@dataclass
class ClientResult:
    frames_sent: int = 0
    imu_sent: int = 0
    welcome: dict = field(default_factory=dict)
    summary: dict | None = None
    errors: list[dict] = field(default_factory=list)
    last_stats: dict = field(default_factory=dict)
    wall_s: float = 0.0


def intrinsics_from_camera(cam: CameraModel) -> CameraIntrinsics:
    T = tuple(float(x) for x in np.asarray(cam.T_body_cam, float).reshape(-1))
    return CameraIntrinsics(cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy, cam.distortion_model,
                            tuple(float(d) for d in cam.distortion), T)


def default_intrinsics(width: int, height: int, hfov_deg: float = 65.0) -> CameraIntrinsics:
    """A sensible default when the camera is uncalibrated: ``hfov_deg`` horizontal field of view, centred."""
    f = (width / 2) / np.tan(np.radians(hfov_deg) / 2)
    return CameraIntrinsics(width, height, float(f), float(f), width / 2, height / 2)


class CaptureClient:
    """One session. ``connect()`` sends hello and waits for welcome; ``send_*``; ``close()`` sends bye and waits
    for the server's summary (sent only after everything received has been delivered)."""

    def __init__(self, url: str, token: str, camera: CameraIntrinsics, *, imu_rate_hz: float = 0.0,
                 device: str = "genie4d-desktop", frame_encoding: str = "jpeg", ssl_context=None,
                 open_timeout: float = 10.0, device_clock_ns=None):
        self.url, self.token, self.camera = url, token, camera
        self.imu_rate_hz, self.device, self.frame_encoding = imu_rate_hz, device, frame_encoding
        self.ssl_context, self.open_timeout = ssl_context, open_timeout
        self.device_clock_ns = device_clock_ns or time.time_ns
        self.result = ClientResult()
        self._ws = None
        self._reader: threading.Thread | None = None
        self._seq_frame = self._seq_imu = 0
        self._summary = threading.Event()
        self._closed_info: str | None = None

    def connect(self) -> dict:
        from websockets.sync.client import connect

        try:
            self._ws = connect(self.url, ssl=self.ssl_context, compression=None, proxy=None,
                               open_timeout=self.open_timeout, max_size=wire.DEFAULT_MAX_PAYLOAD_BYTES,
                               close_timeout=5, legacy=True)
        except Exception as exc:
            raise CaptureClientError(f"cannot connect to {self.url}: {exc}") from exc
        hello = Hello(self.token, self.device, self.camera, self.imu_rate_hz, int(self.device_clock_ns()),
                      "desktop", self.frame_encoding)
        from websockets.exceptions import ConnectionClosed

        try:
            self._ws.send(wire.encode_hello(hello))
        except ConnectionClosed:
            pass  # refused before the hello was read (rate limited): the server's error is still queued
        try:
            msg = wire.parse_server_message(self._ws.recv(timeout=self.open_timeout))
        except Exception as exc:
            raise CaptureClientError(f"no welcome from {self.url}: {exc}") from exc
        if msg.kind == Kind.ERROR:
            try:
                self._ws.close()
            except Exception:
                pass
            raise CaptureClientError(f"server refused the session: {msg.header.get('code')}: "
                                     f"{msg.header.get('message')}")
        if msg.kind != Kind.WELCOME:
            raise CaptureClientError(f"expected welcome, got {msg.kind.name.lower()}")
        self.result.welcome = msg.header
        self._reader = threading.Thread(target=self._read, name="capture-client-reader", daemon=True)
        self._reader.start()
        return msg.header

    def _read(self) -> None:
        from websockets.exceptions import ConnectionClosed

        try:
            for raw in self._ws:
                try:
                    msg = wire.parse_server_message(raw)
                except ProtocolError as exc:
                    log.warning("bad server message: %s", exc)
                    continue
                if msg.kind == Kind.STATS:
                    self.result.last_stats = msg.header
                elif msg.kind == Kind.ERROR:
                    self.result.errors.append(msg.header)
                    log.warning("server: %s: %s", msg.header.get("code"), msg.header.get("message"))
                elif msg.kind == Kind.SUMMARY:
                    self.result.summary = msg.header
                    self._summary.set()
        except ConnectionClosed as exc:
            self._closed_info = str(exc)
        finally:
            self._summary.set()

    def send_frame(self, t_ns: int, data: bytes, width: int, height: int, encoding: str | None = None) -> None:
        self._ws.send(wire.encode_frame(self._seq_frame, t_ns, encoding or self.frame_encoding, width, height, data,
                                     sent_ns=int(self.device_clock_ns())))
        self._seq_frame += 1
        self.result.frames_sent += 1

    def send_image(self, frame: ImageFrame, jpeg_quality: int | None = None) -> None:
        img = frame.image
        if jpeg_quality is not None or self.frame_encoding == "jpeg":
            bgr = img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
            ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality or 90])
            if not ok:
                raise CaptureClientError("JPEG encoding failed")
            self.send_frame(frame.t_ns, buf.tobytes(), frame.width, frame.height, "jpeg")
        else:
            self.send_frame(frame.t_ns, np.ascontiguousarray(img).tobytes(), frame.width, frame.height,
                            "mono8" if img.ndim == 2 else "rgb8")

    def send_imu(self, samples: list[ImuSample]) -> None:
        if not samples:
            return
        for i in range(0, len(samples), wire.MAX_IMU_PER_BATCH):
            chunk = samples[i:i + wire.MAX_IMU_PER_BATCH]
            t = np.array([s.t_ns for s in chunk], np.int64)
            g = np.array([np.nan_to_num(s.gyro_radps) for s in chunk])
            a = np.array([s.accel_mps2 for s in chunk])
            self._ws.send(wire.encode_imu(self._seq_imu, t, g, a, sent_ns=int(self.device_clock_ns())))
            self._seq_imu += 1
            self.result.imu_sent += len(chunk)

    def send_raw(self, data: bytes) -> None:
        """Send an arbitrary message (tests of the server's input validation)."""
        self._ws.send(data)

    def close(self, timeout: float = 30.0) -> ClientResult:
        if self._ws is None:
            return self.result
        try:
            self._ws.send(wire.encode_bye("done", self.result.frames_sent, self.result.imu_sent))
            self._summary.wait(timeout)
        except Exception as exc:
            log.warning("closing: %s", exc)
        finally:
            self._ws.close()
            if self._reader is not None:
                self._reader.join(5.0)
        return self.result

    def __enter__(self) -> CaptureClient:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# --- sources -------------------------------------------------------------------------------------------------
def stream_samples(client: CaptureClient, samples: Iterable[ImuSample | ImageFrame], rate: float = 1.0,
                   imu_batch: int = 8, jpeg_quality: int | None = None, duration_s: float | None = None) -> None:
    """Send samples in stamp order, paced at ``rate`` x real time (``rate <= 0``: as fast as possible). IMU samples
    are batched (``imu_batch``) and always flushed before a frame, so the server sees them in time order."""
    pending: list[ImuSample] = []
    t_first = None
    wall0 = time.monotonic()
    for sample in samples:
        if t_first is None:
            t_first = sample.t_ns
        if duration_s is not None and (sample.t_ns - t_first) * 1e-9 > duration_s:
            break
        if rate > 0:
            delay = wall0 + (sample.t_ns - t_first) * 1e-9 / rate - time.monotonic()
            if delay > 0:
                if pending:
                    client.send_imu(pending)
                    pending = []
                time.sleep(delay)
        if isinstance(sample, ImuSample):
            pending.append(sample)
            if len(pending) >= imu_batch:
                client.send_imu(pending)
                pending = []
        elif isinstance(sample, ImageFrame) and sample.sensor == "cam0":
            client.send_imu(pending)
            pending = []
            client.send_image(sample, jpeg_quality)
    client.send_imu(pending)


class RecordingClock:
    """The device clock of a replayed recording: starts at its first stamp at the first call (the hello) and runs
    at ``rate`` x real time, so ``sent_ns`` and the recording's stamps share one clock as on a real device."""

    def __init__(self, t_first_ns: int, rate: float = 1.0):
        self.t_first_ns, self.rate = int(t_first_ns), (rate if rate > 0 else 1.0)
        self._wall0: float | None = None

    def __call__(self) -> int:
        if self._wall0 is None:
            self._wall0 = time.monotonic()
        return self.t_first_ns + int((time.monotonic() - self._wall0) * 1e9 * self.rate)


def recording_samples(path) -> tuple[CameraModel, float, Iterator]:
    """(cam0 model, IMU rate [Hz] or 0, sample iterator) of any recording genie4d reads. ``first_stamp_ns(path)``
    gives the stamp for :class:`RecordingClock`."""
    from genie4d_core.io import open_source

    source = open_source(path)
    cam = source.cameras.get("cam0")
    if cam is None:
        raise CaptureClientError(f"{path} has no cam0 calibration: the protocol needs locked intrinsics")
    imu = [s for s in source.streams if s.role == "imu"]
    if not imu or not imu[0].count:
        rate = 0.0
    elif source.imu_noise is not None:
        rate = source.imu_noise.rate_hz
    else:
        duration_s = max(_duration_s(source), 1e-3)
        rate = round(imu[0].count / duration_s, 1)

    def gen():
        with source:
            for s in source:
                if isinstance(s, ImuSample | ImageFrame):
                    yield s
    return cam, rate, gen()


def first_stamp_ns(path) -> int:
    from genie4d_core.io import open_source

    with open_source(path) as source:
        for s in source:
            if isinstance(s, ImuSample | ImageFrame):
                return s.t_ns
    raise CaptureClientError(f"{path} holds no image or IMU sample")


def _duration_s(source) -> float:
    t = [s.t_ns for s in source if isinstance(s, ImuSample)]
    return (t[-1] - t[0]) * 1e-9 if len(t) > 1 else 0.0


def video_frames(cap: cv2.VideoCapture, mono: bool = False, max_frames: int | None = None,
                 clock_ns=time.time_ns) -> Iterator[ImageFrame]:
    """Frames of an OpenCV capture (camera index or file) stamped with the host clock at grab time."""
    n = 0
    while max_frames is None or n < max_frames:
        ok, bgr = cap.read()
        if not ok:
            return
        t = int(clock_ns())
        img = cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY) if mono else cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        yield ImageFrame(t, img, "mono8" if mono else "rgb8")
        n += 1
