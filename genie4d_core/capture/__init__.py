"""Live capture (ROS-free): wire protocol, strict parser, clock alignment, sessions with bounded queues, the
WebSocket server (with per-address login rate limiting), the desktop client, MCAP recording under a retention
policy and optional face blurring; the phone web client (``web/``, served on ``/``)."""
from pathlib import Path

from genie4d_core.capture.auth import check_token, generate_token, pairing_url
from genie4d_core.capture.clock import ClockAligner, ClockEstimate
from genie4d_core.capture.config import CaptureConfig, RecordingConfig, RetentionPolicy, TlsConfig
from genie4d_core.capture.protocol import (
    PROTOCOL_VERSION,
    Bye,
    CameraIntrinsics,
    Frame,
    Hello,
    ImuBatch,
    Kind,
    ProtocolError,
    parse_client_message,
    parse_server_message,
)
from genie4d_core.capture.ratelimit import LoginRateLimit, LoginRateLimiter
from genie4d_core.capture.retention import RetentionResult, apply_retention
from genie4d_core.capture.session import CaptureSession, CaptureSink, CollectingSink, SessionInfo

WEB_CLIENT_DIR = Path(__file__).resolve().parent / "web"
"""The phone web client (index.html, app.js, style.css) the capture server serves on ``/``."""

__all__ = [
    "PROTOCOL_VERSION",
    "WEB_CLIENT_DIR",
    "Bye",
    "CameraIntrinsics",
    "CaptureConfig",
    "CaptureSession",
    "CaptureSink",
    "ClockAligner",
    "ClockEstimate",
    "CollectingSink",
    "Frame",
    "Hello",
    "ImuBatch",
    "Kind",
    "LoginRateLimit",
    "LoginRateLimiter",
    "ProtocolError",
    "RecordingConfig",
    "RetentionPolicy",
    "RetentionResult",
    "SessionInfo",
    "TlsConfig",
    "apply_retention",
    "check_token",
    "generate_token",
    "pairing_url",
    "parse_client_message",
    "parse_server_message",
]
