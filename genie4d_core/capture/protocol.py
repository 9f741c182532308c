"""genie4d capture wire protocol, version 1 (see ``docs/capture_protocol.md``).

Every WebSocket *binary* message is one envelope::

    offset  size  field
    0       4     magic  b"G4DC"
    4       1     version (1)
    5       1     kind   (1 hello, 2 frame, 3 imu, 4 bye, 16 welcome, 17 stats, 18 error, 19 summary)
    6       2     flags  (0; reserved)
    8       4     header_len  (uint32 little-endian, 2 .. MAX_HEADER_BYTES)
    12      4     payload_len (uint32 little-endian)
    16      ...   header: UTF-8 JSON object, header_len bytes
    16+h    ...   payload: payload_len bytes (JPEG / raw pixels for ``frame``, packed records for ``imu``)

The envelope length must equal ``16 + header_len + payload_len`` exactly. Parsing is strict: every field is checked
for type, range and units, and a bad message raises :class:`ProtocolError` whose ``code`` is machine-readable and
whose message says what was wrong. Parsing never trusts a length before comparing it with the bytes received.
"""
from __future__ import annotations

import json
import math
import struct
from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np

from genie4d_core.errors import Genie4DError

MAGIC = b"G4DC"
PROTOCOL_VERSION = 1
ENVELOPE = struct.Struct("<4sBBHII")
ENVELOPE_BYTES = ENVELOPE.size  # 16
MAX_HEADER_BYTES = 16 * 1024
DEFAULT_MAX_PAYLOAD_BYTES = 16 * 1024 * 1024
MAX_IMU_PER_BATCH = 4096
MAX_IMAGE_SIDE = 8192
IMU_RECORD = np.dtype([("t_ns", "<i8"), ("gyro_radps", "<f4", (3,)), ("accel_mps2", "<f4", (3,))])  # 32 bytes
FRAME_ENCODINGS = ("jpeg", "mono8", "rgb8")
RAW_CHANNELS = {"mono8": 1, "rgb8": 3}
DISTORTION_MODELS = ("none", "radtan")
_TOKEN_MAX = 256
_TEXT_MAX = 128
# stamps must be plausible int64 nanoseconds (0 .. year 2262) so that host arithmetic never overflows
_T_MAX_NS = (1 << 62)


class Kind(IntEnum):
    HELLO = 1
    FRAME = 2
    IMU = 3
    BYE = 4
    WELCOME = 16
    STATS = 17
    ERROR = 18
    SUMMARY = 19


CLIENT_KINDS = (Kind.HELLO, Kind.FRAME, Kind.IMU, Kind.BYE)


class ProtocolError(Genie4DError):
    """A message broke the capture protocol; ``code`` names the rule (``bad_magic``, ``too_large``, ...)."""

    def __init__(self, code: str, message: str):
        super().__init__(f"{code}: {message}")
        self.code = code
        self.detail = message


