"""Dependencies of the routes: the database session and the caller's identity and role."""

from __future__ import annotations

import asyncio
import json
import logging
import math
import time
from collections.abc import AsyncIterator, Callable, Coroutine
from typing import Annotated, Any, TypeVar

from fastapi import Depends, Request, Response
from fastapi import Path as PathParam
from fastapi import Query as QueryParam
from fastapi.exceptions import RequestValidationError
from fastapi.routing import APIRoute
from fastapi.security import HTTPBearer
from pydantic import BaseModel, ValidationError
from sqlalchemy import Engine
from sqlmodel import Session
from starlette.concurrency import run_in_threadpool
from starlette.requests import ClientDisconnect

from cbrlhf.labeling import identity
from cbrlhf.labeling.core.config import AUTH_FAILURE_BURST, AUTH_FAILURES_PER_S, Settings
from cbrlhf.labeling.core.security import BAD_TOKEN, NO_TOKEN, bearer_token, hash_token
from cbrlhf.labeling.errors import ServiceError
from cbrlhf.labeling.principal import Principal

M = TypeVar("M", bound=BaseModel)
UNKNOWN_TTL_S = 30.0
MAX_UNKNOWN = 10_000
"""Unknown tokens are remembered this long, this many at most, so that asking again costs no
lookup."""
log = logging.getLogger("cbrlhf.labeling")


def get_settings(request: Request) -> Settings:
    return request.app.state.settings


async def get_session(request: Request) -> AsyncIterator[Session]:
    # A coroutine, so that closing the session (which ends its transaction and, on SQLite,
    # releases the writer lock) runs on the event loop: as a plain generator its exit would
    # wait for a free worker thread, and under load every worker thread can be waiting for
    # that very lock.
    with Session(request.app.state.engine, expire_on_commit=False) as session:
        yield session


SessionDep = Annotated[Session, Depends(get_session)]
# Ids in paths and query strings are bounded: an integer beyond the database's 64 bits is a
# 422 with a message, not an overflow deep in the driver.
IdPath = Annotated[int, PathParam(ge=0, le=2**62)]
IdQuery = Annotated[int, QueryParam(ge=0, le=2**62)]
SettingsDep = Annotated[Settings, Depends(get_settings)]


class PrincipalCache:
    """Who a token belongs to, remembered for `ttl_s` so a busy annotator's requests skip the
    lookup. This process forgets everything when an admin changes tokens or assignments;
    other processes of the same service see such a change within `ttl_s`."""

    def __init__(self, ttl_s: float = 2.0, unknown_ttl_s: float = UNKNOWN_TTL_S,
                 max_unknown: int = MAX_UNKNOWN):
        self.ttl_s = ttl_s
        self._entries: dict[str, tuple[Principal, float]] = {}
        # Tokens found unknown, by hash: asked again within unknown_ttl_s, they cost no lookup.
        # Bounded: past max_unknown the oldest is forgotten first.
        self.unknown_ttl_s, self.max_unknown = unknown_ttl_s, max_unknown
        self._unknown: dict[str, float] = {}
        self._loading: dict[str, asyncio.Future] = {}
        self._generation = 0  # bumped by clear(): a lookup begun before it is not remembered

    async def get(self, engine: Engine, token: str) -> Principal | None:
        key = hash_token(token)
        hit = self._entries.get(key)
        now = time.monotonic()
        if hit is not None and hit[1] > now:
            return hit[0]
        miss = self._unknown.get(key)
        if miss is not None:
            if miss > now:
                return None
            del self._unknown[key]
        # One lookup per token at a time: when a busy token's entry expires, its concurrent
        # requests await the same lookup instead of each taking a worker thread for it. The
        # lookup is a task of its own, so a request that goes away does not cancel it for the
        # others.
        lookup = self._loading.get(key)
        if lookup is None:
            lookup = asyncio.ensure_future(self._remember(engine, token, key))
            self._loading[key] = lookup
            lookup.add_done_callback(lambda done: self._forget_lookup(key, done))
        return await asyncio.shield(lookup)

    async def _remember(self, engine: Engine, token: str, key: str) -> Principal | None:
        generation = self._generation
        who = await run_in_threadpool(self._load, engine, token)
        if generation != self._generation:
            return who
        if who is not None:
            if len(self._entries) > 10_000:
                self._entries.clear()
            self._entries[key] = (who, time.monotonic() + self.ttl_s)
        else:
            while len(self._unknown) >= self.max_unknown:
                del self._unknown[next(iter(self._unknown))]
            self._unknown[key] = time.monotonic() + self.unknown_ttl_s
        return who

    def known(self, token: str) -> bool:
        """Whether `token` is remembered as valid now (no lookup)."""
        hit = self._entries.get(hash_token(token))
        return hit is not None and hit[1] > time.monotonic()

    def _forget_lookup(self, key: str, done: asyncio.Future) -> None:
        self._loading.pop(key, None)
        if not done.cancelled():
            done.exception()  # retrieved here too: no warning when every waiter went away

    @staticmethod
    def _load(engine: Engine, token: str) -> Principal | None:
        with Session(engine) as session:
            return identity.principal_for_token(session, token)

    def clear(self) -> None:
        """Forget everything: after tokens, accounts or assignments changed (a token made now
        may be one remembered as unknown)."""
        self._entries.clear()
        self._unknown.clear()
        self._generation += 1


