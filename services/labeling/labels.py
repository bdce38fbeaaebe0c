"""Labels: storing one (the ORM reference path; the rule is cbrlhf.labeling.acceptance)
and reading them back."""

from __future__ import annotations

from sqlalchemy import select, update
from sqlalchemy.exc import IntegrityError
from sqlmodel import Session

from cbrlhf.labeling import schemas
from cbrlhf.labeling.acceptance import LeaseView, label_refusal
from cbrlhf.labeling.errors import ServiceError, not_found
from cbrlhf.labeling.models import (
    Account,
    Experiment,
    LabelRecord,
    Lease,
    Query,
    utcnow,
)
from cbrlhf.labeling.principal import Principal

_ANSWERS = ("query_id", "y_r", "y_c", "z0", "z1", "time_ms")


def _same_submission(row: LabelRecord, body: schemas.LabelCreate, who: Principal) -> bool:
    return row.annotator_id == who.id and all(getattr(row, f) == getattr(body, f) for f in _ANSWERS)


def _replay(session: Session, body: schemas.LabelCreate, who: Principal) -> LabelRecord | None:
    """The stored label of an earlier delivery of this submission, if any (409 if it differs)."""
    old = session.execute(select(LabelRecord).where(
        LabelRecord.submission_id == body.submission_id)).scalars().first()
    if old is None:
        return None
    if not _same_submission(old, body, who):
        raise ServiceError(409, f"submission_id {body.submission_id!r} was used for a different "
                                f"label; make a new id for a new answer")
    return old


def submit_label(session: Session, who: Principal,
                 body: schemas.LabelCreate) -> tuple[schemas.LabelPublic, bool]:
    """(label, created). Commits before returning: an acknowledged label is durable.

    The common case costs five statements: the query, its live leases, the sequence number,
    the insert and the updates. Retries and conflicts are told apart only on the way out
    (the unique submission id and (query, annotator) constraints decide)."""
    # The row lock (PostgreSQL; SQLite's BEGIN IMMEDIATE already serialises) makes the lease
    # check and the label count below current, and concurrent labels of one query queue here.
    query = session.get(Query, body.query_id, with_for_update=True)
    if query is None or not who.may_see(query.experiment_id):
        session.rollback()
        raise not_found(f"query {body.query_id}")
    now = utcnow()
    leases = session.execute(select(Lease).where(Lease.query_id == query.id, Lease.active)
                             .order_by(Lease.id.desc())).scalars().all()
    mine = next((lease for lease in leases if lease.annotator_id == who.id), None)
    problem = label_refusal(
        query_id=query.id, status=query.status, gold=query.gold, labels_done=query.labels_done,
        labels_wanted=query.labels_wanted, annotator_id=who.id,
        leases=[LeaseView(lease.annotator_id, lease.expires_at > now) for lease in leases])
    if problem is not None:
        return label_view(_settle(session, body, who, query, problem), query, who.name), False
    # Taking the experiment's next sequence number locks its row until commit, so labels of
    # one experiment commit in sequence order and a trainer's cursor never skips one.
    seq = session.execute(update(Experiment).where(Experiment.id == query.experiment_id)
                          .values(label_seq=Experiment.label_seq + 1)
                          .returning(Experiment.label_seq)).scalar_one()
    row = LabelRecord(seq=seq, experiment_id=query.experiment_id, annotator_id=who.id,
                      iteration=query.iteration, policy_version=query.policy_version,
                      **body.model_dump())
    session.add(row)
    query.labels_done += 1
    if not query.gold and query.labels_done >= query.labels_wanted:
        query.status = "complete"
    if mine is not None:
        mine.active = False
    try:
        session.commit()
    except IntegrityError:  # a retry of a stored submission, or a second label of this annotator
        session.rollback()
        old = _settle(session, body, who, query, f"you have already labelled query {query.id}")
        return label_view(old, query, who.name), False
    return label_view(row, query, who.name), True


def _settle(session: Session, body: schemas.LabelCreate, who: Principal, query: Query,
            problem: str) -> LabelRecord:
    """A label that cannot be inserted: the stored one if this is a retry, else a 409."""
    session.rollback()
    old = _replay(session, body, who)
    if old is not None:
        return old
    mine = session.execute(select(LabelRecord.id).where(LabelRecord.query_id == query.id,
                                                        LabelRecord.annotator_id == who.id)).first()
    session.rollback()
    raise ServiceError(409, f"you have already labelled query {query.id}" if mine else problem)


def label_view(row: LabelRecord, query: Query, annotator: str) -> schemas.LabelPublic:
    return schemas.LabelPublic(**row.model_dump(), pair_key=query.pair_key, annotator=annotator,
                               gold=query.gold)


def label_views(session: Session, rows: list[LabelRecord]) -> list[schemas.LabelPublic]:
    if not rows:
        return []
    qids = {r.query_id for r in rows}
    aids = {r.annotator_id for r in rows}
    queries = {q.id: q for q in session.execute(select(Query).where(Query.id.in_(qids))).scalars()}
    names = dict(session.execute(select(Account.id, Account.name).where(Account.id.in_(aids))).all())
    return [schemas.LabelPublic(**r.model_dump(), pair_key=queries[r.query_id].pair_key,
                                annotator=names[r.annotator_id], gold=queries[r.query_id].gold)
            for r in rows]


def labels_since(session: Session, experiment_id: int, since: int, limit: int,
                 include_gold: bool) -> list[LabelRecord]:
    stmt = select(LabelRecord).where(LabelRecord.experiment_id == experiment_id,
                                     LabelRecord.seq > since)
    if not include_gold:
        stmt = stmt.join(Query, Query.id == LabelRecord.query_id).where(Query.gold.is_(False))
    return list(session.execute(stmt.order_by(LabelRecord.seq).limit(limit)).scalars())


def get_label(session: Session, label_id: int, who: Principal) -> LabelRecord:
    row = session.get(LabelRecord, label_id)
    if row is None or (who.role in ("annotator", "oracle") and row.annotator_id != who.id):
        raise not_found(f"label {label_id}")  # nobody reads another annotator's answers
    if not who.may_see(row.experiment_id):
        raise not_found(f"label {label_id}")  # nor a label of an experiment out of its scope
    return row
