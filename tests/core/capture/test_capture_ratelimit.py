"""Failed logins to the capture server are rate-limited per client address: token bucket, exponential lockouts,
bounded memory, counted and logged; the token comparison stays constant-time (hashed, any length)."""
from __future__ import annotations

import logging
import time

import pytest

from genie4d_core.capture import protocol as wire
from genie4d_core.capture.auth import check_token
from genie4d_core.capture.client import CaptureClient, CaptureClientError
from genie4d_core.capture.config import CaptureConfig
from genie4d_core.capture.protocol import CameraIntrinsics
from genie4d_core.capture.ratelimit import LoginRateLimit, LoginRateLimiter, address_key
from genie4d_core.capture.server import CLOSE_RATE_LIMITED, CaptureServer
from genie4d_core.capture.session import CollectingSink
from genie4d_core.errors import ConfigError

TOKEN = "ratelimit-test-token"
CAM = CameraIntrinsics(8, 6, 10.0, 10.0, 4.0, 3.0)


class FakeClock:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


def fail(limiter: LoginRateLimiter, host: str) -> tuple[float, float]:
    """One failed attempt: (refusal wait of acquire, lockout started by the failure)."""
    wait = limiter.acquire(host)
    if wait > 0:
        return wait, 0.0
    return 0.0, limiter.failure(host)


def test_bucket_then_exponential_lockouts_and_success_resets() -> None:
    clock = FakeClock()
    lim = LoginRateLimiter(LoginRateLimit(burst=3, refill_s=10.0, lockout_s=5.0, max_lockout_s=18.0), clock)
    assert [fail(lim, "10.0.0.1") for _ in range(2)] == [(0.0, 0.0), (0.0, 0.0)]
    assert fail(lim, "10.0.0.1") == (0.0, 5.0)  # the bucket is empty: first lockout
    wait, _ = fail(lim, "10.0.0.1")
    assert wait == pytest.approx(5.0)
    assert lim.acquire("10.0.0.2") == 0.0  # other addresses are not affected
    clock.t += 5.0  # lockout over; 0.5 attempts refilled -> still has to wait for the bucket
    assert lim.acquire("10.0.0.1") == pytest.approx(5.0)
    clock.t += 5.0
    assert fail(lim, "10.0.0.1") == (0.0, 10.0)  # second lockout: doubled
    clock.t += 10.0 + 10.0  # the bucket refilled two attempts meanwhile
    assert [fail(lim, "10.0.0.1") for _ in range(2)] == [(0.0, 0.0), (0.0, 18.0)]  # third: capped at 18 s
    clock.t += 18.0 + 10.0
    assert lim.acquire("10.0.0.1") == 0.0
    lim.success("10.0.0.1")  # a good login: clean slate (full bucket, no strikes)
    assert [fail(lim, "10.0.0.1")[1] for _ in range(3)] == [0.0, 0.0, 5.0]
    snap = lim.snapshot()
    assert snap["lockouts"] == 4 and snap["failures"] == 9 and snap["refused"] == 2
    assert snap["addresses_locked"] == 1


def test_in_flight_attempts_are_bounded_by_the_burst() -> None:
    clock = FakeClock()
    lim = LoginRateLimiter(LoginRateLimit(burst=4, refill_s=10.0), clock)
    assert [lim.acquire("10.0.0.9") for _ in range(5)][:4] == [0.0] * 4
    assert lim.acquire("10.0.0.9") > 0  # four unauthenticated connections already open
    lim.success("10.0.0.9")
    assert lim.acquire("10.0.0.9") == 0.0


def test_table_memory_is_bounded() -> None:
    clock = FakeClock()
    lim = LoginRateLimiter(LoginRateLimit(burst=2, max_addresses=16, forget_after_s=60.0), clock)
    for i in range(1000):
        fail(lim, f"10.1.{i // 256}.{i % 256}")
        clock.t += 0.01
    assert len(lim) == 16 and lim.counts["evicted"] == 1000 - 16
    clock.t += 1000.0  # long quiet: the stale ones are forgotten before anything is evicted
    fail(lim, "192.168.0.1")
    assert lim.counts["forgotten"] == 16 and len(lim) == 1