class AuthThrottle:
    """Failed authentications cost a client address: each answer 401 to a request that sent
    credentials takes one of `burst` allowances, which come back at `per_s` a second. An
    address with none left is answered 429 (with Retry-After) before any lookup, unless its
    token is one the principal cache already knows as valid -- so a valid token, from any
    other address or already in use from this one, is unaffected. At most `max_clients`
    addresses are tracked. Behind a reverse proxy the address is the proxy's unless uvicorn
    is told to trust its forwarded headers (docs/deployment.md)."""

    def __init__(self, app, burst: int = AUTH_FAILURE_BURST, per_s: float = AUTH_FAILURES_PER_S,
                 max_clients: int = 10_000):
        self.app, self.burst, self.per_s, self.max_clients = app, burst, per_s, max_clients
        self._clients: dict[str, list[float]] = {}  # address -> [allowance, as of (monotonic)]

    def _allowance(self, address: str, now: float) -> float:
        entry = self._clients.get(address)
        if entry is None:
            return float(self.burst)
        entry[0] = min(self.burst, entry[0] + (now - entry[1]) * self.per_s)
        entry[1] = now
        return entry[0]

    def _failed(self, address: str) -> None:
        now = time.monotonic()
        left = self._allowance(address, now)
        if address not in self._clients and len(self._clients) >= self.max_clients:
            for a in [a for a, e in self._clients.items()
                      if e[0] + (now - e[1]) * self.per_s >= self.burst]:
                del self._clients[a]  # recovered: nothing to remember
            while len(self._clients) >= self.max_clients:
                del self._clients[next(iter(self._clients))]
        self._clients[address] = [left - 1.0, now]

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        header = None
        for name, value in scope["headers"]:
            if name == b"authorization":
                header = value
                break
        if header is None or not header.strip() or not scope["path"].startswith("/api/"):
            # no credentials, or a path that reads none (health checks, the pages): nothing
            # to fail, nothing to refuse
            return await self.app(scope, receive, send)
        client = scope.get("client")
        address = client[0] if client else "?"
        if address in self._clients:
            left = self._allowance(address, time.monotonic())
            if left < 1.0:
                token = bearer_token(header.decode("latin-1"))
                principals = scope["app"].state.principals
                if token is None or not principals.known(token):
                    wait = max(1, math.ceil((1.0 - left) / self.per_s))
                    return await _too_many(send, wait)

        async def watched(message):
            if message["type"] == "http.response.start" and message["status"] == 401:
                self._failed(address)
            await send(message)

        await self.app(scope, receive, watched)


async def _too_many(send, wait_s: int) -> None:
    body = json.dumps({"detail": f"too many failed authentications from this address; retry "
                                 f"after {wait_s} s"}).encode()
    await send({"type": "http.response.start", "status": 429,
                "headers": [(b"content-type", b"application/json"),
                            (b"content-length", str(len(body)).encode()),
                            (b"retry-after", str(wait_s).encode())]})
    await send({"type": "http.response.body", "body": body})


