"""Fuzz targets shared by the default suite (a few hundred cases each, ``test_fuzz_*.py``) and the full run
(``benchmarks/bench_fuzz.py``, 10 000+ cases per group): the capture protocol parser and a live capture server, our
readers (MCAP, ROS 1 bag, EuRoC ASL folder) and our Image / PointCloud2 / CameraInfo conversions.

Each target draws one input with hypothesis and feeds it to our code. The outcome of a case is ``ok`` or
``clear_error`` (an exception the API documents: a :class:`~genie4d_core.errors.Genie4DError`, or ``ValueError``
for a malformed PointCloud2); anything else is a crash, and a case running longer than ``hang_s`` is a hang
(interrupted by SIGALRM). :func:`run_target` runs one target for ``n`` cases and counts.
"""
from __future__ import annotations

import json
import logging
import shutil
import signal
import struct
import tempfile
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st

from genie4d_core.capture import protocol as wire
from genie4d_core.capture.protocol import CameraIntrinsics, Hello
from genie4d_core.errors import Genie4DError

TOKEN = "fuzz-token-0123456789"
CAM = CameraIntrinsics(376, 240, 229.3, 228.6, 183.4, 123.9, "radtan", (-0.28, 0.07, 1e-4, 2e-5, 0.0),
                       tuple(np.eye(4).reshape(-1).tolist()))


class Hang(BaseException):
    """Raised by SIGALRM inside a case that ran past ``hang_s`` (a BaseException: code under test can't eat it)."""


@dataclass
class Target:
    name: str
    group: str  # "protocol" | "readers"
    strategy: st.SearchStrategy
    check: Callable[[object, object], str]  # (context, input) -> "ok" | "clear_error"; raises on a crash
    setup: Callable[[], object] = lambda: None
    teardown: Callable[[object], None] = lambda ctx: None


@dataclass
class TargetResult:
    name: str
    group: str
    cases: int = 0
    ok: int = 0
    clear_errors: int = 0
    crashes: int = 0
    hangs: int = 0
    time_s: float = 0.0
    slowest_case_s: float = 0.0
    examples: list[dict] = field(default_factory=list)  # first crashes / hangs: type, message, input (truncated)
    crash_sites: dict[str, int] = field(default_factory=dict)  # "Type at genie4d file:line" -> count


def run_target(target: Target, n: int, hang_s: float = 5.0, seed: int | None = 0) -> TargetResult:
    """Run ``target`` for ``n`` hypothesis cases (generation only: no shrinking, no example database)."""
    res = TargetResult(target.name, target.group)
    ctx = target.setup()

    def on_alarm(signum, frame):
        raise Hang(f"case ran longer than {hang_s} s")

    old = signal.signal(signal.SIGALRM, on_alarm)

    @settings(max_examples=n, deadline=None, database=None, phases=[Phase.generate], derandomize=seed is not None,
              suppress_health_check=list(HealthCheck))
    @given(target.strategy)
    def case(value) -> None:
        res.cases += 1
        t0 = time.perf_counter()
        signal.setitimer(signal.ITIMER_REAL, hang_s)
        try:
            outcome = target.check(ctx, value)
            if outcome == "ok":
                res.ok += 1
            else:
                res.clear_errors += 1
        except Hang as exc:
            res.hangs += 1
            _example(res, exc, value)
        except Exception as exc:  # anything undocumented is a crash, counted
            res.crashes += 1
            _example(res, exc, value)
        finally:
            signal.setitimer(signal.ITIMER_REAL, 0)
            res.slowest_case_s = max(res.slowest_case_s, time.perf_counter() - t0)

    t0 = time.perf_counter()
    try:
        case()
    finally:
        signal.signal(signal.SIGALRM, old)
        target.teardown(ctx)
    res.time_s = round(time.perf_counter() - t0, 2)
    res.slowest_case_s = round(res.slowest_case_s, 4)
    return res


