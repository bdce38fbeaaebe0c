"""Dependencies of the routes: the database session and the caller's identity and role."""

from __future__ import annotations

import asyncio
import time
from collections.abc import AsyncIterator
from typing import Annotated, TypeVar

from fastapi import Depends, Request
from fastapi import Path as PathParam
from fastapi import Query as QueryParam
from fastapi.exceptions import RequestValidationError
from fastapi.security import HTTPBearer
from pydantic import BaseModel, ValidationError
from sqlalchemy import Engine
from sqlmodel import Session
from starlette.concurrency import run_in_threadpool

from services.labeling import identity
from services.labeling.core.config import Settings
from services.labeling.core.security import BAD_TOKEN, NO_TOKEN, bearer_token, hash_token
from services.labeling.errors import ServiceError
from services.labeling.principal import Principal

M = TypeVar("M", bound=BaseModel)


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

    def __init__(self, ttl_s: float = 2.0):
        self.ttl_s = ttl_s
        self._entries: dict[str, tuple[Principal, float]] = {}
        self._loading: dict[str, asyncio.Future] = {}
        self._generation = 0  # bumped by clear(): a lookup begun before it is not remembered

    async def get(self, engine: Engine, token: str) -> Principal | None:
        key = hash_token(token)
        hit = self._entries.get(key)
        now = time.monotonic()
        if hit is not None and hit[1] > now:
            return hit[0]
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
        if who is not None and generation == self._generation:
            if len(self._entries) > 10_000:
                self._entries.clear()
            self._entries[key] = (who, time.monotonic() + self.ttl_s)
        return who

    def _forget_lookup(self, key: str, done: asyncio.Future) -> None:
        self._loading.pop(key, None)
        if not done.cancelled():
            done.exception()  # retrieved here too: no warning when every waiter went away

    @staticmethod
    def _load(engine: Engine, token: str) -> Principal | None:
        with Session(engine) as session:
            return identity.principal_for_token(session, token)

    def clear(self) -> None:
        self._entries.clear()
        self._generation += 1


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