# The caller's identity is one dependency of one level that reads the header itself: FastAPI
# solves every level of sub-dependencies again on every request (and runs a plain-function
# one on a worker thread), which cost more than the dictionary lookup of a cached token. As a
# subclass of HTTPBearer it is still listed as the bearer scheme in the OpenAPI document.
class BearerPrincipal(HTTPBearer):
    """The caller, from `Authorization: Bearer <token>`: 401 without a valid token (None when
    `optional`), 403 when `roles` are given and the token has none of them."""

    def __init__(self, *roles: str, optional: bool = False):
        super().__init__(auto_error=False, scheme_name="HTTPBearer",
                         description="A token made by an admin (POST /api/v1/accounts).")
        self.roles = roles
        self.optional = optional

    async def __call__(self, request: Request) -> Principal | None:  # type: ignore[override]
        decided = request.scope.get(_DECIDED)
        if decided is not None and decided[0] is self:  # by RoleFirstRoute, before the body
            return decided[1]
        who = await self._decide(request)
        request.scope[_DECIDED] = (self, who)
        return who

    async def _decide(self, request: Request) -> Principal | None:
        header = request.headers.get("authorization", "")
        if not header.strip():
            if self.optional:
                return None
            raise ServiceError(401, NO_TOKEN)
        token = bearer_token(header)
        who = (None if token is None else
               await request.app.state.principals.get(request.app.state.engine, token))
        if who is None:
            raise ServiceError(401, BAD_TOKEN)
        if self.roles and who.role not in self.roles:
            raise ServiceError(403, f"this needs a token with role {' or '.join(self.roles)}; "
                                    f"yours has role {who.role}")
        return who


_DECIDED = "cbrlhf.principal"  # the scope key of (gate, principal) once decided


def _gate_of(dependant) -> BearerPrincipal | None:
    stack = list(dependant.dependencies)
    while stack:
        dep = stack.pop()
        if isinstance(dep.call, BearerPrincipal):
            return dep.call
        stack.extend(dep.dependencies)
    return None


class RoleFirstRoute(APIRoute):
    """A route whose caller is decided from the headers alone -- 401 without a valid token, 403
    for a role the route does not take -- before FastAPI reads and parses the body: a caller
    that may not use the route costs no body read, no parse and no memory for it (a malformed
    body from the wrong role is a 403, not a 422). The route's own dependency then reuses the
    answer. A client that goes away while its body is read is one log line, not a traceback."""

    def get_route_handler(self) -> Callable[[Request], Coroutine[Any, Any, Response]]:
        handler = super().get_route_handler()
        gate = _gate_of(self.dependant)

        async def role_first(request: Request) -> Response:
            if gate is not None:
                await gate(request)
            try:
                return await handler(request)
            except ClientDisconnect:
                client = request.client.host if request.client else "?"
                log.info("%s %s: the client %s went away before its body was read",
                         request.method, request.url.path, client)
                return Response(status_code=400)  # nobody reads it

        return role_first


current_principal = BearerPrincipal()
optional_principal = BearerPrincipal(optional=True)


def require(*roles: str) -> BearerPrincipal:
    return BearerPrincipal(*roles)


def json_body(model: type[M], raw: bytes) -> M:
    """`raw` parsed and validated in one pass (pydantic's JSON parser), for a hot route that
    reads its own body; errors are the 422 FastAPI gives for a declared body."""
    try:
        return model.model_validate_json(raw)
    except ValidationError as exc:
        errors = []
        for e in exc.errors(include_url=False, include_context=False):
            e = {**e, "loc": ("body", *e["loc"])}
            if e["type"] == "json_invalid":
                e["msg"] = f"JSON decode error ({e['msg']})"
            errors.append(e)
        raise RequestValidationError(errors) from None


def body_schema(model: type[BaseModel]) -> dict:
    """The OpenAPI requestBody of a route that reads its own JSON body (see json_body), with
    the model's schema inline: the model must not nest others (their $defs would dangle)."""
    schema = model.model_json_schema()
    if "$defs" in schema:
        raise TypeError(f"{model.__name__} nests other models; declare it as a body parameter")
    return {"requestBody": {"required": True, "content": {"application/json": {"schema": schema}}}}


Anyone = Annotated[Principal, Depends(current_principal)]
Admin = Annotated[Principal, Depends(require("admin"))]
Trainer = Annotated[Principal, Depends(require("admin", "trainer"))]
Labeller = Annotated[Principal, Depends(require("annotator", "oracle", "admin"))]
Insider = Annotated[Principal, Depends(require("admin", "trainer", "oracle"))]