def _example(res: TargetResult, exc: BaseException, value: object) -> None:
    ours = [f for f in traceback.extract_tb(exc.__traceback__) if "genie4d" in f.filename]
    where = f"{Path(ours[-1].filename).name}:{ours[-1].lineno}" if ours else "?"
    site = f"{type(exc).__name__} at {where}"
    res.crash_sites[site] = res.crash_sites.get(site, 0) + 1
    if len(res.examples) < 10:
        res.examples.append({"type": type(exc).__name__, "message": str(exc)[:300], "input": repr(value)[:300]})


def _clear(fn: Callable[[], object], expected: tuple[type[BaseException], ...] = (Genie4DError,)) -> str:
    try:
        fn()
    except expected:
        return "clear_error"
    return "ok"


# --- capture protocol ---------------------------------------------------------------------------------------
def hello_bytes(token: str = TOKEN) -> bytes:
    return wire.encode_hello(Hello(token, "phone", CAM, 400.0, 123_456_789, "fuzz", "jpeg"))


def valid_messages() -> list[bytes]:
    return [hello_bytes(), wire.encode_imu(1, [5, 6], np.ones((2, 3)), np.ones((2, 3))),
            wire.encode_frame(0, 9, "mono8", 2, 2, b"abcd"), wire.encode_bye("x"),
            wire.encode_frame(1, 10, "jpeg", 2, 2, b"\xff\xd8\xff\xe0" + b"\0" * 12)]


def envelope(kind: int, header: bytes, payload: bytes = b"", version: int = 1, hlen: int | None = None,
             plen: int | None = None) -> bytes:
    return struct.pack("<4sBBHII", wire.MAGIC, version, kind, 0, len(header) if hlen is None else hlen,
                       len(payload) if plen is None else plen) + header + payload


def mutate(data: st.DataObject, base: bytes) -> bytes:
    buf = bytearray(base)
    for _ in range(data.draw(st.integers(1, 6))):
        op = data.draw(st.sampled_from(["set", "insert", "delete", "flip"]))
        i = data.draw(st.integers(0, max(0, len(buf) - 1)))
        if op == "set" and buf:
            buf[i] = data.draw(st.integers(0, 255))
        elif op == "flip" and buf:
            buf[i] ^= 1 << data.draw(st.integers(0, 7))
        elif op == "insert":
            buf[i:i] = data.draw(st.binary(min_size=1, max_size=8))
        elif buf:
            del buf[i: i + data.draw(st.integers(1, 8))]
    if data.draw(st.booleans()):
        buf = buf[: data.draw(st.integers(0, len(buf)))]
    return bytes(buf)


_json = st.recursive(st.none() | st.booleans() | st.integers(-(2**70), 2**70) | st.floats()
                     | st.text(max_size=20), lambda c: st.lists(c, max_size=4)
                     | st.dictionaries(st.text(max_size=8), c, max_size=4), max_leaves=10)
_keys = st.sampled_from(["type", "protocol", "token", "camera", "imu", "clock", "seq", "t_ns", "encoding", "width",
                         "height", "count", "sent_ns", "reason", "fx", "fy", "cx", "cy", "rate_hz", "device",
                         "vision_only", "distortion", "T_body_cam", "model"])
_weird_text = st.one_of(st.text(max_size=300), st.sampled_from(["\ud800", "\udfff", "a\x00b", "é" * 200, ""]))


@st.composite
def protocol_input(draw) -> bytes:
    """Random bytes, envelopes with fuzzed JSON headers, or mutated valid messages."""
    how = draw(st.sampled_from(["bytes", "envelope", "header", "mutated", "hello_fields", "valid"]))
    if how == "valid":  # the baseline: what a good client sends parses
        return draw(st.sampled_from(valid_messages()))
    if how == "bytes":
        return draw(st.binary(max_size=400))
    if how == "envelope":
        return envelope(draw(st.integers(0, 255)), draw(st.binary(max_size=64)), draw(st.binary(max_size=64)),
                        draw(st.integers(0, 255)), draw(st.one_of(st.none(), st.integers(0, 2**32 - 1))),
                        draw(st.one_of(st.none(), st.integers(0, 2**32 - 1))))
    if how == "header":
        header = draw(st.dictionaries(_keys, _json, max_size=8))
        header["type"] = draw(st.sampled_from(["hello", "frame", "imu", "bye", "welcome", "x"]))
        raw = json.dumps(header, allow_nan=True).encode()
        return envelope(draw(st.sampled_from([1, 2, 3, 4, 16, 17, 18, 19, 0, 255])), raw,
                        draw(st.binary(max_size=200)))
    if how == "hello_fields":  # a valid hello with one field replaced by anything
        _, header, _ = wire.split_envelope(hello_bytes())
        key = draw(st.sampled_from([*sorted(header), "camera.fx", "camera.width", "camera.T_body_cam",
                                    "camera.distortion"]))
        value = draw(st.one_of(_json, _weird_text))
        if key.startswith("camera."):
            header["camera"] = {**header["camera"], key.split(".", 1)[1]: value}
        else:
            header[key] = value
        header.pop("type", None)
        return envelope(1, json.dumps({"type": "hello", **header}, allow_nan=True).encode())
    return mutate(draw(st.data()), draw(st.sampled_from(valid_messages())))


