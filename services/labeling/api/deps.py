"""Dependencies of the routes: the database session and the caller's identity and role."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from typing import Annotated

from fastapi import Depends, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from sqlmodel import Session

from services.labeling import crud
from services.labeling.core.config import Settings
from services.labeling.core.security import hash_token
from services.labeling.crud import Principal, ServiceError

bearer = HTTPBearer(auto_error=False, description="A token made by an admin (POST /api/v1/annotators).")


def get_settings(request: Request) -> Settings:
    return request.app.state.settings


def get_session(request: Request) -> Iterator[Session]:
    with Session(request.app.state.engine, expire_on_commit=False) as session:
        yield session


SessionDep = Annotated[Session, Depends(get_session)]
SettingsDep = Annotated[Settings, Depends(get_settings)]


class PrincipalCache:
    """Who a token belongs to, remembered for `ttl_s` so a busy annotator's requests skip the
    lookup. This process forgets everything when an admin changes tokens or assignments;
    other processes of the same service see such a change within `ttl_s`."""

    def __init__(self, ttl_s: float = 2.0):
        self.ttl_s = ttl_s
        self._entries: dict[str, tuple[Principal, float]] = {}

    def get(self, session: Session, token: str) -> Principal | None:
        key = hash_token(token)
        hit = self._entries.get(key)
        now = time.monotonic()
        if hit is not None and hit[1] > now:
            return hit[0]
        who = crud.principal_for_token(session, token)
        session.rollback()  # end the read transaction before the route's own work
        if who is not None:
            if len(self._entries) > 10_000:
                self._entries.clear()
            self._entries[key] = (who, now + self.ttl_s)
        return who

    def clear(self) -> None:
        self._entries.clear()


def optional_principal(request: Request, session: SessionDep, credentials: Annotated[
        HTTPAuthorizationCredentials | None, Depends(bearer)]) -> Principal | None:
    if credentials is None:
        return None
    who = request.app.state.principals.get(session, credentials.credentials)
    if who is None:
        raise ServiceError(401, "the token is not valid (unknown or revoked)")
    return who



def current_principal(who: Annotated[Principal | None, Depends(optional_principal)]) -> Principal:
    if who is None:
        raise ServiceError(401, "this needs `Authorization: Bearer <token>`")
    return who


def require(*roles: str) -> Callable[..., Principal]:
    def check(who: Annotated[Principal, Depends(current_principal)]) -> Principal:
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