def test_address_keys() -> None:
    assert address_key("127.0.0.1") == "127.0.0.1"
    assert address_key("::ffff:10.0.0.7") == "10.0.0.7"
    # one IPv6 host usually holds its whole /64: rotating the interface id does not buy new attempts
    assert address_key("2001:db8:1:2::1") == address_key("2001:db8:1:2:ffff::99") == "2001:db8:1:2::/64"
    assert address_key("fe80::1%eth0") == "fe80::/64"
    assert address_key("?") == "?"


def test_disabled_and_invalid_limits() -> None:
    lim = LoginRateLimiter(LoginRateLimit(burst=1, enabled=False))
    assert all(fail(lim, "10.0.0.1") == (0.0, 0.0) for _ in range(50)) and len(lim) == 0
    with pytest.raises(ConfigError):
        LoginRateLimit(burst=0)
    with pytest.raises(ConfigError):
        LoginRateLimit(lockout_s=100.0, max_lockout_s=10.0)


def test_token_check_is_total() -> None:
    assert check_token(TOKEN, TOKEN)
    for bad in (TOKEN[:-1], TOKEN + "x", "", "\ud800", None, 12, ["x"]):
        assert not check_token(TOKEN, bad)


def client(srv, token: str) -> CaptureClient:
    return CaptureClient(srv.ws_url, token, CAM, imu_rate_hz=100.0, frame_encoding="mono8")


def test_server_locks_out_an_address_after_failed_logins(caplog) -> None:
    limits = LoginRateLimit(burst=3, refill_s=1.0, lockout_s=1.0, max_lockout_s=4.0)
    with CaptureServer(CaptureConfig(port=0, token=TOKEN, rate_limit=limits), CollectingSink(),
                       stamp_mode="device") as srv, caplog.at_level(logging.WARNING, "genie4d.capture"):
        for _ in range(3):
            with pytest.raises(CaptureClientError, match="bad_token"):
                client(srv, "wrong-token-000").connect()
        # locked out: even the right token is refused, before the hello is read
        t0 = time.monotonic()
        with pytest.raises(CaptureClientError, match="rate_limited"):
            client(srv, TOKEN).connect()
        from websockets.exceptions import ConnectionClosed
        from websockets.sync.client import connect

        with connect(srv.ws_url, proxy=None, legacy=True) as ws:
            msg = wire.parse_server_message(ws.recv(timeout=5))
            assert msg.header["code"] == "rate_limited" and 0 < msg.header["retry_after_s"] <= 1.0
            with pytest.raises(ConnectionClosed) as closed:
                ws.recv(timeout=5)
            assert closed.value.rcvd.code == CLOSE_RATE_LIMITED
        time.sleep(max(0.0, 1.1 - (time.monotonic() - t0)))
        good = client(srv, TOKEN)
        good.connect()  # the lockout is over: the right token gets in again
        good.close()
        assert srv.rejected["bad_token"] == 3 and srv.rejected["rate_limited"] == 2
        snap = srv.limiter.snapshot()
        assert snap["lockouts"] == 1 and snap["failures"] == 3 and snap["addresses_tracked"] == 0
    assert sum("locked out for 1 s" in r.getMessage() for r in caplog.records) == 1  # once per lockout
    assert not any("rate_limited" in r.getMessage() for r in caplog.records)  # refusals are not logged each


def test_malformed_hellos_count_as_failed_logins() -> None:
    limits = LoginRateLimit(burst=2, refill_s=30.0, lockout_s=30.0, max_lockout_s=30.0)
    from websockets.sync.client import connect

    with CaptureServer(CaptureConfig(port=0, token=TOKEN, rate_limit=limits), CollectingSink(),
                       stamp_mode="device") as srv:
        for payload in (b"G4DC garbage", "a text frame"):
            with connect(srv.ws_url, proxy=None, legacy=True) as ws:
                ws.send(payload)
                assert wire.parse_server_message(ws.recv(timeout=5)).header["fatal"]
        with pytest.raises(CaptureClientError, match="rate_limited"):
            client(srv, TOKEN).connect()
        assert srv.limiter.snapshot()["addresses_locked"] == 1
