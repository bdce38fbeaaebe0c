"""What one client may cost the service before it is known, and how long it may take.

- `BodyGate` (ASGI middleware): a request with a body must carry a valid bearer token, and
  its body must fit the route's limit, before any of the body is read. Unauthenticated or
  oversized bodies are refused from the headers alone (401, 413), never spooled; a chunked
  body is counted as it arrives and cut off at the limit.
- `header_timeout_protocol`: uvicorn's HTTP protocol with a deadline for the request head. By
  itself uvicorn times a connection out only between requests, so a client that sends half
  its headers holds the connection forever.
- `server_options`: the uvicorn settings every way of serving uses (cbrlhf serve, the
  embedded service): keep-alive, the header deadline, the connection limit.
"""

from __future__ import annotations

import json

from sqlalchemy.exc import DBAPIError, OperationalError
from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol

from services.labeling.core.config import Settings
from services.labeling.core.security import BAD_TOKEN, NO_TOKEN, bearer_token
from services.labeling.errors import DATABASE_DOWN, RETRY_AFTER_S

# How long the server keeps an idle connection open. Longer than clients keep theirs in a pool
# (httpx and requests: 5 s, uvicorn's default too): with equal timeouts a client can send a
# request on a connection in the instant the server closes it, and gets no answer at all.
KEEP_ALIVE_S = 30


def header_timeout_protocol(timeout_s: float) -> type[HttpToolsProtocol]:
    """uvicorn's httptools protocol (its default; `uvicorn[standard]` brings httptools) with a
    deadline for each request head: armed when a connection opens and when a request begins,
    disarmed when its headers are complete. Between requests uvicorn's own keep-alive timeout
    applies."""

    class HeaderTimeoutHttpTools(HttpToolsProtocol):
        _head_deadline = None

        def connection_made(self, transport) -> None:
            super().connection_made(transport)
            self._await_head()

        def on_message_begin(self) -> None:
            super().on_message_begin()
            self._await_head()

        def on_headers_complete(self) -> None:
            self._head_arrived()
            super().on_headers_complete()

        def connection_lost(self, exc) -> None:
            self._head_arrived()
            super().connection_lost(exc)

        def _await_head(self) -> None:
            if self._head_deadline is None:
                self._head_deadline = self.loop.call_later(timeout_s, self._head_timed_out)

        def _head_arrived(self) -> None:
            if self._head_deadline is not None:
                self._head_deadline.cancel()
                self._head_deadline = None

        def _head_timed_out(self) -> None:
            self._head_deadline = None
            if not self.transport.is_closing():
                self.transport.close()

    return HeaderTimeoutHttpTools


def server_options(settings: Settings) -> dict:
    return {"timeout_keep_alive": KEEP_ALIVE_S,
            "http": header_timeout_protocol(settings.header_timeout_s),
            "limit_concurrency": settings.max_connections}


def _clip_upload(path: str) -> bool:
    return path.startswith("/api/v1/trajectories/") and path.endswith("/clip")


class BodyGate:
    """Refuse a request body from its headers: no valid bearer token (401), or larger than
    the route allows (413); count a body without Content-Length as it comes."""

    def __init__(self, app, settings: Settings):
        self.app, self.settings = app, settings

    def limit(self, path: str) -> int:
        # a multipart upload carries the clip plus its part headers
        return self.settings.max_clip_bytes + 65536 if _clip_upload(path) else self.settings.max_json_bytes

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http" or scope["method"] in ("GET", "HEAD", "OPTIONS", "DELETE"):
            return await self.app(scope, receive, send)
        headers = dict(scope["headers"])
        length = headers.get(b"content-length")
        chunked = b"chunked" in headers.get(b"transfer-encoding", b"").lower()
        if length in (None, b"0") and not chunked:
            return await self.app(scope, receive, send)  # no body to read
        path = scope["path"]
        if path.startswith("/api/"):
            header = headers.get(b"authorization", b"").decode("latin-1")
            token = bearer_token(header)
            who = None
            if token is not None:
                state = scope["app"].state
                try:
                    who = await state.principals.get(state.engine, token)
                except (OperationalError, DBAPIError):  # as the routes answer it (main.py)
                    return await _refuse(send, 503, DATABASE_DOWN,
                                         [(b"retry-after", RETRY_AFTER_S.encode())])
            if who is None:  # the same answers as the routes' own check (api/deps.py)
                return await _refuse(send, 401, BAD_TOKEN if header.strip() else NO_TOKEN)
        limit = self.limit(path)
        if length is not None and (not length.isdigit() or int(length) > limit):
            return await _refuse(send, 413, f"the body is larger than this route's limit of "
                                            f"{limit} bytes")
        received, refused = 0, False

        async def counted():
            nonlocal received, refused
            if refused:
                return {"type": "http.disconnect"}
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > limit:  # answer now; the app reads a disconnect, sends nothing
                    refused = True
                    await _refuse(send, 413, f"the body is larger than this route's limit of "
                                             f"{limit} bytes")
                    return {"type": "http.disconnect"}
            return message

        async def send_unless_refused(message):
            if not refused:
                await send(message)

        await self.app(scope, counted, send_unless_refused)


async def _refuse(send, status: int, detail: str, extra: list | None = None) -> None:
    body = json.dumps({"detail": detail}).encode()
    headers = [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode()),
               (b"connection", b"close"), *(extra or [])]
    if status == 401:
        headers.append((b"www-authenticate", b"Bearer"))
    await send({"type": "http.response.start", "status": status, "headers": headers})
    await send({"type": "http.response.body", "body": body})
