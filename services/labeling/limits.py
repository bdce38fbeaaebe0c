"""What one client may cost the service before it is known, and how long it may take.

- `BodyGate` (ASGI middleware): a request with a body must carry a valid bearer token, and
  its body must fit the route's limit, before any of the body is read. Unauthenticated or
  oversized bodies are refused from the headers alone (401, 413), never spooled; a chunked
  body is counted as it arrives and cut off at the limit.
- `client_limits_protocol`: uvicorn's HTTP protocol with what one connection may hold: a
  deadline for the request head, a bound on its size, a deadline for the body, no body where
  none is taken, and a cap on the connections from one address. By itself uvicorn times a
  connection out only between requests, so a client that sends half its headers, or a body a
  byte at a time, holds the connection forever; and it grows a long header on the event loop.
- `AnswerHoldsNoTransaction` (ASGI middleware): the request's database transactions end before
  any of its answer is sent, so a client that reads slowly holds no lock or connection.
- `server_options`: the uvicorn settings every way of serving uses (cbrlhf serve, the
  embedded service): keep-alive, the protocol above, the connection limit.

Every number is a setting (`core/config.py`, CBRLHF_* variables); docs/reliability.md lists them.
"""

from __future__ import annotations

import ipaddress
import json
from contextvars import ContextVar

import httptools
from sqlalchemy import event
from sqlalchemy.exc import DBAPIError, OperationalError
from sqlalchemy.orm import Session as OrmSession
from uvicorn.protocols.http.httptools_impl import STATUS_LINE, HttpToolsProtocol

from cbrlhf.labeling.core.config import Settings
from cbrlhf.labeling.core.security import BAD_TOKEN, NO_TOKEN, bearer_token
from cbrlhf.labeling.errors import DATABASE_DOWN, RETRY_AFTER_S

# How long the server keeps an idle connection open. Longer than clients keep theirs in a pool
# (httpx and requests: 5 s, uvicorn's default too): with equal timeouts a client can send a
# request on a connection in the instant the server closes it, and gets no answer at all.
KEEP_ALIVE_S = 30


# How long a refused connection goes on being read (and what it sends dropped) before it is
# closed: a socket closed with unread data in it sends a reset, which can destroy the refusal
# in flight before the client reads it.
LINGER_S = 2.0
# Methods whose requests take no body here; a body on them is refused from its headers.
NO_BODY_METHODS = frozenset({b"GET", b"HEAD", b"DELETE", b"OPTIONS", b"TRACE", b"CONNECT"})
BODY_PATHS = b"/api/"  # only the API takes bodies: health, docs and static files have none


class _Refused(Exception):
    """Raised in a parser callback to stop parsing a request that is refused."""