# --- typed messages ------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class CameraIntrinsics:
    """Locked pinhole intrinsics of the stream [pixels] and the camera mount in the body (IMU) frame."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    distortion_model: str = "none"
    distortion: tuple[float, ...] = ()
    T_body_cam: tuple[float, ...] | None = None  # 16 floats, row-major 4x4; None = identity


@dataclass(frozen=True)
class Hello:
    token: str
    device: str
    camera: CameraIntrinsics
    imu_rate_hz: float  # 0 = no IMU (vision-only stream)
    clock_t_ns: int  # device clock when the hello was sent
    clock_source: str = "unknown"
    frame_encoding: str = "jpeg"

    @property
    def vision_only(self) -> bool:
        return self.imu_rate_hz <= 0


@dataclass(frozen=True)
class Frame:
    seq: int
    t_ns: int  # device capture stamp
    encoding: str
    width: int
    height: int
    data: bytes
    sent_ns: int | None = None  # device clock at send (for clock alignment)


@dataclass(frozen=True)
class ImuBatch:
    seq: int
    t_ns: np.ndarray  # (N,) int64 device stamps
    gyro_radps: np.ndarray  # (N, 3) float64
    accel_mps2: np.ndarray  # (N, 3) float64
    sent_ns: int | None = None

    def __len__(self) -> int:
        return int(self.t_ns.shape[0])


@dataclass(frozen=True)
class Bye:
    reason: str = ""
    frames_sent: int | None = None
    imu_sent: int | None = None


@dataclass(frozen=True)
class ServerMessage:
    kind: Kind
    header: dict = field(default_factory=dict)


ClientMessage = Hello | Frame | ImuBatch | Bye


# --- encoding ------------------------------------------------------------------------------------------------
def encode(kind: Kind | int, header: dict, payload: bytes | memoryview = b"") -> bytes:
    """One envelope. The header is compact JSON (no NaN); its ``type`` is set from ``kind``."""
    kind = Kind(kind)
    header = {"type": kind.name.lower(), **header}
    raw = json.dumps(header, separators=(",", ":"), allow_nan=False).encode()
    if len(raw) > MAX_HEADER_BYTES:
        raise ProtocolError("header_too_large", f"header is {len(raw)} bytes (limit {MAX_HEADER_BYTES})")
    return ENVELOPE.pack(MAGIC, PROTOCOL_VERSION, int(kind), 0, len(raw), len(payload)) + raw + bytes(payload)


def encode_hello(hello: Hello) -> bytes:
    cam = hello.camera
    camera = {"model": "pinhole", "width": cam.width, "height": cam.height, "fx": cam.fx, "fy": cam.fy,
              "cx": cam.cx, "cy": cam.cy, "distortion_model": cam.distortion_model,
              "distortion": list(cam.distortion)}
    if cam.T_body_cam is not None:
        camera["T_body_cam"] = list(cam.T_body_cam)
    return encode(Kind.HELLO, {"protocol": PROTOCOL_VERSION, "token": hello.token, "device": hello.device,
                               "camera": camera, "imu": {"rate_hz": hello.imu_rate_hz},
                               "clock": {"t_ns": hello.clock_t_ns, "source": hello.clock_source},
                               "frame_encoding": hello.frame_encoding})


def encode_frame(seq: int, t_ns: int, encoding: str, width: int, height: int, data: bytes,
                 sent_ns: int | None = None) -> bytes:
    header = {"seq": seq, "t_ns": int(t_ns), "encoding": encoding, "width": width, "height": height}
    if sent_ns is not None:
        header["sent_ns"] = int(sent_ns)
    return encode(Kind.FRAME, header, data)


def encode_imu(seq: int, t_ns, gyro_radps, accel_mps2, sent_ns: int | None = None) -> bytes:
    t = np.asarray(t_ns, np.int64)
    rec = np.zeros(t.shape[0], IMU_RECORD)
    rec["t_ns"], rec["gyro_radps"], rec["accel_mps2"] = t, gyro_radps, accel_mps2
    header = {"seq": seq, "count": int(t.shape[0])}
    if sent_ns is not None:
        header["sent_ns"] = int(sent_ns)
    return encode(Kind.IMU, header, rec.tobytes())


def encode_bye(reason: str = "", frames_sent: int | None = None, imu_sent: int | None = None) -> bytes:
    header: dict = {"reason": reason}
    if frames_sent is not None:
        header["frames_sent"] = frames_sent
    if imu_sent is not None:
        header["imu_sent"] = imu_sent
    return encode(Kind.BYE, header)


# --- parsing -------------------------------------------------------------------------------------------------
def split_envelope(data: bytes | bytearray | memoryview, max_payload_bytes: int = DEFAULT_MAX_PAYLOAD_BYTES,
                   ) -> tuple[Kind, dict, memoryview]:
    """Check the envelope and JSON header; return ``(kind, header, payload)``. Raises ProtocolError."""
    if isinstance(data, str):
        raise ProtocolError("not_binary", "capture messages are binary WebSocket frames, got a text frame")
    buf = memoryview(data).cast("B")
    if len(buf) < ENVELOPE_BYTES:
        raise ProtocolError("truncated", f"message is {len(buf)} bytes, shorter than the {ENVELOPE_BYTES}-byte "
                                         "envelope")
    magic, version, kind_raw, flags, header_len, payload_len = ENVELOPE.unpack_from(buf, 0)
    if magic != MAGIC:
        raise ProtocolError("bad_magic", f"envelope must start with {MAGIC!r}, got {bytes(magic)!r}")
    if version != PROTOCOL_VERSION:
        raise ProtocolError("bad_version", f"protocol version {version} is not supported (server speaks "
                                           f"{PROTOCOL_VERSION})")
    try:
        kind = Kind(kind_raw)
    except ValueError:
        raise ProtocolError("bad_kind", f"unknown message kind {kind_raw}") from None
    if flags != 0:
        raise ProtocolError("bad_flags", f"flags must be 0 in version {PROTOCOL_VERSION}, got {flags}")
    if not 2 <= header_len <= MAX_HEADER_BYTES:
        raise ProtocolError("bad_header_len", f"header_len {header_len} outside 2..{MAX_HEADER_BYTES}")
    if payload_len > max_payload_bytes:
        raise ProtocolError("too_large", f"payload of {payload_len} bytes exceeds the limit of "
                                         f"{max_payload_bytes} bytes")
    if len(buf) != ENVELOPE_BYTES + header_len + payload_len:
        raise ProtocolError("bad_length", f"message is {len(buf)} bytes but the envelope announces "
                                          f"{ENVELOPE_BYTES + header_len + payload_len}")
    try:
        header = json.loads(bytes(buf[ENVELOPE_BYTES:ENVELOPE_BYTES + header_len]).decode("utf-8"),
                            parse_constant=_reject_constant)
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError, ValueError) as exc:
        raise ProtocolError("bad_json", f"header is not valid UTF-8 JSON: {exc}") from None
    if not isinstance(header, dict):
        raise ProtocolError("bad_json", f"header must be a JSON object, got {type(header).__name__}")
    if header.get("type") != kind.name.lower():
        raise ProtocolError("type_mismatch", f"header type {header.get('type')!r} does not match envelope kind "
                                             f"{kind.name.lower()!r}")
    return kind, header, buf[ENVELOPE_BYTES + header_len:]


def _reject_constant(name: str):
    raise ValueError(f"{name} is not allowed")


def parse_client_message(data: bytes | bytearray | memoryview,
                         max_payload_bytes: int = DEFAULT_MAX_PAYLOAD_BYTES) -> ClientMessage:
    """Parse and validate one client → server message."""
    kind, header, payload = split_envelope(data, max_payload_bytes)
    if kind == Kind.HELLO:
        _no_payload(kind, payload)
        return _parse_hello(header)
    if kind == Kind.FRAME:
        return _parse_frame(header, payload)
    if kind == Kind.IMU:
        return _parse_imu(header, payload)
    if kind == Kind.BYE:
        _no_payload(kind, payload)
        return Bye(reason=_text(header, "reason", required=False) or "",
                   frames_sent=_int(header, "frames_sent", 0, _T_MAX_NS, required=False),
                   imu_sent=_int(header, "imu_sent", 0, _T_MAX_NS, required=False))
    raise ProtocolError("bad_direction", f"{kind.name.lower()} is a server message; clients may send only "
                                         "hello, frame, imu, bye")


def parse_server_message(data: bytes | bytearray | memoryview) -> ServerMessage:
    kind, header, _ = split_envelope(data, DEFAULT_MAX_PAYLOAD_BYTES)
    if kind in CLIENT_KINDS:
        raise ProtocolError("bad_direction", f"{kind.name.lower()} is a client message")
    return ServerMessage(kind, header)


def _no_payload(kind: Kind, payload: memoryview) -> None:
    if len(payload):
        raise ProtocolError("unexpected_payload", f"{kind.name.lower()} carries no payload, got {len(payload)} bytes")


def _get(obj: dict, key: str, required: bool):
    if key not in obj:
        if required:
            raise ProtocolError("missing_field", f"field {key!r} is required")
        return None
    return obj[key]


def _int(obj: dict, key: str, lo: int, hi: int, required: bool = True) -> int | None:
    v = _get(obj, key, required)
    if v is None and not required:
        return None
    if isinstance(v, bool) or not isinstance(v, int):
        raise ProtocolError("bad_field", f"field {key!r} must be an integer, got {type(v).__name__}")
    if not lo <= v <= hi:
        raise ProtocolError("bad_field", f"field {key!r} = {v} outside {lo}..{hi}")
    return v


def _float(obj: dict, key: str, lo: float, hi: float, required: bool = True) -> float | None:
    v = _get(obj, key, required)
    if v is None and not required:
        return None
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise ProtocolError("bad_field", f"field {key!r} must be a number, got {type(v).__name__}")
    v = float(v)
    if not math.isfinite(v) or not lo <= v <= hi:
        raise ProtocolError("bad_field", f"field {key!r} = {v} outside {lo}..{hi}")
    return v


def _text(obj: dict, key: str, required: bool = True, max_len: int = _TEXT_MAX) -> str | None:
    v = _get(obj, key, required)
    if v is None and not required:
        return None
    if not isinstance(v, str) or len(v) > max_len:
        raise ProtocolError("bad_field", f"field {key!r} must be a string of at most {max_len} characters")
    return v


def _obj(obj: dict, key: str, required: bool = True) -> dict | None:
    v = _get(obj, key, required)
    if v is None and not required:
        return None
    if not isinstance(v, dict):
        raise ProtocolError("bad_field", f"field {key!r} must be a JSON object")
    return v


def _parse_hello(h: dict) -> Hello:
    proto = _int(h, "protocol", 0, 1 << 16)
    if proto != PROTOCOL_VERSION:
        raise ProtocolError("bad_version", f"hello.protocol {proto} is not supported (server speaks "
                                           f"{PROTOCOL_VERSION})")
    token = _text(h, "token", max_len=_TOKEN_MAX)
    device = _text(h, "device", required=False) or "unknown"
    c = _obj(h, "camera")
    model = _text(c, "model", required=False) or "pinhole"
    if model != "pinhole":
        raise ProtocolError("bad_field", f"camera.model {model!r} is not supported (only 'pinhole')")
    width = _int(c, "width", 1, MAX_IMAGE_SIDE)
    height = _int(c, "height", 1, MAX_IMAGE_SIDE)
    fx = _float(c, "fx", 1e-3, 1e6)
    fy = _float(c, "fy", 1e-3, 1e6)
    cx = _float(c, "cx", -1e6, 1e6)
    cy = _float(c, "cy", -1e6, 1e6)
    dist_model = _text(c, "distortion_model", required=False) or "none"
    if dist_model not in DISTORTION_MODELS:
        raise ProtocolError("bad_field", f"camera.distortion_model {dist_model!r} not in {DISTORTION_MODELS}")
    dist = _float_list(c, "distortion", 0, 8)
    if dist_model == "radtan" and len(dist) not in (4, 5):
        raise ProtocolError("bad_field", "camera.distortion needs 4 or 5 coefficients (k1 k2 p1 p2 [k3]) for radtan")
    T = _float_list(c, "T_body_cam", 16, 16) if "T_body_cam" in c else None
    if T is not None and (T[12:15] != (0.0, 0.0, 0.0) or T[15] != 1.0):
        raise ProtocolError("bad_field", "camera.T_body_cam must be a row-major 4x4 rigid transform (last row 0 0 0 1)")
    imu = _obj(h, "imu", required=False) or {}
    rate = _float(imu, "rate_hz", 0.0, 10_000.0, required=False) or 0.0
    clock = _obj(h, "clock")
    enc = _text(h, "frame_encoding", required=False) or "jpeg"
    if enc not in FRAME_ENCODINGS:
        raise ProtocolError("bad_field", f"frame_encoding {enc!r} not in {FRAME_ENCODINGS}")
    return Hello(token=token, device=device,
                 camera=CameraIntrinsics(width, height, fx, fy, cx, cy, dist_model, dist, T),
                 imu_rate_hz=rate, clock_t_ns=_int(clock, "t_ns", 0, _T_MAX_NS),
                 clock_source=_text(clock, "source", required=False) or "unknown", frame_encoding=enc)


def _float_list(obj: dict, key: str, min_len: int, max_len: int) -> tuple[float, ...]:
    v = obj.get(key, [])
    if not isinstance(v, list) or not min_len <= len(v) <= max_len:
        raise ProtocolError("bad_field", f"field {key!r} must be a list of {min_len}..{max_len} numbers")
    out = []
    for x in v:
        if isinstance(x, bool) or not isinstance(x, int | float) or not math.isfinite(float(x)):
            raise ProtocolError("bad_field", f"field {key!r} must contain only finite numbers")
        out.append(float(x))
    return tuple(out)


def _parse_frame(h: dict, payload: memoryview) -> Frame:
    seq = _int(h, "seq", 0, _T_MAX_NS)
    t_ns = _int(h, "t_ns", 0, _T_MAX_NS)
    enc = _text(h, "encoding")
    if enc not in FRAME_ENCODINGS:
        raise ProtocolError("bad_field", f"frame encoding {enc!r} not in {FRAME_ENCODINGS}")
    width = _int(h, "width", 1, MAX_IMAGE_SIDE)
    height = _int(h, "height", 1, MAX_IMAGE_SIDE)
    if enc in RAW_CHANNELS:
        expected = width * height * RAW_CHANNELS[enc]
        if len(payload) != expected:
            raise ProtocolError("bad_payload", f"{enc} frame {width}x{height} needs {expected} bytes, got "
                                               f"{len(payload)}")
    elif len(payload) < 4 or bytes(payload[:2]) != b"\xff\xd8":
        raise ProtocolError("bad_payload", "jpeg frame payload does not start with the JPEG SOI marker")
    return Frame(seq, t_ns, enc, width, height, bytes(payload), _int(h, "sent_ns", 0, _T_MAX_NS, required=False))


def _parse_imu(h: dict, payload: memoryview) -> ImuBatch:
    seq = _int(h, "seq", 0, _T_MAX_NS)
    count = _int(h, "count", 1, MAX_IMU_PER_BATCH)
    if len(payload) != count * IMU_RECORD.itemsize:
        raise ProtocolError("bad_payload", f"imu batch of {count} samples needs {count * IMU_RECORD.itemsize} "
                                           f"bytes, got {len(payload)}")
    rec = np.frombuffer(payload, IMU_RECORD, count)
    t = rec["t_ns"].astype(np.int64)
    if (t < 0).any() or (t > _T_MAX_NS).any():
        raise ProtocolError("bad_payload", "imu t_ns must be non-negative int64 nanoseconds")
    gyro, accel = rec["gyro_radps"].astype(np.float64), rec["accel_mps2"].astype(np.float64)
    return ImuBatch(seq, t, gyro, accel, _int(h, "sent_ns", 0, _T_MAX_NS, required=False))