def check_protocol(_ctx, data: bytes) -> str:
    """The client-message parser (the server's side) and the server-message parser (the client's side)."""
    outcomes = []
    for parse in (lambda: wire.parse_client_message(data, max_payload_bytes=4096),
                  lambda: wire.parse_server_message(data)):
        try:
            assert parse() is not None
            outcomes.append("ok")
        except wire.ProtocolError as exc:
            assert exc.code and exc.detail, "a protocol error names its rule and says what was wrong"
            outcomes.append("clear_error")
    return "ok" if "ok" in outcomes else "clear_error"


class _ErrorLogCounter(logging.Handler):
    def __init__(self) -> None:
        super().__init__(logging.ERROR)
        self.records: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.records.append(f"{record.name}: {record.getMessage()}")


def _server_setup():
    from genie4d_core.capture.config import CaptureConfig
    from genie4d_core.capture.ratelimit import LoginRateLimit
    from genie4d_core.capture.server import CaptureServer
    from genie4d_core.capture.session import CollectingSink

    counter = _ErrorLogCounter()
    for name in ("websockets", "asyncio", "genie4d.capture"):
        logging.getLogger(name).addHandler(counter)
    srv = CaptureServer(CaptureConfig(port=0, token=TOKEN, max_sessions=8, max_frame_bytes=4096,
                                      hello_timeout_s=2.0, idle_timeout_s=2.0,
                                      rate_limit=LoginRateLimit(enabled=False)),  # every case is a failed login
                        CollectingSink(keep=False), stamp_mode="device").start()
    return srv, counter


def _server_teardown(ctx) -> None:
    srv, counter = ctx
    srv.stop()
    for name in ("websockets", "asyncio", "genie4d.capture"):
        logging.getLogger(name).removeHandler(counter)


@st.composite
def session_input(draw) -> tuple[bytes, list[bytes]]:
    """A (possibly broken) first message, then up to 3 more (fuzzed) messages of the session."""
    first = draw(st.one_of(st.just(hello_bytes()), protocol_input()))
    rest = draw(st.lists(protocol_input(), max_size=3))
    return first, rest


def check_server(ctx, value: tuple[bytes, list[bytes]]) -> str:
    """One connection to a live server: it answers every first message (welcome or a fatal error), survives the
    session's messages, and logs no unhandled error. The next case's connection shows it still serves."""
    from websockets.exceptions import ConnectionClosed
    from websockets.sync.client import connect

    srv, counter = ctx
    first, rest = value
    n_err = len(counter.records)
    with connect(srv.ws_url, proxy=None, legacy=True, open_timeout=5, close_timeout=2) as ws:
        ws.send(first)
        reply = wire.parse_server_message(ws.recv(timeout=5))
        outcome = "ok" if reply.kind == wire.Kind.WELCOME else "clear_error"
        if reply.kind == wire.Kind.ERROR:
            assert reply.header.get("fatal") and reply.header.get("code"), reply.header
        else:
            try:
                for raw in rest:
                    ws.send(raw)
                ws.send(wire.encode_bye("fuzz"))
                while True:  # stats / non-fatal errors until the summary (or the server's close)
                    if wire.parse_server_message(ws.recv(timeout=5)).kind == wire.Kind.SUMMARY:
                        break
            except ConnectionClosed:
                pass  # too many errors / too large: the server closed the session, as documented
    new = counter.records[n_err:]
    assert not new, f"the server logged an unhandled error: {new[:2]}"
    return outcome


