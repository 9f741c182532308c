"""One capture session: validation of the stream against its hello, clock alignment, bounded queues, delivery.

The event-loop side (:meth:`CaptureSession.accept_frame`, :meth:`accept_imu`) is non-blocking: frames enter a
queue of ``frame_queue_depth`` whose oldest entry is dropped (counted) when the host falls behind; IMU samples
enter their own queue and are never dropped for load — when it is full the reader stops reading the socket
(:meth:`imu_backlogged`), which is TCP backpressure on the client. A recorded session with ``lossless_frames``
treats frames the same way (:meth:`frames_backlogged`), so its MCAP keeps every frame. A delivery thread drains
all pending IMU, then one frame (decode, optional face blur, sink, recorder), and repeats,
so IMU is never held behind images.
"""
from __future__ import annotations

import logging
import threading
import time
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

import cv2
import numpy as np

from genie4d_core.capture.clock import ClockAligner
from genie4d_core.capture.protocol import Frame, Hello, ImuBatch
from genie4d_core.types import CameraModel, ImageFrame, ImuSample

log = logging.getLogger("genie4d.capture")


@dataclass(frozen=True)
class SessionInfo:
    session_id: str
    device: str
    camera: CameraModel  # the locked intrinsics (frame_id as configured)
    vision_only: bool
    imu_rate_hz: float
    peer: str = ""
    hello: Hello | None = None


class CaptureSink(Protocol):
    """Where a session's data goes (the ROS publisher, a test collector). Called from the delivery thread."""

    def session_started(self, info: SessionInfo) -> None: ...

    def imu(self, info: SessionInfo, samples: list[ImuSample]) -> None: ...

    def frame(self, info: SessionInfo, frame: ImageFrame) -> None: ...

    def session_ended(self, info: SessionInfo, counters: dict[str, int]) -> None: ...


@dataclass
class CollectingSink:
    """A sink that keeps everything in memory (tests, benchmarks with ``keep=False`` only count)."""

    keep: bool = True
    started: list[SessionInfo] = field(default_factory=list)
    imu_samples: dict[str, list[ImuSample]] = field(default_factory=dict)
    frames: dict[str, list[ImageFrame]] = field(default_factory=dict)
    ended: dict[str, dict[str, int]] = field(default_factory=dict)
    counts: Counter = field(default_factory=Counter)

    def session_started(self, info: SessionInfo) -> None:
        self.started.append(info)
        self.imu_samples[info.session_id], self.frames[info.session_id] = [], []

    def imu(self, info: SessionInfo, samples: list[ImuSample]) -> None:
        self.counts["imu"] += len(samples)
        if self.keep:
            self.imu_samples[info.session_id].extend(samples)

    def frame(self, info: SessionInfo, frame: ImageFrame) -> None:
        self.counts["frames"] += 1
        if self.keep:
            self.frames[info.session_id].append(frame)

    def session_ended(self, info: SessionInfo, counters: dict[str, int]) -> None:
        self.ended[info.session_id] = dict(counters)


def camera_from_hello(hello: Hello, frame_id: str = "camera_optical_frame") -> CameraModel:
    c = hello.camera
    T = np.eye(4) if c.T_body_cam is None else np.asarray(c.T_body_cam, float).reshape(4, 4)
    return CameraModel("cam0", c.width, c.height, c.fx, c.fy, c.cx, c.cy, c.distortion_model, tuple(c.distortion), T,
                       frame_id)


