from __future__ import annotations

from fastapi import APIRouter, Request, status

from services.labeling import identity, schemas
from services.labeling.api.deps import Admin, Anyone, IdPath, SessionDep

router = APIRouter(tags=["annotators"])


@router.get("/me", response_model=schemas.Me)
def whoami(who: Anyone):
    """Who this token belongs to (the web UI checks a token with it)."""
    return schemas.Me(id=who.id, name=who.name, role=who.role,
                      experiments=None if who.experiments is None else sorted(who.experiments))


@router.post("/annotators", status_code=status.HTTP_201_CREATED,
             response_model=schemas.AnnotatorWithToken)
def create_annotator(body: schemas.AnnotatorCreate, session: SessionDep, _: Admin):
    """An annotator (or trainer, oracle, admin) and its first token, shown only in this answer."""
    return identity.create_annotator(session, body)


@router.get("/annotators", response_model=list[schemas.AnnotatorPublic])
def list_annotators(session: SessionDep, _: Admin):
    return identity.list_annotators(session)


@router.post("/annotators/{annotator_id}/tokens", status_code=status.HTTP_201_CREATED,
             response_model=schemas.AnnotatorWithToken)
def add_token(annotator_id: IdPath, session: SessionDep, _: Admin):
    return identity.new_token_for(session, annotator_id)


@router.delete("/annotators/{annotator_id}/tokens", response_model=schemas.Status)
def revoke_tokens(annotator_id: IdPath, request: Request, session: SessionDep, _: Admin):
    n = identity.revoke_tokens(session, annotator_id)
    request.app.state.principals.clear()
    return schemas.Status(status=f"revoked {n} token(s)")