def client_limits_protocol(settings: Settings) -> type[HttpToolsProtocol]:
    """uvicorn's httptools protocol (its default; `uvicorn[standard]` brings httptools) with
    what one client may hold (docs/reliability.md, "Limits"):

    - a deadline for each request head, armed when a connection opens and when a request
      begins, disarmed when its headers are complete (between requests uvicorn's own keep-alive
      timeout applies);
    - a bound on the head's bytes, counted as they arrive and before they reach the parser
      (whose growth of a long URL or header value is quadratic, on the event loop), and on its
      header fields: a 431 beyond either;
    - a body where none is taken (GET, HEAD, DELETE, ...; any path outside /api/) is a 413 from
      the headers, so it is neither read nor drained;
    - a deadline for each request body, between reads and in total, since incoming data resets
      uvicorn's keep-alive timer: a 408 (or, once an answer has begun, the connection closed);
    - at most `max_connections_per_address` open connections from one address, counted across
      this server's connections: beyond it a 503 before anything is read.

    Costs on the hot path: a length check and an addition per read, a clock read per request,
    a look at the headers of a bodyless method's request; a timer only for a body that does
    not arrive with its headers."""
    head_timeout_s = settings.header_timeout_s
    max_head, max_headers = settings.max_head_bytes, settings.max_headers
    body_idle_s, body_total_s = settings.body_idle_timeout_s, settings.body_timeout_s
    per_address = settings.connections_per_address
    open_from: dict[str, int] = {}  # open connections per client address, for this server

    class ClientLimitsHttpTools(HttpToolsProtocol):
        _head_deadline = None  # a timer while a head is awaited
        _in_head = True  # from a connection's start or a message's end until its headers end
        _head_bytes = 0
        _heads = 0  # request heads completed on this connection
        _refusal: tuple[int, str] | None = None  # set by a callback that raises _Refused
        _body_from = None  # loop time the headers of a body still arriving ended
        _body_last = 0.0  # loop time of the body's last read
        _body_timer = None
        _address = None  # counted in open_from
        _refusing = False  # answered with a refusal: the rest is dropped, then closed
        _linger = None
        _head_only = False  # a HEAD request: its answer has no body

        def connection_made(self, transport) -> None:
            address = _address_of(transport) if per_address else None
            if address is not None:
                n = open_from.get(address, 0)
                if n >= per_address:  # not even seen by uvicorn: no share of max_connections
                    self.transport = transport
                    return self._refuse_connection(
                        503, f"more than {per_address} connections from one address; close "
                             f"one, or retry later", b"retry-after: 1\r\n")
                open_from[address] = n + 1
                self._address = address
            super().connection_made(transport)
            self._await_head()

        def connection_lost(self, exc) -> None:
            if self._address is not None:
                n = open_from.pop(self._address) - 1
                if n:
                    open_from[self._address] = n
                self._address = None
            self._head_arrived()
            self._body_done()
            if self._linger is not None:
                self._linger.cancel()
            if self.flow is None:  # refused in connection_made: uvicorn never knew it
                return
            super().connection_lost(exc)

        def data_received(self, data: bytes) -> None:
            if self._refusing:
                return
            if self._in_head:
                room = max_head - self._head_bytes
                if len(data) > room:
                    # the head may end within `room`, and a body or the next request follow
                    # in the same read: parse what fits, refuse only an unfinished head
                    heads = self._heads
                    self._feed(data[:room])
                    if self._refusing or self.transport.is_closing():
                        return
                    if self._heads == heads:
                        return self._refuse(431, f"the request head (its line and headers) "
                                                 f"is larger than {max_head} bytes")
                    return self.data_received(data[room:])  # counts a next head as well
                self._head_bytes += len(data)
            elif self._body_from is not None:
                self._body_last = self.loop.time()
            self._feed(data)
            if self._body_from is not None and self._body_timer is None and not self._refusing:
                self._body_timer = self.loop.call_at(
                    min(self._body_last + body_idle_s, self._body_from + body_total_s),
                    self._body_check)

        def _feed(self, data: bytes) -> None:  # uvicorn's data_received, with our refusals
            self._unset_keepalive_if_required()
            try:
                self.parser.feed_data(data)
            except httptools.HttpParserUpgrade:
                if self._should_upgrade():
                    self.handle_websocket_upgrade()
                else:
                    self._unsupported_upgrade_warning()
            except httptools.HttpParserError:
                refusal, self._refusal = self._refusal, None
                if refusal is not None:
                    self._refuse(*refusal)
                else:
                    self.logger.warning("Invalid HTTP request received.")
                    self.send_400_response("Invalid HTTP request received.")

        def on_message_begin(self) -> None:
            super().on_message_begin()
            self._await_head()

        def on_header(self, name: bytes, value: bytes) -> None:
            if len(self.headers) >= max_headers:
                self._refusal = (431, f"more than {max_headers} header fields")
                raise _Refused
            super().on_header(name, value)

        def on_headers_complete(self) -> None:
            self._head_arrived()
            self._in_head = False
            self._heads += 1
            method = self.parser.get_method()
            if (method in NO_BODY_METHODS or not _path(self.url).startswith(BODY_PATHS)) \
                    and _declares_body(self.headers):
                self._head_only = method == b"HEAD"
                self._refusal = (413, f"{method.decode('ascii', 'replace')} "
                                      f"{_path(self.url).decode('ascii', 'replace')[:200]} "
                                      f"takes no request body")
                raise _Refused
            super().on_headers_complete()
            self._body_from = self._body_last = self.loop.time()

        def on_message_complete(self) -> None:
            self._body_done()
            self._in_head, self._head_bytes = True, 0
            super().on_message_complete()
            cycle = self.cycle
            if cycle is not None and cycle.response_complete and not self.pipeline \
                    and self.timeout_keep_alive_task is None and not self.transport.is_closing():
                # answered before its body ended (uvicorn armed its keep-alive timer then, and
                # the rest of the body cancelled it): idle from now on, so time it out again
                self.timeout_keep_alive_task = self.loop.call_later(
                    self.timeout_keep_alive, self.timeout_keep_alive_handler)

        # ---- deadlines
        def _await_head(self) -> None:
            if self._head_deadline is None:
                self._head_deadline = self.loop.call_later(head_timeout_s, self._head_timed_out)

        def _head_arrived(self) -> None:
            if self._head_deadline is not None:
                self._head_deadline.cancel()
                self._head_deadline = None

        def _head_timed_out(self) -> None:
            self._head_deadline = None
            if not self.transport.is_closing():
                self.transport.close()

        def _body_done(self) -> None:
            self._body_from = None
            if self._body_timer is not None:
                self._body_timer.cancel()
                self._body_timer = None

        def _body_check(self) -> None:
            self._body_timer = None
            if self._body_from is None or self._refusing or self.transport.is_closing():
                return
            now = self.loop.time()
            if self.flow.read_paused:  # the server is not reading: no time lost by the client
                self._body_last = now
            if now >= self._body_from + body_total_s:
                detail = f"the request body did not arrive within {body_total_s:g} s"
            elif now >= self._body_last + body_idle_s:
                detail = f"no part of the request body arrived for {body_idle_s:g} s"
            else:
                self._body_timer = self.loop.call_at(
                    min(self._body_last + body_idle_s, self._body_from + body_total_s),
                    self._body_check)
                return
            cycle = self.cycle
            if cycle is not None and not cycle.response_started and not self.pipeline:
                cycle.disconnected = True  # the app reads a disconnect and sends nothing
                cycle.waiting_for_100_continue = False
                cycle.message_event.set()
                self._refuse_connection(408, detail)
            else:  # an answer is on its way (or queued behind another): no 408 between
                self._refusing = True
                self._body_done()
                self.transport.close()

        # ---- refusals
        def _refuse(self, status: int, detail: str) -> None:
            """Answer `status` to a request that has no cycle (its head is refused) and close,
            unless an earlier request's answer is not all written yet (pipelining): then only
            close, since the refusal would come before it."""
            cycle = self.cycle
            if self.pipeline or (cycle is not None and not cycle.response_complete):
                self._refusing = True
                self._head_arrived()
                self._body_done()
                self.transport.close()
                return
            self._refuse_connection(status, detail)

        def _refuse_connection(self, status: int, detail: str, extra: bytes = b"") -> None:
            self._refusing = True
            self._head_arrived()
            self._body_done()
            body = json.dumps({"detail": detail}).encode()
            self.transport.write(b"".join([
                STATUS_LINE[status], b"content-type: application/json\r\n",
                b"content-length: %d\r\n" % len(body), extra, b"connection: close\r\n\r\n",
                b"" if self._head_only else body]))
            if self.transport.can_write_eof():
                self.transport.write_eof()
            if self.flow is not None:
                self.flow.resume_reading()
            self._linger = self.loop.call_later(LINGER_S, self.transport.close)

    return ClientLimitsHttpTools


