"""Rate limiting of failed logins to the capture server, per client address.

Every address has a token bucket of ``burst`` login attempts, refilled by one every ``refill_s``. Every
unauthenticated connection takes one before its hello is read (so at most ``burst`` attempts of one address are
in flight at once); a successful login forgets the address (a clean slate). When a failed attempt (wrong pairing
token, a malformed or missing hello) leaves the bucket empty, the address is locked out for ``lockout_s``, doubled
for every further lockout without a success in between (exponential backoff), at most ``max_lockout_s``. Refused
connections (locked out, or no attempt left) are closed before the hello is read, so no token is compared.

Memory is bounded: at most ``max_addresses`` entries; when the table is full, entries without a failure for
``forget_after_s`` are dropped first, then the least recently failed one (counted as ``evicted``). IPv6 clients
are keyed by their /64 prefix (one host usually holds the whole /64), IPv4 clients by their address.
"""
from __future__ import annotations

import ipaddress
import logging
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass

from genie4d_core.errors import ConfigError

log = logging.getLogger("genie4d.capture")


@dataclass(frozen=True)
class LoginRateLimit:
    """Limits on failed login attempts per client address (``enabled=False`` turns the limiter off)."""

    burst: int = 5
    """login attempts an address may make in a row (or have in flight) before it has to wait"""
    refill_s: float = 12.0
    """one more attempt is allowed per this many seconds [s]"""
    lockout_s: float = 12.0
    """first lockout [s]; each further lockout without a success in between doubles it"""
    max_lockout_s: float = 900.0
    """longest lockout [s]"""
    max_addresses: int = 4096
    """addresses remembered at most (bounded memory)"""
    forget_after_s: float = 900.0
    """an address without a failure for this long may be dropped from a full table [s]"""
    enabled: bool = True

    def __post_init__(self) -> None:
        if self.burst < 1 or self.max_addresses < 1:
            raise ConfigError(f"rate_limit.burst and max_addresses must be >= 1, got {self.burst}, "
                              f"{self.max_addresses}")
        if not (self.refill_s > 0 and 0 < self.lockout_s <= self.max_lockout_s and self.forget_after_s > 0):
            raise ConfigError("rate_limit: refill_s, lockout_s, forget_after_s must be > 0 and "
                              "lockout_s <= max_lockout_s")


@dataclass
class _Entry:
    tokens: float
    updated_s: float  # monotonic time of the last refill
    last_failure_s: float
    strikes: int = 0  # lockouts since the last success
    locked_until_s: float = 0.0


def address_key(host: str) -> str:
    """The table key of a client address: IPv4 as is, IPv6 by its /64 (IPv4-mapped IPv6 as IPv4)."""
    try:
        ip = ipaddress.ip_address(host.split("%", 1)[0])
    except ValueError:
        return host  # not an IP (a unix socket path, "?"): keyed as given
    if isinstance(ip, ipaddress.IPv6Address):
        if ip.ipv4_mapped is not None:
            return str(ip.ipv4_mapped)
        return str(ipaddress.IPv6Network((ip, 64), strict=False))
    return str(ip)


class LoginRateLimiter:
    """Thread-safe per-address limiter of failed logins (see the module docstring)."""

    def __init__(self, limits: LoginRateLimit | None = None, clock: Callable[[], float] = time.monotonic):
        self.limits = limits or LoginRateLimit()
        self.clock = clock
        self._table: OrderedDict[str, _Entry] = OrderedDict()  # least recently failed first
        self._lock = threading.Lock()
        self.counts = {"failures": 0, "lockouts": 0, "refused": 0, "evicted": 0, "forgotten": 0}

    def __len__(self) -> int:
        return len(self._table)

    def _refill(self, e: _Entry, now: float) -> None:
        e.tokens = min(float(self.limits.burst), e.tokens + (now - e.updated_s) / self.limits.refill_s)
        e.updated_s = now

    def acquire(self, host: str) -> float:
        """Start a login attempt of ``host``: 0 when it may go on (one attempt taken from its bucket), else the
        seconds until it may try again (locked out, or all its attempts are in flight; counted as refused)."""
        if not self.limits.enabled:
            return 0.0
        key, now, lim = address_key(host), self.clock(), self.limits
        with self._lock:
            e = self._table.get(key)
            if e is None:
                self._make_room(now)
                e = self._table[key] = _Entry(float(lim.burst), now, now - lim.forget_after_s)
            self._refill(e, now)
            if now < e.locked_until_s:
                self.counts["refused"] += 1
                return e.locked_until_s - now
            if e.tokens < 1.0:
                self.counts["refused"] += 1
                return (1.0 - e.tokens) * lim.refill_s
            e.tokens -= 1.0
            return 0.0

    def failure(self, host: str) -> float:
        """The attempt of ``host`` failed (after :meth:`acquire`); returns the lockout it starts [s] (0: none)."""
        if not self.limits.enabled:
            return 0.0
        key, now, lim = address_key(host), self.clock(), self.limits
        with self._lock:
            self.counts["failures"] += 1
            e = self._table.pop(key, None)
            if e is None:  # evicted meanwhile (or no acquire): start a fresh entry with this attempt taken
                self._make_room(now)
                e = _Entry(float(lim.burst) - 1.0, now, now)
            self._table[key] = e  # most recently failed last
            self._refill(e, now)
            e.last_failure_s = now
            if e.tokens >= 1.0:
                return 0.0
            e.strikes += 1
            lockout = min(lim.max_lockout_s, lim.lockout_s * 2.0 ** (e.strikes - 1))
            e.locked_until_s = now + lockout
            self.counts["lockouts"] += 1
        log.warning("capture: %s locked out for %.0f s after repeated failed logins (lockout %d)", key, lockout,
                    e.strikes)
        return lockout

    def success(self, host: str) -> None:
        """A login of ``host`` succeeded: forget its failures."""
        with self._lock:
            self._table.pop(address_key(host), None)

    def _make_room(self, now: float) -> None:
        if len(self._table) < self.limits.max_addresses:
            return
        stale = [k for k, e in self._table.items()
                 if now - e.last_failure_s >= self.limits.forget_after_s and now >= e.locked_until_s]
        for k in stale:
            del self._table[k]
        self.counts["forgotten"] += len(stale)
        while len(self._table) >= self.limits.max_addresses:
            self._table.popitem(last=False)
            self.counts["evicted"] += 1

    def snapshot(self) -> dict[str, int]:
        """Counters plus the number of addresses tracked and locked out now."""
        now = self.clock()
        with self._lock:
            locked = sum(1 for e in self._table.values() if now < e.locked_until_s)
            return {**self.counts, "addresses_tracked": len(self._table), "addresses_locked": locked}
