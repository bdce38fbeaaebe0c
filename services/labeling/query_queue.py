"""The queue of queries: creating them, leasing the next one to an annotator, releasing it."""

from __future__ import annotations

import random
from datetime import timedelta

import numpy as np
from sqlalchemy import and_, exists, func, or_, select, update
from sqlmodel import Session

from cbrlhf.labeling import schemas
from cbrlhf.labeling.errors import ServiceError
from cbrlhf.labeling.experiments import get_experiment
from cbrlhf.labeling.models import (
    Experiment,
    LabelRecord,
    Lease,
    Query,
    TrajectoryRecord,
    utcnow,
)
from cbrlhf.labeling.principal import Principal
from cbrlhf_core.config import TeacherConfig
from cbrlhf_core.data.trajectory import TrajectoryPair
from cbrlhf_core.feedback import SyntheticOracle
from cbrlhf_core.feedback.oracle import BatchReturns, trajectory_from_returns


def gold_answer(t0: TrajectoryRecord, t1: TrajectoryRecord) -> tuple:
    """The rational oracle's answer from the stored ground truth (per-step values if present)."""
    def as_traj(t: TrajectoryRecord):
        return trajectory_from_returns(t.rewards if t.rewards is not None else [t.reward_return],
                                       t.costs if t.costs is not None else [t.cost_return])

    pair = TrajectoryPair(as_traj(t0), as_traj(t1), t0.iteration, "gold")
    # a person shown two equally good clips should answer "equal": ties are equal here
    lab = SyntheticOracle(TeacherConfig(convention="absolute")).label_pair(
        pair, np.random.default_rng(0))
    return lab.y_r, lab.y_c, lab.z0, lab.z1


def batch_returns(session: Session, experiment_id: int, iteration: int) -> BatchReturns:
    """The mean plain reward and cost return of a clip of the iteration's query batch (gold
    pairs aside): what the B-Pref teachers' relative thresholds read. The trainer posts an
    iteration's queries in one request, so an oracle leasing any of them sees the whole batch,
    the same one the in-process oracle gets."""
    t0, t1 = TrajectoryRecord.__table__.alias(), TrajectoryRecord.__table__.alias()
    row = session.execute(
        select(func.avg((t0.c.reward_return + t1.c.reward_return) / 2),
               func.avg((t0.c.cost_return + t1.c.cost_return) / 2))
        .select_from(Query)
        .join(t0, t0.c.id == Query.traj0_id).join(t1, t1.c.id == Query.traj1_id)
        .where(Query.experiment_id == experiment_id, Query.iteration == iteration,
               Query.gold.is_(False))).one()
    return BatchReturns(float(row[0] or 0.0), float(row[1] or 0.0))


def create_queries(session: Session, batch: schemas.QueryBatch,
                   who: Principal | None = None) -> list[tuple[Query, bool]]:
    out = []
    experiments: dict[int, Experiment] = {}
    for q in batch.queries:
        exp = experiments.get(q.experiment_id) or get_experiment(session, q.experiment_id, who)
        experiments[q.experiment_id] = exp
        t0 = session.get(TrajectoryRecord, q.traj0_id)
        t1 = session.get(TrajectoryRecord, q.traj1_id)
        for tid, t in ((q.traj0_id, t0), (q.traj1_id, t1)):
            if t is None or t.experiment_id != q.experiment_id:
                raise ServiceError(422, f"query {q.pair_key!r}: trajectory {tid} is not a "
                                        f"trajectory of experiment {q.experiment_id}")
        if q.traj0_id == q.traj1_id:
            raise ServiceError(422, f"query {q.pair_key!r} compares trajectory {q.traj0_id} "
                                    f"with itself")
        wanted = q.labels_wanted or exp.labels_per_query
        old = session.execute(select(Query).where(Query.experiment_id == q.experiment_id,
                                               Query.pair_key == q.pair_key)).scalars().first()
        if old is not None:
            if (old.traj0_id, old.traj1_id, old.iteration, old.gold) != (
                    q.traj0_id, q.traj1_id, q.iteration, q.gold):
                raise ServiceError(409, f"query {q.pair_key!r} exists with other trajectories")
            out.append((old, False))
            continue
        gold = dict(zip(("gold_y_r", "gold_y_c", "gold_z0", "gold_z1"), gold_answer(t0, t1))) \
            if q.gold else {}
        row = Query(experiment_id=q.experiment_id, iteration=q.iteration, pair_key=q.pair_key,
                    traj0_id=q.traj0_id, traj1_id=q.traj1_id, labels_wanted=wanted,
                    policy_version=t0.policy_version, gold=q.gold, **gold)
        session.add(row)
        session.flush()
        out.append((row, True))
    session.commit()
    return out