# --- readers and conversions --------------------------------------------------------------------------------
@st.composite
def image_input(draw) -> tuple:
    from genie4d_core.io.images import SUPPORTED_ENCODINGS

    return (draw(st.integers(-2, 64)), draw(st.integers(-2, 64)),
            draw(st.one_of(st.sampled_from(SUPPORTED_ENCODINGS), st.text(max_size=12))), draw(st.integers(0, 2)),
            draw(st.integers(-4, 300)), draw(st.binary(max_size=4096)))


def check_decode_image(_ctx, value: tuple) -> str:
    from genie4d_core.io.images import decode_image

    height, width, encoding, big, step, data = value
    try:
        img, canonical = decode_image(height, width, encoding, big, step, data)
    except Genie4DError:
        return "clear_error"
    assert img.shape[:2] == (height, width) and canonical in ("mono8", "rgb8", "mono16", "16UC1", "32FC1")
    return "ok"


def check_image_msg(_ctx, value: tuple) -> str:
    """sensor_msgs/Image -> ImageFrame (genie4d_ros.conversions.msg_to_image): the subscriber-side path."""
    from sensor_msgs.msg import Image

    from genie4d_ros.conversions import msg_to_image

    height, width, encoding, big, step, data = value
    clamp = lambda v, hi: min(max(v, 0), hi)  # noqa: E731 - the message fields are unsigned
    msg = Image(height=clamp(height, 2**32 - 1), width=clamp(width, 2**32 - 1), encoding=encoding,
                is_bigendian=clamp(big, 255), step=clamp(step, 2**32 - 1), data=data)
    try:
        frame = msg_to_image(msg)
    except Genie4DError:
        return "clear_error"
    assert frame.image.shape[:2] == (msg.height, msg.width)
    return "ok"


@st.composite
def cloud_input(draw) -> tuple:
    fields = draw(st.lists(st.tuples(st.text(min_size=1, max_size=4), st.integers(0, 40), st.integers(0, 10),
                                     st.integers(0, 3)), max_size=5))
    return (fields, draw(st.integers(0, 48)), draw(st.integers(0, 20)), draw(st.integers(0, 3)),
            draw(st.integers(0, 8)), draw(st.booleans()), draw(st.binary(max_size=2048)))


def check_cloud(_ctx, value: tuple) -> str:
    from sensor_msgs.msg import PointCloud2, PointField

    from genie4d_ros.conversions import cloud_to_structured

    fields, point_step, width, height, row_pad, big, data = value
    msg = PointCloud2(height=height, width=width, point_step=point_step, row_step=point_step * width + row_pad,
                      data=data, is_bigendian=big,
                      fields=[PointField(name=n, offset=o, datatype=t, count=c) for n, o, t, c in fields])
    try:
        pts = cloud_to_structured(msg)
    except ValueError:
        return "clear_error"  # the documented error for a malformed cloud
    assert len(pts) == width * height
    return "ok"


@st.composite
def camera_info_input(draw) -> tuple:
    floats = st.floats(allow_nan=True, allow_infinity=True, width=64)
    return (draw(st.integers(0, 5000)), draw(st.integers(0, 5000)),
            draw(st.one_of(st.sampled_from(["plumb_bob", "rational_polynomial", "equidistant", ""]),
                           st.text(max_size=12))),
            draw(st.lists(floats, max_size=9)), draw(st.lists(floats, min_size=9, max_size=9)))


def check_camera_info(_ctx, value: tuple) -> str:
    from sensor_msgs.msg import CameraInfo

    from genie4d_ros.conversions import info_to_camera

    width, height, model, d, k = value
    msg = CameraInfo(width=width, height=height, distortion_model=model, d=d, k=k)
    return _clear(lambda: info_to_camera(msg))


