"""Tokens (random, stored as SHA-256 digests) and signed clip URLs.

Tokens carry 256 random bits, so a fast hash is enough: there is nothing to brute-force, and
the lookup stays one indexed equality on every request."""

from __future__ import annotations

import hashlib
import hmac
import re
import secrets
import time

ROLES = ("admin", "trainer", "annotator", "oracle")
SCOPED_ROLES = ("annotator", "trainer", "oracle")
"""Roles whose tokens may be limited to the experiments their account is assigned to; an
admin's sees every experiment."""
OPEN_ROLES = ("trainer", "oracle")
"""Scoped roles whose tokens see every experiment while their account has no assignment: an
annotator with none sees none."""


def scope_refusal(role: str) -> str:
    return (f"a {role} token sees every experiment: only roles {', '.join(SCOPED_ROLES)} can "
            f"be limited to experiments (leave them out)")


# What a credential may look like, checked before any comparison or lookup: anything else is
# refused as invalid (hmac.compare_digest raises on non-ASCII text, which was a 500).
_TOKEN = re.compile(r"[\x21-\x7e]{8,512}")  # printable ASCII, no spaces
_SIGNATURE = re.compile(r"[0-9a-f]{32}")


def well_formed_token(token: str) -> bool:
    return _TOKEN.fullmatch(token) is not None


NO_TOKEN = "this needs `Authorization: Bearer <token>`"
BAD_TOKEN = "the token is not valid (unknown or revoked)"


def bearer_token(authorization: str) -> str | None:
    """The token of an `Authorization: Bearer <token>` header value; None when there is none
    or it cannot be a token."""
    scheme, _, token = authorization.partition(" ")
    token = token.strip()
    return token if scheme.lower() == "bearer" and well_formed_token(token) else None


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
    if _SIGNATURE.fullmatch(signature) is None or expires < time.time():
        return False
    return hmac.compare_digest(_signature(key, trajectory_id, expires), signature)


def _signature(key: bytes, trajectory_id: int, expires: int) -> str:
    return hmac.new(key, f"{trajectory_id}:{expires}".encode(), hashlib.sha256).hexdigest()[:32]


# What a browser may do with this service's answers. The pages (webui/) load only their own
# scripts and styles, so an injected script has nowhere to come from or send a token to;
# no page may be framed (clickjacking); no answer is sniffed into another type (a clip or a
# JSON error is never run as HTML); no URL (a signed clip URL is a credential) is sent on as
# a Referer. The API docs (/docs, /redoc) keep FastAPI's own page, which loads Swagger UI from
# its CDN and runs an inline script: they get every header but the page policy.
PAGE_POLICY = ("default-src 'self'; script-src 'self'; style-src 'self' 'unsafe-inline'; "
               "img-src 'self' data: blob:; media-src 'self' blob:; connect-src 'self'; "
               "object-src 'none'; base-uri 'none'; form-action 'self'; frame-ancestors 'none'")
_DOCS_POLICY = "frame-ancestors 'none'"
_ALWAYS = [(b"x-content-type-options", b"nosniff"), (b"x-frame-options", b"DENY"),
           (b"referrer-policy", b"no-referrer")]
_PAGE = [*_ALWAYS, (b"content-security-policy", PAGE_POLICY.encode())]
_DOCS = [*_ALWAYS, (b"content-security-policy", _DOCS_POLICY.encode())]


class SecurityHeaders:
    """ASGI middleware: the headers above on every HTTP answer."""

    def __init__(self, app):
        self.app = app

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        extra = _DOCS if scope["path"] in ("/docs", "/redoc") else _PAGE

        async def with_headers(message):
            if message["type"] == "http.response.start":
                message["headers"] = [*message.get("headers", ()), *extra]
            await send(message)

        await self.app(scope, receive, with_headers)
