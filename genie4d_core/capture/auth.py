"""Pairing tokens: random, URL-safe, compared in constant time."""
from __future__ import annotations

import hashlib
import hmac
import secrets


def generate_token(nbytes: int = 16) -> str:
    return secrets.token_urlsafe(nbytes)


def check_token(expected: str, presented: object) -> bool:
    """True when ``presented`` is the token. Both sides are hashed first (SHA-256), so the constant-time
    comparison takes the same time whatever the presented length, too."""
    if not isinstance(presented, str):
        return False
    want = hashlib.sha256(expected.encode()).digest()
    got = hashlib.sha256(presented.encode("utf-8", "surrogatepass")).digest()  # JSON allows lone surrogates
    return hmac.compare_digest(want, got)


def pairing_url(host: str, port: int, token: str, tls: bool) -> str:
    scheme = "https" if tls else "http"
    shown = f"[{host}]" if ":" in host else host
    return f"{scheme}://{shown}:{port}/#token={token}"
