"""Wire protocol: encode/parse round trips, strict rejection of malformed input, and hypothesis fuzzing."""
from __future__ import annotations

import json
import struct

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from genie4d_core.capture import protocol as wire
from genie4d_core.capture.protocol import CameraIntrinsics, Hello, ProtocolError

CAM = CameraIntrinsics(376, 240, 229.3, 228.6, 183.4, 123.9, "radtan", (-0.28, 0.07, 1e-4, 2e-5, 0.0),
                       tuple(np.eye(4).reshape(-1).tolist()))


def hello_bytes(**overrides) -> bytes:
    h = Hello("tok-123456789", "phone", CAM, 400.0, 123_456_789, "test", "jpeg")
    raw = wire.encode_hello(h)
    if not overrides:
        return raw
    _, header, _ = wire.split_envelope(raw)
    header.update(overrides)
    return wire.encode(wire.Kind.HELLO, {k: v for k, v in header.items() if k != "type"})


def test_round_trips() -> None:
    hello = wire.parse_client_message(hello_bytes())
    assert hello.camera == CAM and hello.imu_rate_hz == 400.0 and hello.clock_t_ns == 123_456_789
    assert not hello.vision_only
    px = np.arange(12, dtype=np.uint8).reshape(3, 4)
    f = wire.parse_client_message(wire.encode_frame(7, 10**18, "mono8", 4, 3, px.tobytes(), sent_ns=10**18 + 5))
    assert (f.seq, f.t_ns, f.width, f.height, f.sent_ns) == (7, 10**18, 4, 3, 10**18 + 5) and f.data == px.tobytes()
    t = np.array([1, 2, 3], np.int64) * 2_500_000
    g, a = np.random.default_rng(0).normal(size=(2, 3, 3))
    b = wire.parse_client_message(wire.encode_imu(3, t, g, a))
    np.testing.assert_array_equal(b.t_ns, t)
    np.testing.assert_allclose(b.gyro_radps, g, rtol=1e-6)
    np.testing.assert_allclose(b.accel_mps2, a, rtol=1e-6)
    bye = wire.parse_client_message(wire.encode_bye("done", 1, 3))
    assert (bye.reason, bye.frames_sent, bye.imu_sent) == ("done", 1, 3)
    assert wire.parse_client_message(hello_bytes(imu={"rate_hz": 0})).vision_only


def _env(kind=1, header=b"{}", payload=b"", magic=b"G4DC", version=1, flags=0, hlen=None, plen=None) -> bytes:
    return struct.pack("<4sBBHII", magic, version, kind, flags, len(header) if hlen is None else hlen,
                       len(payload) if plen is None else plen) + header + payload


@pytest.mark.parametrize(("data", "code"), [
    (b"", "truncated"),
    (b"G4DC\x01", "truncated"),
    (_env(magic=b"XXXX"), "bad_magic"),
    (_env(version=2), "bad_version"),
    (_env(kind=99), "bad_kind"),
    (_env(flags=1), "bad_flags"),
    (_env(hlen=0), "bad_header_len"),
    (_env(header=b'{"type":"hello"}', plen=10**9), "too_large"),
    (_env(header=b'{"type":"hello"}') + b"x", "bad_length"),
    (_env(header=b'{"type": hello'), "bad_json"),
    (_env(header=b'\xff\xfe{}'), "bad_json"),
    (_env(header=b'[1,2]'), "bad_json"),
    (_env(header=b'{"type":"hello","x":NaN}'), "bad_json"),
    (_env(header=b'{"type":"frame"}'), "type_mismatch"),
    (_env(kind=16, header=b'{"type":"welcome"}'), "bad_direction"),
    (_env(kind=1, header=b'{"type":"hello"}', payload=b"x"), "unexpected_payload"),
    (_env(kind=1, header=b'{"type":"hello","protocol":1}'), "missing_field"),
])
def test_malformed_envelopes_are_rejected_with_a_code(data: bytes, code: str) -> None:
    with pytest.raises(ProtocolError) as info:
        wire.parse_client_message(data, max_payload_bytes=1 << 20)
    assert info.value.code == code
    assert str(info.value).startswith(code)


