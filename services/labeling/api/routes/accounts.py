from __future__ import annotations

from fastapi import APIRouter, Request, status

from cbrlhf.labeling import identity, schemas
from cbrlhf.labeling.api.deps import Admin, Anyone, IdPath, RoleFirstRoute, SessionDep
from cbrlhf.labeling.errors import ServiceError

router = APIRouter(tags=["accounts"], route_class=RoleFirstRoute)


@router.get("/me", response_model=schemas.Me)
def whoami(who: Anyone):
    """Who this token belongs to (the web UI checks a token with it)."""
    return schemas.Me(id=who.id, name=who.name, role=who.role,
                      experiments=None if who.experiments is None else sorted(who.experiments))


@router.post("/accounts", status_code=status.HTTP_201_CREATED,
             response_model=schemas.AccountWithToken)
def create_account(body: schemas.AccountCreate, session: SessionDep, _: Admin):
    """An account -- a person (role annotator), a trainer, an oracle or an admin -- and its
    first token, shown only in this answer."""
    return identity.create_account(session, body)


@router.get("/accounts", response_model=list[schemas.AccountPublic])
def list_accounts(session: SessionDep, _: Admin):
    return identity.list_accounts(session)


@router.post("/accounts/{account_id}/tokens", status_code=status.HTTP_201_CREATED,
             response_model=schemas.AccountWithToken)
def add_token(account_id: IdPath, session: SessionDep, _: Admin):
    return identity.new_token_for(session, account_id)


@router.delete("/accounts/{account_id}/tokens", response_model=schemas.Status)
def revoke_tokens(account_id: IdPath, request: Request, session: SessionDep, _: Admin):
    n = identity.revoke_tokens(session, account_id)
    request.app.state.principals.clear()
    return schemas.Status(status=f"revoked {n} token(s)")


@router.api_route("/annotators{rest:path}", methods=["GET", "POST", "DELETE"],
                  include_in_schema=False)
def renamed(rest: str):
    """The earlier name of /accounts: a clear answer rather than a 404."""
    raise ServiceError(410, f"/api/v1/annotators{rest} is now /api/v1/accounts{rest} (accounts "
                            f"hold every role: annotators, trainers, oracles, admins)")
