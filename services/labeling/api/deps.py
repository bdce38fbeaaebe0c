"""Dependencies of the routes: the database session and the caller's identity and role."""

from __future__ import annotations

import asyncio
import time
from collections.abc import AsyncIterator, Awaitable, Callable
from typing import Annotated

from fastapi import Depends, Request
from fastapi import Path as PathParam
from fastapi import Query as QueryParam
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from sqlalchemy import Engine
from sqlmodel import Session
from starlette.concurrency import run_in_threadpool

from services.labeling import crud
from services.labeling.core.config import Settings
from services.labeling.core.security import hash_token
from services.labeling.crud import Principal, ServiceError

bearer = HTTPBearer(auto_error=False, description="A token made by an admin (POST /api/v1/annotators).")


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

    async def get(self, engine: Engine, token: str) -> Principal | None:
        key = hash_token(token)
        hit = self._entries.get(key)
        now = time.monotonic()
        if hit is not None and hit[1] > now:
            return hit[0]
        # One lookup per token at a time: when a busy token's entry expires, its concurrent
        # requests wait for the same lookup instead of each taking a worker thread for it.
        loading = self._loading.get(key)
        if loading is not None:
            return await asyncio.shield(loading)
        loading = asyncio.get_running_loop().create_future()
        self._loading[key] = loading
        try:
            who = await run_in_threadpool(self._load, engine, token)
        except BaseException as exc:
            loading.set_exception(exc)
            loading.exception()  # retrieved: no "never retrieved" warning without waiters
            raise
        finally:
            del self._loading[key]
        loading.set_result(who)
        if who is not None:
            if len(self._entries) > 10_000:
                self._entries.clear()
            self._entries[key] = (who, now + self.ttl_s)
        return who

    @staticmethod
    def _load(engine: Engine, token: str) -> Principal | None:
        with Session(engine) as session:
            return crud.principal_for_token(session, token)

    def clear(self) -> None:
        self._entries.clear()


# The identity dependencies are coroutines: FastAPI runs a plain function dependency on a
# worker thread, one thread hop per dependency per request, which costs more than the
# dictionary lookup of a cached token.
async def _lookup(request: Request, token: str) -> Principal:
    who = await request.app.state.principals.get(request.app.state.engine, token)
    if who is None:
        raise ServiceError(401, "the token is not valid (unknown or revoked)")
    return who


async def optional_principal(request: Request, credentials: Annotated[
        HTTPAuthorizationCredentials | None, Depends(bearer)]) -> Principal | None:
    return None if credentials is None else await _lookup(request, credentials.credentials)


async def current_principal(request: Request, credentials: Annotated[
        HTTPAuthorizationCredentials | None, Depends(bearer)]) -> Principal:
    if credentials is None:
        raise ServiceError(401, "this needs `Authorization: Bearer <token>`")
    return await _lookup(request, credentials.credentials)


def require(*roles: str) -> Callable[..., Awaitable[Principal]]:
    # one level of dependencies, not three: each level is solved again on every request
    async def check(request: Request, credentials: Annotated[
            HTTPAuthorizationCredentials | None, Depends(bearer)]) -> Principal:
        who = await current_principal(request, credentials)
        if who.role not in roles:
            raise ServiceError(403, f"this needs a token with role {' or '.join(roles)}; "
                                    f"yours has role {who.role}")
        return who
    return check


Anyone = Annotated[Principal, Depends(current_principal)]
Admin = Annotated[Principal, Depends(require("admin"))]
Trainer = Annotated[Principal, Depends(require("admin", "trainer"))]
Labeller = Annotated[Principal, Depends(require("annotator", "oracle", "admin"))]
Insider = Annotated[Principal, Depends(require("admin", "trainer", "oracle"))]