@pytest.mark.parametrize(("overrides", "needle"), [
    ({"protocol": 2}, "protocol"),
    ({"token": 5}, "token"),
    ({"camera": {"width": 0, "height": 10, "fx": 1, "fy": 1, "cx": 0, "cy": 0}}, "width"),
    ({"camera": {"width": 10, "height": 10, "fx": -1, "fy": 1, "cx": 0, "cy": 0}}, "fx"),
    ({"camera": {"width": 10, "height": 10, "fx": 1, "fy": 1, "cx": 0, "cy": 0, "model": "fisheye"}}, "model"),
    ({"camera": {"width": 10, "height": 10, "fx": 1, "fy": 1, "cx": 0, "cy": 0, "distortion_model": "radtan"}},
     "distortion"),
    ({"camera": {"width": 10, "height": 10, "fx": 1, "fy": 1, "cx": 0, "cy": 0, "T_body_cam": [1] * 16}},
     "T_body_cam"),
    ({"camera": {"width": True, "height": 10, "fx": 1, "fy": 1, "cx": 0, "cy": 0}}, "width"),
    ({"imu": {"rate_hz": -5}}, "rate_hz"),
    ({"clock": {}}, "t_ns"),
    ({"clock": {"t_ns": -1}}, "t_ns"),
    ({"frame_encoding": "png"}, "frame_encoding"),
])
def test_bad_hello_fields_name_the_field(overrides: dict, needle: str) -> None:
    with pytest.raises(ProtocolError, match=needle):
        wire.parse_client_message(hello_bytes(**overrides))


def test_bad_frame_and_imu_payloads() -> None:
    with pytest.raises(ProtocolError, match="needs 12 bytes"):
        wire.parse_client_message(wire.encode_frame(0, 1, "mono8", 4, 3, b"\x00" * 11))
    with pytest.raises(ProtocolError, match="SOI"):
        wire.parse_client_message(wire.encode_frame(0, 1, "jpeg", 4, 3, b"not a jpeg"))
    good = wire.encode_imu(0, [1, 2], np.zeros((2, 3)), np.zeros((2, 3)))
    with pytest.raises(ProtocolError, match="needs 64 bytes"):
        wire.parse_client_message(good[:-1][:12] + struct.pack("<I", 63) + good[16:-1])
    header = json.dumps({"type": "imu", "seq": 0, "count": 0}).encode()
    with pytest.raises(ProtocolError, match="count"):
        wire.parse_client_message(_env(kind=3, header=header))
    rec = np.zeros(1, wire.IMU_RECORD)
    rec["t_ns"] = -5
    header = json.dumps({"type": "imu", "seq": 0, "count": 1}).encode()
    with pytest.raises(ProtocolError, match="non-negative"):
        wire.parse_client_message(_env(kind=3, header=header, payload=rec.tobytes()))


# --- fuzzing (the default-suite share; 10 000+ cases: benchmarks/bench_fuzz.py) ----------------------------------
def _check(data: bytes) -> None:
    try:
        wire.parse_client_message(data, max_payload_bytes=4096)
    except ProtocolError as exc:
        assert exc.code and exc.detail


_json_values = st.recursive(st.none() | st.booleans() | st.integers(-(2**70), 2**70) | st.floats(allow_nan=False)
                            | st.text(max_size=20), lambda c: st.lists(c, max_size=4)
                            | st.dictionaries(st.text(max_size=8), c, max_size=4), max_leaves=12)
_keys = st.sampled_from(["type", "protocol", "token", "camera", "imu", "clock", "seq", "t_ns", "encoding", "width",
                         "height", "count", "sent_ns", "reason", "fx", "fy", "cx", "cy", "rate_hz"])


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.binary(max_size=300))
def test_fuzz_random_bytes(data: bytes) -> None:
    _check(data)
    _check(b"G4DC\x01" + data)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(kind=st.sampled_from([1, 2, 3, 4, 16, 0, 255]), header=st.dictionaries(_keys, _json_values, max_size=8),
       payload=st.binary(max_size=200), type_name=st.sampled_from(["hello", "frame", "imu", "bye", "x"]))
def test_fuzz_structured_headers(kind: int, header: dict, payload: bytes, type_name: str) -> None:
    header = {"type": type_name, **{k: v for k, v in header.items() if k != "type"}}
    raw = json.dumps(header).encode()
    _check(_env(kind=kind, header=raw, payload=payload))


@settings(max_examples=200, deadline=None)
@given(st.data())
def test_fuzz_mutated_valid_messages(data) -> None:
    base = data.draw(st.sampled_from([hello_bytes(), wire.encode_imu(1, [5, 6], np.ones((2, 3)), np.ones((2, 3))),
                                      wire.encode_frame(0, 9, "mono8", 2, 2, b"abcd"), wire.encode_bye("x")]))
    buf = bytearray(base)
    for _ in range(data.draw(st.integers(1, 4))):
        i = data.draw(st.integers(0, len(buf) - 1))
        buf[i] = data.draw(st.integers(0, 255))
    cut = data.draw(st.integers(0, len(buf)))
    _check(bytes(buf[:cut]) if data.draw(st.booleans()) else bytes(buf))