def list_queries(session: Session, experiment_id: int, iteration: int | None,
                 status: str | None) -> list[Query]:
    stmt = select(Query).where(Query.experiment_id == experiment_id).order_by(Query.id)
    if iteration is not None:
        stmt = stmt.where(Query.iteration == iteration)
    if status is not None:
        stmt = stmt.where(Query.status == status)
    return list(session.execute(stmt).scalars())


def cancel_queries(session: Session, query_ids: list[int], keep_leased: bool = False,
                   keep_started: bool = False, who: Principal | None = None) -> list[int]:
    """Withdraw the pending queries among `query_ids`; with `keep_leased`, not one that
    someone holds a live lease on (they are labelling it now); with `keep_started`, not one
    with an answer in either. Decided under the row lock that a label takes, so no answer
    lands in between. Returns the ids among them that are withdrawn, by this call or an earlier
    one: a retried or repeated withdrawal (a restarted trainer's) gets the same answer. With
    `who` limited to experiments, a query of another experiment is one it does not know: left
    as it is, and not in the answer."""
    mine = [Query.id.in_(query_ids)]
    if who is not None and who.experiments is not None:
        mine.append(Query.experiment_id.in_(who.experiments))
    cond = [*mine, Query.status == "pending"]
    if keep_leased or keep_started:
        cond.append(_live_leases(Query.id, utcnow()) == 0)
    if keep_started:
        cond.append(Query.labels_done == 0)
    ids = list(session.execute(update(Query).where(*cond).values(status="cancelled")
                               .returning(Query.id)).scalars())
    if ids:
        session.execute(update(Lease).where(Lease.query_id.in_(ids), Lease.active)
                        .values(active=False))
    withdrawn = sorted(session.execute(select(Query.id).where(
        *mine, Query.status == "cancelled")).scalars())
    session.commit()
    return withdrawn


def _live_leases(query_id_col, now, exclude_annotator: int | None = None):
    cond = [Lease.query_id == query_id_col, Lease.active, Lease.expires_at > now]
    if exclude_annotator is not None:
        cond.append(Lease.annotator_id != exclude_annotator)
    return select(func.count()).where(*cond).scalar_subquery()


def next_query(session: Session, who: Principal, experiment_id: int | None,
               ttl_s: float) -> tuple[Query | None, Lease | None]:
    """Lease the next query to `who` (`lease_queries` of one)."""
    leased = lease_queries(session, who, experiment_id, ttl_s, 1)
    return leased[0] if leased else (None, None)