def _bags_setup() -> dict:
    from genie4d_core.io import open_writer
    from genie4d_core.io.calibration import euroc_cam0
    from genie4d_core.types import ImageFrame, ImuNoise, ImuSample

    root = Path(tempfile.mkdtemp(prefix="genie4d_fuzz_"))
    cam = replace(euroc_cam0(), width=64, height=48)
    rng = np.random.default_rng(0)
    files: dict[str, dict[str, bytes]] = {}
    for fmt, name, layout in (("mcap", "a.mcap", None), ("ros1", "b.bag", "tum"), ("asl", "c_asl", None)):
        with open_writer(fmt, root / name, {"cam0": cam}, ImuNoise(), layout=layout) as w:
            for i in range(30):
                w.write(ImuSample(1000 + i * 5_000_000, rng.normal(size=3), rng.normal(size=3)))
                if i % 10 == 0:
                    w.write(ImageFrame(1000 + i * 5_000_000, rng.integers(0, 256, (48, 64), dtype=np.uint8), "mono8",
                                       "cam0", "cam0"))
        p = root / name
        if p.is_dir():  # a folder format: every text file of it can be mutated
            files[name] = {str(f.relative_to(p)): f.read_bytes() for f in p.rglob("*")
                           if f.is_file() and f.suffix in (".csv", ".yaml", ".txt")}
        else:
            files[name] = {"": p.read_bytes()}
    return {"root": root, "files": files, "work": root / "work"}


def _bags_teardown(ctx) -> None:
    shutil.rmtree(ctx["root"], ignore_errors=True)


BAG_NAMES = ("a.mcap", "b.bag", "c_asl")


@st.composite
def bag_input(draw, names: tuple[str, ...] = BAG_NAMES) -> tuple:
    name = draw(st.sampled_from(names))
    return name, draw(st.integers(0, 50)), draw(st.data())


def check_bag(ctx, value: tuple) -> str:
    from genie4d_core.io import open_source

    name, which, data = value
    originals = ctx["files"][name]
    keys = sorted(originals)
    target_key = keys[which % len(keys)]
    work = ctx["work"]
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir(parents=True)
    if target_key == "":
        path = work / name
        path.write_bytes(mutate(data, originals[""]))
    else:
        path = work / name
        shutil.copytree(ctx["root"] / name, path)
        (path / target_key).write_bytes(mutate(data, originals[target_key]))

    def read_all() -> None:
        with open_source(path, require_calibration=False) as src:
            for _ in src:
                pass
            src.ground_truth()
    return _clear(read_all)


def check_imu_msg(_ctx, value: tuple) -> str:
    """sensor_msgs/Imu -> ImuSample: any float (NaN, inf) and any stamp gives a sample or a clear error."""
    from sensor_msgs.msg import Imu

    from genie4d_ros.conversions import msg_to_imu

    sec, nsec, vals, cov0 = value
    msg = Imu()
    msg.header.stamp.sec, msg.header.stamp.nanosec = sec, nsec
    (msg.angular_velocity.x, msg.angular_velocity.y, msg.angular_velocity.z,
     msg.linear_acceleration.x, msg.linear_acceleration.y, msg.linear_acceleration.z) = vals
    msg.angular_velocity_covariance[0] = cov0
    return _clear(lambda: msg_to_imu(msg))


_f64 = st.floats(allow_nan=True, allow_infinity=True, width=64)
imu_msg_input = st.tuples(st.integers(-(2**31), 2**31 - 1), st.integers(0, 2**32 - 1),
                          st.tuples(*[_f64] * 6), _f64)


def targets() -> list[Target]:
    return [
        Target("protocol_parser", "protocol", protocol_input(), check_protocol),
        Target("live_capture_server", "protocol", session_input(), check_server, _server_setup, _server_teardown),
        Target("decode_image", "readers", image_input(), check_decode_image),
        Target("ros_image_msg", "readers", image_input(), check_image_msg),
        Target("ros_pointcloud2", "readers", cloud_input(), check_cloud),
        Target("ros_camera_info", "readers", camera_info_input(), check_camera_info),
        Target("ros_imu_msg", "readers", imu_msg_input, check_imu_msg),
        Target("mutated_bags", "readers", bag_input(), check_bag, _bags_setup, _bags_teardown),
    ]


def target(name: str) -> Target:
    return next(t for t in targets() if t.name == name)


