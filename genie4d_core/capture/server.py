"""The capture server (ROS-free): WebSocket sessions on ``/ws``, the phone web client over HTTP(S) on ``/``.

Runs an asyncio event loop in its own thread; :class:`CaptureServer` is started and stopped from any thread.
Private by default: binds 127.0.0.1, requires the pairing token in every hello, stores nothing unless a recording
directory is configured. See ``docs/capture_protocol.md`` for the wire format and the close codes.
"""
from __future__ import annotations

import asyncio
import itertools
import logging
import mimetypes
import threading
import time
from http import HTTPStatus
from pathlib import Path

from genie4d_core.capture import protocol as wire
from genie4d_core.capture.auth import check_token, generate_token, pairing_url
from genie4d_core.capture.config import CaptureConfig
from genie4d_core.capture.protocol import Bye, Frame, Hello, ImuBatch, Kind, ProtocolError
from genie4d_core.capture.ratelimit import LoginRateLimiter
from genie4d_core.capture.session import CaptureSession, CaptureSink
from genie4d_core.errors import ConfigError

log = logging.getLogger("genie4d.capture")

# WebSocket close codes (4000-4999 are application codes, see the protocol document)
CLOSE_NORMAL = 1000
CLOSE_TOO_BIG = 1009
CLOSE_BAD_TOKEN = 4001
CLOSE_PROTOCOL = 4002
CLOSE_TIMEOUT = 4008
CLOSE_BUSY = 4009
CLOSE_RATE_LIMITED = 4029
MAX_SOFT_ERRORS = 10  # malformed messages tolerated in an authenticated session before it is closed
WS_PATH = "/ws"