def lease_queries(session: Session, who: Principal, experiment_id: int | None, ttl_s: float,
                  count: int) -> list[tuple[Query, Lease]]:
    """Lease up to `count` queries to `who`, in one transaction: its own live leases first
    (renewed), then for each further one, at the experiment's gold rate, a gold pair it has
    not answered, else the oldest pending query that still has room (labels done + live
    leases < labels wanted) and that it neither answered nor holds."""
    now = utcnow()
    if experiment_id is not None:
        get_experiment(session, experiment_id, who)
        scope = [experiment_id]
    else:
        scope = None if who.experiments is None else sorted(who.experiments)

    def in_scope(stmt):
        return stmt if scope is None else stmt.where(Query.experiment_id.in_(scope))

    expires = now + timedelta(seconds=ttl_s)
    out: list[tuple[Query, Lease]] = []
    for lease, query in session.execute(in_scope(
            select(Lease, Query).join(Query, Query.id == Lease.query_id)
            .where(Lease.annotator_id == who.id, Lease.active, Lease.expires_at > now,
                   Query.status == "pending"))
            .order_by(Lease.id).limit(count)).all():
        lease.expires_at = expires
        session.add(lease)
        out.append((query, lease))

    answered = exists().where(LabelRecord.query_id == Query.id, LabelRecord.annotator_id == who.id)
    held = exists().where(Lease.query_id == Query.id, Lease.annotator_id == who.id, Lease.active,
                          Lease.expires_at > now)
    rate = 0.0
    if who.role == "annotator":
        rates = session.execute(in_scope(select(Experiment.id, Experiment.gold_rate)
                                      .join(Query, Query.experiment_id == Experiment.id))
                             .where(Experiment.gold_rate > 0).distinct()).all()
        rate = max((r.gold_rate for r in rates), default=0.0)
    while len(out) < count:
        query = None
        if rate > 0 and random.random() < rate:
            query = session.execute(in_scope(select(Query).where(
                Query.gold, Query.status == "pending", ~answered, ~held)).order_by(Query.id)
                .limit(1).with_for_update(skip_locked=True)).scalars().first()
        tried: list[int] = []
        while query is None and len(tried) < 50:
            candidate = session.execute(in_scope(select(Query).where(
                Query.gold.is_(False), Query.status == "pending", ~answered, ~held,
                Query.labels_done + _live_leases(Query.id, now) < Query.labels_wanted,
                Query.id.not_in(tried)))
                .order_by(Query.id).limit(1).with_for_update(skip_locked=True)).scalars().first()
            if candidate is None:
                break
            # On PostgreSQL the scan's snapshot may predate a lease committed just before the
            # row lock was granted; counted again now, under the lock, the count is current.
            live = session.execute(select(func.count()).where(
                Lease.query_id == candidate.id, Lease.active, Lease.expires_at > now)).scalar_one()
            if candidate.labels_done + live < candidate.labels_wanted:
                query = candidate
            else:
                tried.append(candidate.id)
        if query is None:
            break
        lease = Lease(query_id=query.id, annotator_id=who.id, expires_at=expires)
        session.add(lease)
        session.flush()  # the next scan counts this lease
        out.append((query, lease))
    if out:
        session.commit()
    else:
        session.rollback()
    return out


def iteration_remaining(session: Session, who: Principal, experiment_id: int | None) -> int:
    """Labels still wanted by the newest iteration (of the experiment, or of all in scope)."""
    stmt = select(Query.experiment_id, func.max(Query.iteration)).where(Query.gold.is_(False))
    if experiment_id is not None:
        stmt = stmt.where(Query.experiment_id == experiment_id)
    elif who.experiments is not None:
        stmt = stmt.where(Query.experiment_id.in_(who.experiments))
    newest = session.execute(stmt.group_by(Query.experiment_id)).all()
    if not newest:
        return 0
    cond = or_(*[and_(Query.experiment_id == e, Query.iteration == k) for e, k in newest])
    left = session.execute(select(func.sum(Query.labels_wanted - Query.labels_done))
                        .where(cond, Query.status == "pending", Query.gold.is_(False))).one()[0]
    return int(left or 0)


def release_lease(session: Session, who: Principal, query_id: int) -> bool:
    n = session.execute(update(Lease).where(Lease.query_id == query_id, Lease.annotator_id == who.id,
                                            Lease.active).values(active=False)).rowcount
    session.commit()
    return n > 0
