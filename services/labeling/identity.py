"""Tokens and annotators: who may call, and as whom."""

from __future__ import annotations

from sqlalchemy import select, update
from sqlmodel import Session

from services.labeling import schemas
from services.labeling.core.security import SCOPED_ROLES, hash_token, new_token
from services.labeling.errors import ServiceError, not_found
from services.labeling.experiments import get_experiment
from services.labeling.models import (
    Annotator,
    ApiToken,
    Assignment,
    utcnow,
)
from services.labeling.principal import Principal


def principal_for_token(session: Session, token: str) -> Principal | None:
    row = session.execute(
        select(Annotator.id, Annotator.name, Annotator.role)
        .join(ApiToken, ApiToken.annotator_id == Annotator.id)
        .where(ApiToken.token_hash == hash_token(token), ApiToken.revoked_at.is_(None),
               Annotator.active)).first()
    if row is None:
        return None
    experiments = None
    if row.role in SCOPED_ROLES:
        experiments = frozenset(session.execute(
            select(Assignment.experiment_id).where(Assignment.annotator_id == row.id)).scalars())
    return Principal(row.id, row.name, row.role, experiments)


def ensure_token(session: Session, token: str, name: str = "admin", role: str = "admin") -> None:
    """Install a configured token for `name` (idempotent: at every start)."""
    digest = hash_token(token)
    if session.execute(select(ApiToken.id).where(ApiToken.token_hash == digest)).first():
        return
    owner = session.execute(select(Annotator).where(Annotator.name == name)).scalars().first()
    if owner is None:
        owner = Annotator(name=name, role=role)
        session.add(owner)
        session.flush()
    elif owner.role != role:
        raise ServiceError(409, f"user {name!r} exists with role {owner.role}, not {role}")
    session.add(ApiToken(annotator_id=owner.id, token_hash=digest, prefix=token[:8]))
    session.commit()


def create_annotator(session: Session, body: schemas.AnnotatorCreate) -> schemas.AnnotatorWithToken:
    if session.execute(select(Annotator.id).where(Annotator.name == body.name)).first():
        raise ServiceError(409, f"an annotator named {body.name!r} exists; pick another name "
                                f"or add a token to it")
    for exp_id in body.experiments:
        get_experiment(session, exp_id)
    annotator = Annotator(name=body.name, role=body.role)
    session.add(annotator)
    session.flush()
    for exp_id in sorted(set(body.experiments)):
        session.add(Assignment(annotator_id=annotator.id, experiment_id=exp_id))
    token = _add_token(session, annotator.id)
    session.commit()
    return schemas.AnnotatorWithToken(**annotator_public(session, annotator).model_dump(),
                                      token=token)


def _add_token(session: Session, annotator_id: int) -> str:
    token = new_token()
    session.add(ApiToken(annotator_id=annotator_id, token_hash=hash_token(token), prefix=token[:8]))
    return token


def new_token_for(session: Session, annotator_id: int) -> schemas.AnnotatorWithToken:
    annotator = session.get(Annotator, annotator_id)
    if annotator is None:
        raise not_found(f"annotator {annotator_id}")
    token = _add_token(session, annotator_id)
    session.commit()
    return schemas.AnnotatorWithToken(**annotator_public(session, annotator).model_dump(),
                                      token=token)


def revoke_tokens(session: Session, annotator_id: int) -> int:
    if session.get(Annotator, annotator_id) is None:
        raise not_found(f"annotator {annotator_id}")
    n = session.execute(update(ApiToken).where(ApiToken.annotator_id == annotator_id,
                                               ApiToken.revoked_at.is_(None))
                        .values(revoked_at=utcnow())).rowcount
    session.commit()
    return n


def annotator_public(session: Session, a: Annotator) -> schemas.AnnotatorPublic:
    experiments = session.execute(select(Assignment.experiment_id)
                               .where(Assignment.annotator_id == a.id)).scalars().all()
    prefixes = session.execute(select(ApiToken.prefix).where(ApiToken.annotator_id == a.id,
                                                          ApiToken.revoked_at.is_(None))).scalars()
    return schemas.AnnotatorPublic(id=a.id, name=a.name, role=a.role, active=a.active,
                                   experiments=sorted(experiments),
                                   token_prefixes=list(prefixes), created_at=a.created_at)


def list_annotators(session: Session) -> list[schemas.AnnotatorPublic]:
    rows = session.execute(select(Annotator).order_by(Annotator.id)).scalars().all()
    return [annotator_public(session, a) for a in rows]