class CaptureServer:
    def __init__(self, config: CaptureConfig, sink: CaptureSink, *, stamp_mode: str = "host",
                 imu_frame: str = "imu_link", camera_frame: str = "camera_optical_frame"):
        if stamp_mode not in ("host", "device"):
            raise ConfigError(f"stamp_mode must be 'host' or 'device', got {stamp_mode!r}")
        self.config, self.sink = config, sink
        self.token = config.token or generate_token()
        self.stamp_mode, self.imu_frame, self.camera_frame = stamp_mode, imu_frame, camera_frame
        self.sessions: dict[str, CaptureSession] = {}
        self.finished: list[dict] = []  # counters of ended sessions, in order
        self.rejected: dict[str, int] = {}
        self.limiter = LoginRateLimiter(config.rate_limit)  # failed logins per client address
        self._ids = itertools.count(1)
        self._lock = threading.Lock()
        self._ended = threading.Condition(self._lock)
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Event | None = None
        self._ready = threading.Event()
        self._thread: threading.Thread | None = None
        self._error: BaseException | None = None
        self.port = config.port
        self._blur = None
        if config.blur_faces:
            from genie4d_core.capture.faceblur import FaceBlurrer

            self._blur = FaceBlurrer().blur
        self.recordings = None
        if config.recording.directory is not None:
            from genie4d_core.capture.recording import RecordingManager

            self.recordings = RecordingManager(config.recording)

    # --- lifecycle ---------------------------------------------------------------------------------------------
    @property
    def url(self) -> str:
        return pairing_url(self.config.host, self.port, self.token, self.config.tls is not None)

    @property
    def ws_url(self) -> str:
        scheme = "wss" if self.config.tls is not None else "ws"
        host = f"[{self.config.host}]" if ":" in self.config.host else self.config.host
        return f"{scheme}://{host}:{self.port}{WS_PATH}"

    def start(self, timeout: float = 10.0) -> CaptureServer:
        if not self.config.is_loopback:
            log.warning("capture server binds %s: reachable from the network (token required%s)", self.config.host,
                        ", TLS on" if self.config.tls else "; consider TLS")
        self._thread = threading.Thread(target=self._run, name="capture-server", daemon=True)
        self._thread.start()
        if not self._ready.wait(timeout) or self._error is not None:
            raise ConfigError(f"capture server could not start on {self.config.host}:{self.config.port}: "
                              f"{self._error}")
        return self

    def stop(self, timeout: float = 10.0) -> None:
        if self._loop is not None and self._stop is not None:
            self._loop.call_soon_threadsafe(self._stop.set)
        if self._thread is not None:
            self._thread.join(timeout)
        for s in list(self.sessions.values()):
            if s is not None:
                s.close()
                s.join(timeout)

    def __enter__(self) -> CaptureServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def wait_sessions_ended(self, n: int, timeout: float) -> bool:
        """Block until ``n`` sessions have ended (all their data delivered) or ``timeout`` [s] passes."""
        deadline = time.monotonic() + timeout
        with self._ended:
            while len(self.finished) < n:
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._ended.wait(left)
        return True

    def _run(self) -> None:
        try:
            asyncio.run(self._main())
        except BaseException as exc:  # surfaced to start()
            self._error = exc
            self._ready.set()

    async def _main(self) -> None:
        from websockets.asyncio.server import serve

        self._loop = asyncio.get_running_loop()
        self._stop = asyncio.Event()
        ssl_ctx = None
        if self.config.tls is not None:
            from genie4d_core.capture.tls import server_ssl_context

            ssl_ctx = server_ssl_context(self.config.tls.certfile, self.config.tls.keyfile)
        limit = wire.ENVELOPE_BYTES + wire.MAX_HEADER_BYTES + self.config.max_frame_bytes
        async with serve(self._handle, self.config.host, self.config.port, ssl=ssl_ctx, max_size=limit,
                         max_queue=4, compression=None, process_request=self._http, ping_interval=10,
                         ping_timeout=20, server_header="genie4d-capture") as server:
            self.port = server.sockets[0].getsockname()[1]
            tasks = []
            if self.recordings is not None:
                tasks.append(asyncio.create_task(self._retention_loop()))
            self._ready.set()
            await self._stop.wait()
            for t in tasks:
                t.cancel()

    async def _retention_loop(self) -> None:
        while True:
            await asyncio.to_thread(self.recordings.enforce)
            await asyncio.sleep(self.config.recording.retention_interval_s)

    # --- HTTP: the web client ----------------------------------------------------------------------------------
    def _http(self, connection, request):
        from websockets.datastructures import Headers
        from websockets.http11 import Response

        path = request.path.split("?", 1)[0]
        if path == WS_PATH:
            return None  # continue with the WebSocket handshake
        static = self.config.static_dir
        if static is None:
            return connection.respond(HTTPStatus.NOT_FOUND, "no web client configured\n")
        name = "index.html" if path in ("", "/") else path.lstrip("/")
        root = Path(static).resolve()
        target = (root / name).resolve()
        if root not in target.parents or not target.is_file():
            return connection.respond(HTTPStatus.NOT_FOUND, "not found\n")
        ctype = mimetypes.guess_type(target.name)[0] or "application/octet-stream"
        if ctype.startswith("text/") or ctype.endswith("javascript"):
            ctype += "; charset=utf-8"
        body = target.read_bytes()
        headers = Headers([("Content-Type", ctype), ("Content-Length", str(len(body))),
                           ("Cache-Control", "no-store"), ("X-Content-Type-Options", "nosniff"),
                           ("Content-Security-Policy", "default-src 'self'; connect-src 'self' ws: wss:; "
                                                       "img-src 'self' blob: data:; media-src 'self' blob:")])
        return Response(HTTPStatus.OK.value, "OK", headers, body)

    # --- WebSocket sessions ------------------------------------------------------------------------------------
    def _reject(self, code: str) -> None:
        with self._lock:
            self.rejected[code] = self.rejected.get(code, 0) + 1

    async def _send(self, ws, kind: Kind, header: dict) -> None:
        try:
            await ws.send(wire.encode(kind, header))
        except Exception:  # the peer is gone; the receive loop notices
            pass

    async def _fail(self, ws, code: str, message: str, close_code: int, *, login_failed: bool = False,
                    extra: dict | None = None) -> None:
        self._reject(code)
        if login_failed:
            self.limiter.failure(_peer_host(ws))
        if code == "rate_limited":  # logged once per lockout by the limiter, not per refused connection
            log.debug("capture: rejected %s: %s: %s", _peer(ws), code, message)
        else:
            log.warning("capture: rejected %s: %s: %s", _peer(ws), code, message)
        await self._send(ws, Kind.ERROR, {"code": code, "message": message, "fatal": True, **(extra or {})})
        await ws.close(close_code, code)

    async def _handle(self, ws) -> None:
        from websockets.exceptions import ConnectionClosed

        retry_s = self.limiter.acquire(_peer_host(ws))
        if retry_s > 0:  # refused before anything is read: no token is compared
            await self._fail(ws, "rate_limited", f"too many login attempts from this address; retry in "
                             f"{retry_s:.0f} s", CLOSE_RATE_LIMITED, extra={"retry_after_s": round(retry_s, 1)})
            return
        try:
            raw = await asyncio.wait_for(ws.recv(), self.config.hello_timeout_s)
        except TimeoutError:
            await self._fail(ws, "hello_timeout", f"no hello within {self.config.hello_timeout_s:.0f} s",
                             CLOSE_TIMEOUT, login_failed=True)
            return
        except ConnectionClosed as exc:
            if exc.rcvd and exc.rcvd.code == CLOSE_TOO_BIG:
                self._reject("too_large")
                self.limiter.failure(_peer_host(ws))
            else:
                self._reject("disconnected_before_hello")
            return
        received_ns = time.time_ns()
        try:
            hello = wire.parse_client_message(raw, self.config.max_frame_bytes)
            if not isinstance(hello, Hello):
                raise ProtocolError("hello_expected", f"the first message must be hello, got "
                                                      f"{type(hello).__name__.lower()}")
        except ProtocolError as exc:
            await self._fail(ws, exc.code, exc.detail, CLOSE_PROTOCOL, login_failed=True)
            return
        if not check_token(self.token, hello.token):
            await self._fail(ws, "bad_token", "the pairing token is wrong (use the one the server printed)",
                             CLOSE_BAD_TOKEN, login_failed=True)
            return
        self.limiter.success(_peer_host(ws))
        with self._lock:
            if len(self.sessions) >= self.config.max_sessions:
                busy = True
            else:
                busy = False
                session_id = f"s{next(self._ids)}"
                self.sessions[session_id] = None  # reserve the slot
        if busy:
            await self._fail(ws, "busy", f"{self.config.max_sessions} session(s) already streaming", CLOSE_BUSY)
            return
        recorder = self.recordings.new_recorder() if self.recordings is not None else None
        try:
            session = await asyncio.to_thread(
                CaptureSession, session_id, hello, self.sink, peer=_peer(ws),
                frame_queue_depth=self.config.frame_queue_depth, imu_queue_samples=self.config.imu_queue_samples,
                lossless_frames=self.config.lossless_recording,
                stamp_mode=self.stamp_mode, imu_frame=self.imu_frame, camera_frame=self.camera_frame,
                blur=self._blur, recorder=recorder, received_ns=received_ns)
        except Exception as exc:
            with self._lock:
                self.sessions.pop(session_id, None)
            await self._fail(ws, "session_failed", str(exc), 1011)
            return
        with self._lock:
            self.sessions[session_id] = session
        log.info("capture session %s from %s: %s, %dx%d, %s", session_id, _peer(ws), hello.device,
                 hello.camera.width, hello.camera.height,
                 "vision-only" if hello.vision_only else f"IMU {hello.imu_rate_hz:.0f} Hz")
        await self._send(ws, Kind.WELCOME, {"session": session_id, "protocol": wire.PROTOCOL_VERSION,
                                            "vision_only": hello.vision_only, "stamp_mode": self.stamp_mode,
                                            "max_frame_bytes": self.config.max_frame_bytes})
        end_reason = "disconnected"
        stats_task = asyncio.create_task(self._stats_loop(ws, session))
        try:
            end_reason = await self._session_loop(ws, session)
        finally:
            stats_task.cancel()
            session.counters[f"end_{end_reason}"] += 1
            session.close()
            await asyncio.to_thread(session.join)
            snapshot = session.snapshot()
            with self._ended:
                self.sessions.pop(session_id, None)
                self.finished.append({"session": session_id, "end": end_reason, **snapshot})
                self._ended.notify_all()
            log.info("capture session %s ended (%s): %s", session_id, end_reason, snapshot)
            if end_reason == "bye":
                await self._send(ws, Kind.SUMMARY, {"session": session_id, **snapshot})
                await ws.close(CLOSE_NORMAL, "bye")

    async def _stats_loop(self, ws, session: CaptureSession) -> None:
        while True:
            await asyncio.sleep(self.config.stats_interval_s)
            await self._send(ws, Kind.STATS, session.snapshot())

    async def _session_loop(self, ws, session: CaptureSession) -> str:
        from websockets.exceptions import ConnectionClosed

        soft_errors = 0
        while True:
            # never drop IMU (nor a recorded session's frames): stop reading, TCP pushes back on the client
            while session.imu_backlogged() or session.frames_backlogged():
                await asyncio.sleep(0.002)
            try:
                raw = await asyncio.wait_for(ws.recv(), self.config.idle_timeout_s)
            except TimeoutError:
                await self._fail(ws, "idle_timeout", f"nothing received for {self.config.idle_timeout_s:.0f} s",
                                 CLOSE_TIMEOUT)
                return "idle_timeout"
            except ConnectionClosed as exc:
                if (exc.rcvd is not None and exc.rcvd.code == CLOSE_TOO_BIG) or (
                        exc.sent is not None and exc.sent.code == CLOSE_TOO_BIG):
                    self._reject("too_large")
                    return "too_large"
                return "disconnected"
            received_ns = time.time_ns()
            try:
                msg = wire.parse_client_message(raw, self.config.max_frame_bytes)
                if isinstance(msg, Frame):
                    session.accept_frame(msg, received_ns)
                elif isinstance(msg, ImuBatch):
                    session.accept_imu(msg, received_ns)
                elif isinstance(msg, Bye):
                    return "bye"
                else:
                    raise ProtocolError("duplicate_hello", "hello was already received in this session")
            except ProtocolError as exc:
                soft_errors += 1
                session.counters[f"rejected_{exc.code}"] += 1
                session.counters["messages_rejected"] += 1
                if soft_errors > MAX_SOFT_ERRORS:
                    await self._fail(ws, "too_many_errors", f"{soft_errors} malformed messages; last: {exc}",
                                     CLOSE_PROTOCOL)
                    return "too_many_errors"
                log.warning("capture session %s: message rejected: %s", session.info.session_id, exc)
                await self._send(ws, Kind.ERROR, {"code": exc.code, "message": exc.detail, "fatal": False})


def _peer_host(ws) -> str:
    """The client's address without the port (the rate limiter's key)."""
    try:
        return str(ws.remote_address[0])
    except Exception:
        return "?"


def _peer(ws) -> str:
    try:
        addr = ws.remote_address
        return f"{addr[0]}:{addr[1]}"
    except Exception:
        return "?"
