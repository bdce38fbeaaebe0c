"""Tokens and accounts: who may call, and as whom."""

from __future__ import annotations

import logging

from sqlalchemy import select, update
from sqlmodel import Session

from cbrlhf.labeling import schemas
from cbrlhf.labeling.core.security import OPEN_ROLES, SCOPED_ROLES, hash_token, new_token
from cbrlhf.labeling.errors import ServiceError, not_found
from cbrlhf.labeling.experiments import get_experiment
from cbrlhf.labeling.models import (
    Account,
    ApiToken,
    Assignment,
    utcnow,
)
from cbrlhf.labeling.principal import Principal

log = logging.getLogger("cbrlhf.labeling")


def principal_for_token(session: Session, token: str) -> Principal | None:
    row = session.execute(
        select(Account.id, Account.name, Account.role)
        .join(ApiToken, ApiToken.account_id == Account.id)
        .where(ApiToken.token_hash == hash_token(token), ApiToken.revoked_at.is_(None),
               Account.active)).first()
    if row is None:
        return None
    experiments = None
    if row.role in SCOPED_ROLES:
        experiments = frozenset(session.execute(
            select(Assignment.experiment_id).where(Assignment.account_id == row.id)).scalars())
        if not experiments and row.role in OPEN_ROLES:
            experiments = None  # a trainer or oracle with no assignment sees every experiment
    return Principal(row.id, row.name, row.role, experiments)


ENV_MARK = "env:"
"""The start of the listed prefix of a token installed from the environment (ensure_token)."""


def ensure_token(session: Session, token: str, name: str = "admin", role: str = "admin") -> None:
    """Install the token the environment configures for `name`, at every start. It replaces the
    token the environment installed for `name` before, which is revoked now: rotating
    CBRLHF_ADMIN_TOKEN and restarting revokes the old one. A token once revoked stays revoked,
    whatever the environment says at later starts. Tokens made through the API are left as
    they are."""
    digest = hash_token(token)
    mark = (ENV_MARK + token)[:12]
    owner = session.execute(select(Account).where(Account.name == name)).scalars().first()
    if owner is not None and owner.role != role:
        raise ServiceError(409, f"user {name!r} exists with role {owner.role}, not {role}")
    known = session.execute(select(ApiToken).where(ApiToken.token_hash == digest)).scalars().first()
    if known is not None:
        if known.revoked_at is not None:
            log.warning("the configured token of %r (%s...) is revoked and stays revoked; "
                        "configure a new one", name, token[:4])
        elif not known.prefix.startswith(ENV_MARK):  # installed before the mark existed
            known.prefix = mark
            session.add(known)
        owner_id = known.account_id
    else:
        if owner is None:
            owner = Account(name=name, role=role)
            session.add(owner)
            session.flush()
        session.add(ApiToken(account_id=owner.id, token_hash=digest, prefix=mark))
        owner_id = owner.id
    rotated = session.execute(
        update(ApiToken).where(ApiToken.account_id == owner_id, ApiToken.token_hash != digest,
                               ApiToken.prefix.startswith(ENV_MARK),
                               ApiToken.revoked_at.is_(None))
        .values(revoked_at=utcnow())).rowcount
    if rotated:
        log.info("revoked %d earlier configured token(s) of %r", rotated, name)
    session.commit()


def create_account(session: Session, body: schemas.AccountCreate) -> schemas.AccountWithToken:
    if session.execute(select(Account.id).where(Account.name == body.name)).first():
        raise ServiceError(409, f"an account named {body.name!r} exists; pick another name "
                                f"or add a token to it")
    for exp_id in body.experiments:
        get_experiment(session, exp_id)
    account = Account(name=body.name, role=body.role)
    session.add(account)
    session.flush()
    for exp_id in sorted(set(body.experiments)):
        session.add(Assignment(account_id=account.id, experiment_id=exp_id))
    token = _add_token(session, account.id)
    session.commit()
    return schemas.AccountWithToken(**account_public(session, account).model_dump(),
                                      token=token)


def _add_token(session: Session, account_id: int) -> str:
    token = new_token()
    session.add(ApiToken(account_id=account_id, token_hash=hash_token(token), prefix=token[:8]))
    return token


def new_token_for(session: Session, account_id: int) -> schemas.AccountWithToken:
    account = session.get(Account, account_id)
    if account is None:
        raise not_found(f"account {account_id}")
    token = _add_token(session, account_id)
    session.commit()
    return schemas.AccountWithToken(**account_public(session, account).model_dump(),
                                      token=token)


def revoke_tokens(session: Session, account_id: int) -> int:
    if session.get(Account, account_id) is None:
        raise not_found(f"account {account_id}")
    n = session.execute(update(ApiToken).where(ApiToken.account_id == account_id,
                                               ApiToken.revoked_at.is_(None))
                        .values(revoked_at=utcnow())).rowcount
    session.commit()
    return n


def account_public(session: Session, a: Account) -> schemas.AccountPublic:
    experiments = session.execute(select(Assignment.experiment_id)
                               .where(Assignment.account_id == a.id)).scalars().all()
    prefixes = session.execute(select(ApiToken.prefix).where(ApiToken.account_id == a.id,
                                                          ApiToken.revoked_at.is_(None))).scalars()
    return schemas.AccountPublic(id=a.id, name=a.name, role=a.role, active=a.active,
                                   experiments=sorted(experiments),
                                   token_prefixes=list(prefixes), created_at=a.created_at)


def list_accounts(session: Session) -> list[schemas.AccountPublic]:
    rows = session.execute(select(Account).order_by(Account.id)).scalars().all()
    return [account_public(session, a) for a in rows]
