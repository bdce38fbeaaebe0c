"""Tokens (random, stored as SHA-256 digests) and signed clip URLs.

Tokens carry 256 random bits, so a fast hash is enough: there is nothing to brute-force, and
the lookup stays one indexed equality on every request."""

from __future__ import annotations

import hashlib
import hmac
import secrets
import time

ROLES = ("admin", "trainer", "annotator", "oracle")


def new_token() -> str:
    return "cbr_" + secrets.token_urlsafe(32)


def hash_token(token: str) -> str:
    return hashlib.sha256(token.encode()).hexdigest()


def sign_clip(key: bytes, trajectory_id: int, ttl_s: float) -> tuple[int, str]:
    """Expiry and signature of a clip URL: browsers load <video src> without headers, so the
    URL itself carries a short-lived grant for that one clip."""
    expires = int(time.time() + ttl_s)
    return expires, _signature(key, trajectory_id, expires)


def verify_clip(key: bytes, trajectory_id: int, expires: int, signature: str) -> bool:
    if expires < time.time():
        return False
    return hmac.compare_digest(_signature(key, trajectory_id, expires), signature)


def _signature(key: bytes, trajectory_id: int, expires: int) -> str:
    return hmac.new(key, f"{trajectory_id}:{expires}".encode(), hashlib.sha256).hexdigest()[:32]