def _address_of(transport) -> str | None:
    """The client address connections are counted by: IPv4, or an IPv6 /64 (one host often
    holds a whole /64); None for a Unix socket."""
    peer = transport.get_extra_info("peername")
    if not isinstance(peer, tuple) or not peer or not isinstance(peer[0], str):
        return None
    host = peer[0]
    if ":" not in host:
        return host
    ip = ipaddress.IPv6Address(host.split("%", 1)[0])
    if ip.ipv4_mapped is not None:
        return str(ip.ipv4_mapped)
    return str(ipaddress.IPv6Network((ip, 64), strict=False))


def _path(url: bytes) -> bytes:
    return url if url[:1] == b"/" else (httptools.parse_url(url).path or b"")


def _declares_body(headers: list[tuple[bytes, bytes]]) -> bool:
    for name, value in headers:
        if name == b"transfer-encoding" or (name == b"content-length" and value.strip(b"0 ")):
            return True
    return False


def server_options(settings: Settings) -> dict:
    return {"timeout_keep_alive": KEEP_ALIVE_S,
            "http": client_limits_protocol(settings),
            "ws": "none",  # no route is a WebSocket, and an upgrade would leave these limits
            "limit_concurrency": settings.max_connections}


# The sessions whose transactions a request has begun: set per request by
# AnswerHoldsNoTransaction; worker threads run in a copy of the request's context, so a route's
# session, begun in the thread pool, is recorded here too. (Threads of their own, like the label
# writer's, have an empty context and are never touched.)
_REQUEST_SESSIONS: ContextVar[list[OrmSession] | None] = ContextVar("cbrlhf_request_sessions",
                                                                    default=None)


@event.listens_for(OrmSession, "after_begin")
def _record_session(session: OrmSession, _transaction, _connection) -> None:
    sessions = _REQUEST_SESSIONS.get()
    if sessions is not None and session not in sessions:
        sessions.append(session)


class AnswerHoldsNoTransaction:
    """Ends the transactions a request's sessions still hold before each part of its answer is
    sent. FastAPI closes a request's session only after the whole answer is sent, and a client
    may read slowly or not at all: a transaction open meanwhile held, on SQLite, the
    process-wide writer lock (every transaction takes it, db.py) and stalled every other
    request; on PostgreSQL a pooled connection. A route's answer is computed before it is
    sent (a streamed one reads in transactions of its own, reports.export_rows), so ending the
    transaction here is what closing the session afterwards would do, only sooner."""

    def __init__(self, app):
        self.app = app

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        sessions: list[OrmSession] = []
        token = _REQUEST_SESSIONS.set(sessions)

        async def send_without_transaction(message):
            for session in sessions:
                if session.in_transaction():
                    try:
                        session.rollback()
                    except Exception:  # a broken connection: dropped, its transaction ends
                        session.invalidate()
            await send(message)

        try:
            await self.app(scope, receive, send_without_transaction)
        finally:
            _REQUEST_SESSIONS.reset(token)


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
