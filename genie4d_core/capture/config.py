"""Typed configuration of the capture server (private by default: loopback only, a token, no recording)."""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from genie4d_core.capture.protocol import DEFAULT_MAX_PAYLOAD_BYTES
from genie4d_core.capture.ratelimit import LoginRateLimit
from genie4d_core.errors import ConfigError


@dataclass(frozen=True)
class RetentionPolicy:
    """What a recording directory may keep; ``None`` disables a limit. Oldest recordings are deleted first."""

    max_age_s: float | None = 7 * 24 * 3600.0
    """delete recordings whose last modification is older than this [s]"""
    max_total_bytes: int | None = 10 * 1024**3
    """delete the oldest recordings until all of them together fit in this [bytes]"""

    def __post_init__(self) -> None:
        if self.max_age_s is not None and self.max_age_s <= 0:
            raise ConfigError(f"retention.max_age_s must be > 0 or None, got {self.max_age_s}")
        if self.max_total_bytes is not None and self.max_total_bytes <= 0:
            raise ConfigError(f"retention.max_total_bytes must be > 0 or None, got {self.max_total_bytes}")


@dataclass(frozen=True)
class RecordingConfig:
    directory: Path | None = None
    """where each session is written as ``capture_<UTC>_<session>.mcap``; None = nothing is stored"""
    retention: RetentionPolicy = field(default_factory=RetentionPolicy)
    """applied at every session start and end and every ``retention_interval_s`` while recording"""
    retention_interval_s: float = 60.0


@dataclass(frozen=True)
class TlsConfig:
    certfile: Path
    keyfile: Path


@dataclass(frozen=True)
class CaptureConfig:
    host: str = "127.0.0.1"
    """interface to bind; anything but loopback exposes the server to the network (use with TLS)"""
    port: int = 8765
    """TCP port; 0 = pick a free one (see ``CaptureServer.port``)"""
    token: str | None = None
    """pairing token every session must present; None = a fresh random one per server start"""
    tls: TlsConfig | None = None
    """serve https/wss (phones allow camera and motion only on secure origins)"""
    max_sessions: int = 1
    """concurrent authenticated sessions; further hellos are refused with ``busy``"""
    max_frame_bytes: int = 8 * 1024 * 1024
    """largest accepted message payload (a 1180x2556 JPEG is ~0.5-1.5 MB; raw RGB of it is 9 MB)"""
    frame_queue_depth: int = 4
    """frames buffered per session before the oldest is dropped (counted); IMU is never dropped"""
    lossless_recording: bool = True
    """a recorded session never drops a frame for load: when its frame queue is full the server stops reading the
    socket (TCP backpressure, as for IMU), so the live topics lag instead of skipping and the MCAP keeps every
    frame; False = drop the oldest, as a session without a recording does"""
    imu_queue_samples: int = 8192
    """IMU samples buffered per session; when full the server stops reading the socket (TCP backpressure)"""
    hello_timeout_s: float = 10.0
    """a connection that has not said hello by then is closed"""
    idle_timeout_s: float = 30.0
    """a session that sends nothing for this long is closed"""
    blur_faces: bool = False
    """blur detected faces before anything is published or stored"""
    recording: RecordingConfig = field(default_factory=RecordingConfig)
    static_dir: Path | None = None
    """folder served over HTTP (the phone web client); None = no web client"""
    stats_interval_s: float = 0.5
    """how often each client is sent its live counters"""
    rate_limit: LoginRateLimit = field(default_factory=LoginRateLimit)
    """failed logins (wrong token, bad or missing hello) per client address before it is locked out"""

    def __post_init__(self) -> None:
        if not 0 <= self.port <= 65535:
            raise ConfigError(f"capture.port must be 0..65535, got {self.port}")
        if self.max_sessions < 1:
            raise ConfigError(f"capture.max_sessions must be >= 1, got {self.max_sessions}")
        if not 1024 <= self.max_frame_bytes <= DEFAULT_MAX_PAYLOAD_BYTES * 8:
            raise ConfigError(f"capture.max_frame_bytes must be 1 KiB..128 MiB, got {self.max_frame_bytes}")
        if self.frame_queue_depth < 1 or self.imu_queue_samples < 64:
            raise ConfigError("capture.frame_queue_depth must be >= 1 and imu_queue_samples >= 64")
        if self.token is not None and not 8 <= len(self.token) <= 256:
            raise ConfigError("capture.token must be 8..256 characters (or None for a random one)")

    @property
    def is_loopback(self) -> bool:
        return self.host in ("127.0.0.1", "localhost", "::1") or self.host.startswith("127.")