def decode_frame(frame: Frame) -> tuple[np.ndarray, str]:
    """Payload → (image, encoding) in genie4d's canonical layout (mono8 or RGB rgb8). Raises ValueError."""
    if frame.encoding == "mono8":
        return np.frombuffer(frame.data, np.uint8).reshape(frame.height, frame.width), "mono8"
    if frame.encoding == "rgb8":
        return np.frombuffer(frame.data, np.uint8).reshape(frame.height, frame.width, 3), "rgb8"
    img = cv2.imdecode(np.frombuffer(frame.data, np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ValueError("JPEG payload could not be decoded")
    if img.ndim == 2:
        return img, "mono8"
    if img.ndim == 3 and img.shape[2] == 3:
        return cv2.cvtColor(img, cv2.COLOR_BGR2RGB), "rgb8"
    raise ValueError(f"JPEG decoded to an unsupported shape {img.shape}")


class CaptureSession:
    def __init__(self, session_id: str, hello: Hello, sink: CaptureSink, *, peer: str = "",
                 frame_queue_depth: int = 4, imu_queue_samples: int = 8192, lossless_frames: bool = False,
                 stamp_mode: str = "host",
                 imu_frame: str = "imu_link", camera_frame: str = "camera_optical_frame",
                 blur: Callable[[np.ndarray], tuple[np.ndarray, int]] | None = None, recorder=None,
                 host_clock_ns: Callable[[], int] = time.time_ns, received_ns: int | None = None):
        self.info = SessionInfo(session_id, hello.device, camera_from_hello(hello, camera_frame), hello.vision_only,
                                hello.imu_rate_hz, peer, hello)
        self.sink, self.blur, self.recorder = sink, blur, recorder
        self.stamp_mode, self.imu_frame = stamp_mode, imu_frame
        self.host_clock_ns = host_clock_ns
        self.clock = ClockAligner()
        self.clock.observe(hello.clock_t_ns, received_ns if received_ns is not None else host_clock_ns())
        self.counters: Counter = Counter()
        self._frames: deque[tuple[Frame, int]] = deque()
        self._imu: deque[ImuSample] = deque()
        self._depth, self._imu_cap = frame_queue_depth, imu_queue_samples
        self._lossless_frames = bool(lossless_frames) and recorder is not None
        self._cond = threading.Condition()
        self._closed = False
        self._last_frame_t: int | None = None
        self._last_imu_t: int | None = None
        self._last_frame_seq: int | None = None
        self._thread = threading.Thread(target=self._deliver, name=f"capture-{session_id}", daemon=True)
        self.sink.session_started(self.info)
        if self.recorder is not None:
            self.recorder.start(self.info)
        self._thread.start()

    # --- event-loop side ---------------------------------------------------------------------------------------
    def _observe(self, sent_ns: int | None, received_ns: int) -> None:
        if sent_ns is not None:
            self.clock.observe(sent_ns, received_ns)

    def _stamp(self, device_ns: int) -> int:
        return int(device_ns) if self.stamp_mode == "device" else self.clock.to_host(device_ns)

    def accept_frame(self, frame: Frame, received_ns: int | None = None) -> None:
        received_ns = self.host_clock_ns() if received_ns is None else received_ns
        self.counters["frames_received"] += 1
        self._observe(frame.sent_ns, received_ns)
        cam = self.info.camera
        if (frame.width, frame.height) != (cam.width, cam.height):
            self._drop("frames_dropped_size_mismatch", f"frame {frame.seq} is {frame.width}x{frame.height}, the "
                                                       f"locked intrinsics are {cam.width}x{cam.height}")
            return
        if self._last_frame_t is not None and frame.t_ns <= self._last_frame_t:
            kind = "duplicate" if frame.t_ns == self._last_frame_t else "out_of_order"
            self._drop(f"frames_dropped_{kind}", f"frame {frame.seq} stamp {frame.t_ns} is not after "
                                                 f"{self._last_frame_t}")
            return
        self._last_frame_t = frame.t_ns
        t_host = self._stamp(frame.t_ns)
        with self._cond:
            if len(self._frames) >= self._depth:
                self._frames.popleft()  # the oldest frame goes: the newest is the one a tracker wants
                self.counters["frames_dropped_backpressure"] += 1
                if self.counters["frames_dropped_backpressure"] in (1, 10, 100, 1000):
                    log.warning("session %s: host behind, %d frames dropped so far", self.info.session_id,
                                self.counters["frames_dropped_backpressure"])
            self._frames.append((frame, t_host))
            self._cond.notify()

    def accept_imu(self, batch: ImuBatch, received_ns: int | None = None) -> None:
        received_ns = self.host_clock_ns() if received_ns is None else received_ns
        self.counters["imu_received"] += len(batch)
        self._observe(batch.sent_ns, received_ns)
        if self.info.vision_only:
            self._drop("imu_dropped_vision_only", "the hello declared no IMU (imu.rate_hz 0)", len(batch))
            return
        out = []
        for t, g, a in zip(batch.t_ns.tolist(), batch.gyro_radps, batch.accel_mps2, strict=True):
            if self._last_imu_t is not None and t <= self._last_imu_t:
                kind = "duplicate" if t == self._last_imu_t else "out_of_order"
                self._drop(f"imu_dropped_{kind}", f"imu stamp {t} is not after {self._last_imu_t}")
                continue
            if not (np.isfinite(a).all() and np.isfinite(g).all()):
                self._drop("imu_dropped_nonfinite", f"imu sample at {t} has NaN/inf values")
                continue
            self._last_imu_t = t
            out.append(ImuSample(self._stamp(t), g, a, self.imu_frame))
        if out:
            with self._cond:
                self._imu.extend(out)
                self._cond.notify()

    def imu_backlogged(self) -> bool:
        """True while the IMU queue is full and the delivery thread can still drain it: stop reading."""
        return len(self._imu) >= self._imu_cap and self._thread.is_alive()

    def frames_backlogged(self) -> bool:
        """True while a lossless recorded session's frame queue is full (and being drained): stop reading."""
        return self._lossless_frames and len(self._frames) >= self._depth and self._thread.is_alive()

    def _drop(self, counter: str, detail: str, n: int = 1) -> None:
        self.counters[counter] += n
        if self.counters[counter] <= 3:
            log.warning("session %s: dropped (%s): %s", self.info.session_id, counter, detail)

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify()

    def join(self, timeout: float | None = None) -> bool:
        self._thread.join(timeout)
        return not self._thread.is_alive()

    def snapshot(self) -> dict:
        est = self.clock.estimate()
        for _ in range(10):  # the delivery thread may add a key while we copy
            try:
                c = dict(self.counters)
                break
            except RuntimeError:
                continue
        c.update(frames_queued=len(self._frames), imu_queued=len(self._imu), clock_offset_ns=est.offset_ns,
                 clock_drift_ppm=round(est.drift_ppm, 3))
        return c

    # --- delivery thread ---------------------------------------------------------------------------------------
    def _deliver(self) -> None:
        try:
            while True:
                with self._cond:
                    while not (self._imu or self._frames or self._closed):
                        self._cond.wait()
                    imu = list(self._imu)
                    self._imu.clear()
                    item = self._frames.popleft() if self._frames else None
                    finished = self._closed and not self._imu and not self._frames and item is None
                if imu:
                    self.sink.imu(self.info, imu)
                    self.counters["imu_published"] += len(imu)
                    if self.recorder is not None:
                        self.recorder.imu(imu)
                if item is not None:
                    self._deliver_frame(*item)
                if finished:
                    break
        except Exception:
            log.exception("session %s: delivery failed", self.info.session_id)
            self.counters["delivery_errors"] += 1
        finally:
            if self.recorder is not None:
                self.recorder.stop()
            self.sink.session_ended(self.info, dict(self.counters))

    def _deliver_frame(self, frame: Frame, t_host: int) -> None:
        try:
            image, encoding = decode_frame(frame)
        except ValueError as exc:
            self._drop("frames_dropped_undecodable", f"frame {frame.seq}: {exc}")
            return
        if image.shape[0] != frame.height or image.shape[1] != frame.width:
            self._drop("frames_dropped_size_mismatch", f"frame {frame.seq} decoded to {image.shape[:2]}")
            return
        if self.blur is not None:
            image, n_faces = self.blur(image)
            self.counters["faces_blurred"] += n_faces
        out = ImageFrame(t_host, np.ascontiguousarray(image), encoding, "cam0", self.info.camera.frame_id)
        self.sink.frame(self.info, out)
        self.counters["frames_published"] += 1
        if self.recorder is not None:
            self.recorder.frame(out)
