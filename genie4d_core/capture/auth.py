"""Pairing tokens: random, URL-safe, compared in constant time."""
from __future__ import annotations

import hmac
import secrets


def generate_token(nbytes: int = 16) -> str:
    return secrets.token_urlsafe(nbytes)


def check_token(expected: str, presented: object) -> bool:
    if not isinstance(presented, str):
        return False
    return hmac.compare_digest(expected.encode(), presented.encode())


def pairing_url(host: str, port: int, token: str, tls: bool) -> str:
    scheme = "https" if tls else "http"
    shown = f"[{host}]" if ":" in host else host
    return f"{scheme}://{shown}:{port}/#token={token}"
