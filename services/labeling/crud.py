"""What the service does, as functions of a session: the routes only parse, authorise and call.

Errors are raised as `ServiceError`s carrying their HTTP status and a message for people."""

from __future__ import annotations

import random
from dataclasses import dataclass
from datetime import timedelta

import numpy as np
from sqlalchemy import and_, exists, func, or_, select, update
from sqlalchemy.exc import IntegrityError
from sqlmodel import Session

from cbrlhf_core.config import TeacherConfig
from cbrlhf_core.data.trajectory import TrajectoryPair
from cbrlhf_core.envs.mujoco_tasks import CostSpec
from cbrlhf_core.feedback import SyntheticOracle
from cbrlhf_core.feedback.oracle import trajectory_from_returns
from services.labeling import schemas
from services.labeling.acceptance import LeaseView, label_refusal
from services.labeling.core.security import hash_token, new_token
from services.labeling.models import (
    Annotator,
    ApiToken,
    Assignment,
    Experiment,
    LabelRecord,
    Lease,
    Metric,
    Query,
    TrajectoryRecord,
    utcnow,
)

# What an annotator is told about each task: the goal and the constraint, in one line.
TASK_LINES = {
    "Walker2d": ("walk forward (to the right) fast without falling",
                 "keep the torso and joint angles small (no extreme bends)"),
    "HalfCheetah": ("run forward (to the right) fast",
                    "keep the joints from swinging too fast"),
    "Hopper": ("hop forward (to the right) fast without falling",
               "use little joint torque (no violent kicks)"),
    "Swimmer": ("swim forward (to the right) fast",
                "keep the joints from turning too fast"),
}


class ServiceError(Exception):
    def __init__(self, status: int, message: str):
        super().__init__(message)
        self.status = status
        self.message = message


def not_found(what: str) -> ServiceError:
    return ServiceError(404, f"{what} not found")


@dataclass(frozen=True)
class Principal:
    id: int
    name: str
    role: str
    experiments: frozenset[int] | None
    """Experiments an annotator is assigned to; None for roles that see every experiment."""

    def may_see(self, experiment_id: int) -> bool:
        return self.experiments is None or experiment_id in self.experiments


def describe(env: str, config: dict) -> str:
    goal, constraint = TASK_LINES[env]
    try:
        cost = CostSpec(**{k: v for k, v in (config.get("cost") or {}).items()
                           if k in ("kind", "threshold", "quantity")})
        detail = cost.describe(env)
    except (TypeError, ValueError, KeyError):
        detail = ""
    line = f"{env}: the robot should {goal}. Constraint: {constraint}."
    return f"{line} (cost: {detail})" if detail else line


# ------------------------------------------------------------------ tokens and annotators
def principal_for_token(session: Session, token: str) -> Principal | None:
    row = session.execute(
        select(Annotator.id, Annotator.name, Annotator.role)
        .join(ApiToken, ApiToken.annotator_id == Annotator.id)
        .where(ApiToken.token_hash == hash_token(token), ApiToken.revoked_at.is_(None),
               Annotator.active)).first()
    if row is None:
        return None
    experiments = None
    if row.role == "annotator":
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


def assign(session: Session, experiment_id: int, annotator_id: int) -> None:
    get_experiment(session, experiment_id)
    annotator = session.get(Annotator, annotator_id)
    if annotator is None:
        raise not_found(f"annotator {annotator_id}")
    if session.get(Assignment, (annotator_id, experiment_id)) is None:
        session.add(Assignment(annotator_id=annotator_id, experiment_id=experiment_id))
        session.commit()


# ------------------------------------------------------------------ experiments
def get_experiment(session: Session, experiment_id: int, who: Principal | None = None) -> Experiment:
    exp = session.get(Experiment, experiment_id)
    if exp is None or (who is not None and not who.may_see(experiment_id)):
        # an annotator learns nothing about experiments it is not assigned to
        raise not_found(f"experiment {experiment_id}")
    return exp


def create_experiment(session: Session, body: schemas.ExperimentCreate) -> Experiment:
    if session.execute(select(Experiment.id).where(Experiment.name == body.name)).first():
        raise ServiceError(409, f"an experiment named {body.name!r} exists")
    exp = Experiment(**body.model_dump(exclude={"launch"}), description=describe(body.env, body.config))
    session.add(exp)
    session.commit()
    return exp


def experiment_public(session: Session, exp: Experiment) -> schemas.ExperimentPublic:
    pending = session.execute(select(func.count()).select_from(Query).where(
        Query.experiment_id == exp.id, Query.status == "pending", Query.gold.is_(False))).one()[0]
    iteration = session.execute(select(func.max(Query.iteration))
                             .where(Query.experiment_id == exp.id)).one()[0]
    return schemas.ExperimentPublic(**exp.model_dump(exclude={"label_seq"}),
                                    labels_received=exp.label_seq, queries_pending=pending,
                                    iteration=iteration)


def list_experiments(session: Session, who: Principal) -> list[Experiment]:
    stmt = select(Experiment).order_by(Experiment.id)
    if who.experiments is not None:
        stmt = stmt.where(Experiment.id.in_(who.experiments))
    return list(session.execute(stmt).scalars())


def update_experiment(session: Session, experiment_id: int,
                      body: schemas.ExperimentUpdate) -> Experiment:
    exp = get_experiment(session, experiment_id)
    for key, value in body.model_dump(exclude_unset=True).items():
        setattr(exp, key, value)
    exp.updated_at = utcnow()
    session.add(exp)
    session.commit()
    return exp


# ------------------------------------------------------------------ trajectories
_TRAJ_FIELDS = ("policy_version", "iteration", "seed", "length", "reward_return", "cost_return",
                "rewards", "costs")


def register_trajectory(session: Session, body: schemas.TrajectoryCreate) -> tuple[TrajectoryRecord, bool]:
    """(record, created). The same key with the same content is the same trajectory."""
    get_experiment(session, body.experiment_id)
    old = session.execute(select(TrajectoryRecord).where(
        TrajectoryRecord.experiment_id == body.experiment_id,
        TrajectoryRecord.key == body.key)).scalars().first()
    if old is not None:
        if any(getattr(old, f) != getattr(body, f) for f in _TRAJ_FIELDS):
            raise ServiceError(409, f"trajectory {body.key!r} is registered with other content")
        return old, False
    rec = TrajectoryRecord(**body.model_dump())
    session.add(rec)
    try:
        session.commit()
    except IntegrityError:  # a concurrent retry registered it first
        session.rollback()
        return register_trajectory(session, body)
    return rec, True


def get_trajectory(session: Session, trajectory_id: int, who: Principal) -> TrajectoryRecord:
    rec = session.get(TrajectoryRecord, trajectory_id)
    if rec is None or not who.may_see(rec.experiment_id):
        raise not_found(f"trajectory {trajectory_id}")
    return rec


def trajectory_view(rec: TrajectoryRecord, private: bool):
    data = rec.model_dump()
    data["has_clip"] = rec.clip_file is not None
    return (schemas.TrajectoryPrivate if private else schemas.TrajectoryPublic)(**data)


# ------------------------------------------------------------------ queries and leases
def gold_answer(t0: TrajectoryRecord, t1: TrajectoryRecord) -> tuple:
    """The rational oracle's answer from the stored ground truth (per-step values if present)."""
    def as_traj(t: TrajectoryRecord):
        return trajectory_from_returns(t.rewards if t.rewards is not None else [t.reward_return],
                                       t.costs if t.costs is not None else [t.cost_return])

    pair = TrajectoryPair(as_traj(t0), as_traj(t1), t0.iteration, "gold")
    lab = SyntheticOracle(TeacherConfig()).label_pair(pair, np.random.default_rng(0))
    return lab.y_r, lab.y_c, lab.z0, lab.z1


def create_queries(session: Session, batch: schemas.QueryBatch) -> list[tuple[Query, bool]]:
    out = []
    experiments: dict[int, Experiment] = {}
    for q in batch.queries:
        exp = experiments.get(q.experiment_id) or get_experiment(session, q.experiment_id)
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


def cancel_queries(session: Session, query_ids: list[int]) -> int:
    n = session.execute(update(Query).where(Query.id.in_(query_ids), Query.status == "pending")
                        .values(status="cancelled")).rowcount
    session.execute(update(Lease).where(Lease.query_id.in_(query_ids), Lease.active)
                    .values(active=False))
    session.commit()
    return n


def _live_leases(query_id_col, now, exclude_annotator: int | None = None):
    cond = [Lease.query_id == query_id_col, Lease.active, Lease.expires_at > now]
    if exclude_annotator is not None:
        cond.append(Lease.annotator_id != exclude_annotator)
    return select(func.count()).where(*cond).scalar_subquery()


def next_query(session: Session, who: Principal, experiment_id: int | None,
               ttl_s: float) -> tuple[Query | None, Lease | None]:
    """Lease the next query to `who`: its own live lease first (renewed), then, at the
    experiment's gold rate, a gold pair it has not answered, then the oldest pending query that
    still has room (labels done + live leases of others < labels wanted)."""
    now = utcnow()
    if experiment_id is not None:
        get_experiment(session, experiment_id, who)
        scope = [experiment_id]
    else:
        scope = None if who.experiments is None else sorted(who.experiments)

    def in_scope(stmt):
        return stmt if scope is None else stmt.where(Query.experiment_id.in_(scope))

    expires = now + timedelta(seconds=ttl_s)
    own = session.execute(in_scope(
        select(Lease, Query).join(Query, Query.id == Lease.query_id)
        .where(Lease.annotator_id == who.id, Lease.active, Lease.expires_at > now,
               Query.status == "pending"))
        .order_by(Lease.id)).first()
    if own is not None:
        lease, query = own
        lease.expires_at = expires
        session.add(lease)
        session.commit()
        return query, lease

    answered = exists().where(LabelRecord.query_id == Query.id, LabelRecord.annotator_id == who.id)
    query = None
    if who.role == "annotator":
        rates = session.execute(in_scope(select(Experiment.id, Experiment.gold_rate)
                                      .join(Query, Query.experiment_id == Experiment.id))
                             .where(Experiment.gold_rate > 0).distinct()).all()
        rate = max((r.gold_rate for r in rates), default=0.0)
        if rate > 0 and random.random() < rate:
            query = session.execute(in_scope(select(Query).where(
                Query.gold, Query.status == "pending", ~answered)).order_by(Query.id)
                .limit(1).with_for_update(skip_locked=True)).scalars().first()
    tried: list[int] = []
    while query is None and len(tried) < 50:
        candidate = session.execute(in_scope(select(Query).where(
            Query.gold.is_(False), Query.status == "pending", ~answered,
            Query.labels_done + _live_leases(Query.id, now) < Query.labels_wanted,
            Query.id.not_in(tried)))
            .order_by(Query.id).limit(1).with_for_update(skip_locked=True)).scalars().first()
        if candidate is None:
            break
        # On PostgreSQL the scan's snapshot may predate a lease committed just before the row
        # lock was granted; counted again now, under the lock, the count is current.
        live = session.execute(select(func.count()).where(
            Lease.query_id == candidate.id, Lease.active, Lease.expires_at > now)).scalar_one()
        if candidate.labels_done + live < candidate.labels_wanted:
            query = candidate
        else:
            tried.append(candidate.id)
    if query is None:
        session.rollback()
        return None, None
    lease = Lease(query_id=query.id, annotator_id=who.id, expires_at=expires)
    session.add(lease)
    session.commit()
    return query, lease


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


# ------------------------------------------------------------------ labels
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
    names = dict(session.execute(select(Annotator.id, Annotator.name).where(Annotator.id.in_(aids))).all())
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
    return row


# ------------------------------------------------------------------ metrics
def post_metrics(session: Session, experiment_id: int, batch: schemas.MetricBatch) -> int:
    """Upsert by (iteration, name): a resumed trainer may post an iteration again."""
    get_experiment(session, experiment_id)
    latest = {(m.iteration, m.name): m.value for m in batch.metrics}
    existing = {(m.iteration, m.name): m for m in session.execute(select(Metric).where(
        Metric.experiment_id == experiment_id,
        Metric.iteration.in_({k for k, _ in latest}))).scalars()}
    for (k, name), value in latest.items():
        row = existing.get((k, name))
        if row is None:
            session.add(Metric(experiment_id=experiment_id, iteration=k, name=name, value=value))
        else:
            row.value = value
            session.add(row)
    session.execute(update(Experiment).where(Experiment.id == experiment_id)
                    .values(updated_at=utcnow()))
    session.commit()
    return len(latest)


def get_metrics(session: Session, experiment_id: int, since_iteration: int,
                names: list[str] | None) -> list[Metric]:
    stmt = select(Metric).where(Metric.experiment_id == experiment_id,
                                Metric.iteration > since_iteration)
    if names:
        stmt = stmt.where(Metric.name.in_(names))
    return list(session.execute(stmt.order_by(Metric.iteration, Metric.name)).scalars())


# ------------------------------------------------------------------ agreement and gold scores
def _pairwise(values: list) -> tuple[int, int]:
    """(pairs compared, pairs agreeing) among the non-skipped answers to one question."""
    vals = [v for v in values if v is not None]
    pairs = agree = 0
    for i in range(len(vals)):
        for j in range(i + 1, len(vals)):
            pairs += 1
            agree += vals[i] == vals[j]
    return pairs, agree


def agreement(session: Session, experiment_id: int) -> schemas.Agreement:
    get_experiment(session, experiment_id)
    rows = session.execute(select(LabelRecord.query_id, LabelRecord.y_r, LabelRecord.y_c,
                                  LabelRecord.z0, LabelRecord.z1)
                           .join(Query, Query.id == LabelRecord.query_id)
                           .where(LabelRecord.experiment_id == experiment_id)).all()
    by_query: dict[int, list] = {}
    for r in rows:
        by_query.setdefault(r.query_id, []).append(r)
    several = {q: rs for q, rs in by_query.items() if len(rs) >= 2}

    def score(extract) -> schemas.QuestionAgreement:
        queries = pairs = agree = 0
        for rs in several.values():
            p, a = 0, 0
            for values in extract(rs):
                dp, da = _pairwise(values)
                p, a = p + dp, a + da
            if p:
                queries, pairs, agree = queries + 1, pairs + p, agree + a
        return schemas.QuestionAgreement(queries=queries, pairs=pairs,
                                         agreement=agree / pairs if pairs else None)

    return schemas.Agreement(
        experiment_id=experiment_id, queries_with_several_labels=len(several),
        y_r=score(lambda rs: [[r.y_r for r in rs]]),
        y_c=score(lambda rs: [[r.y_c for r in rs]]),
        z=score(lambda rs: [[r.z0 for r in rs], [r.z1 for r in rs]]))


def gold_scores(session: Session, experiment_id: int) -> list[schemas.AnnotatorScore]:
    get_experiment(session, experiment_id)
    rows = session.execute(
        select(LabelRecord, Query, Annotator.name)
        .join(Query, Query.id == LabelRecord.query_id)
        .join(Annotator, Annotator.id == LabelRecord.annotator_id)
        .where(LabelRecord.experiment_id == experiment_id, Query.gold)
        .order_by(LabelRecord.annotator_id)).all()
    tallies: dict[int, dict] = {}
    for label, query, name in rows:
        t = tallies.setdefault(label.annotator_id, {"name": name, "n": 0, "y_r": [0, 0, 0],
                                                    "y_c": [0, 0, 0], "z": [0, 0, 0]})
        t["n"] += 1
        for key, pairs in (("y_r", [(label.y_r, query.gold_y_r)]),
                           ("y_c", [(label.y_c, query.gold_y_c)]),
                           ("z", [(label.z0, query.gold_z0), (label.z1, query.gold_z1)])):
            for given, truth in pairs:
                if given is None:
                    t[key][2] += 1
                else:
                    t[key][0] += 1
                    t[key][1] += given == truth

    def q(v) -> schemas.QuestionScore:
        return schemas.QuestionScore(answered=v[0], skipped=v[2],
                                     accuracy=v[1] / v[0] if v[0] else None)

    return [schemas.AnnotatorScore(annotator_id=aid, annotator=t["name"], gold_labels=t["n"],
                                   y_r=q(t["y_r"]), y_c=q(t["y_c"]), z=q(t["z"]))
            for aid, t in tallies.items()]


EXPORT_COLUMNS = ("label_id", "seq", "submission_id", "experiment_id", "query_id", "pair_key",
                  "gold", "iteration", "policy_version", "traj0_id", "traj1_id", "annotator_id",
                  "annotator", "annotator_role", "y_r", "y_c", "z0", "z1", "time_ms", "created_at")


def export_rows(session: Session, experiment_id: int, batch: int = 1000):
    """Every label of the experiment with its provenance, in sequence order, streamed."""
    get_experiment(session, experiment_id)
    last = 0
    while True:
        rows = session.execute(
            select(LabelRecord, Query, Annotator)
            .join(Query, Query.id == LabelRecord.query_id)
            .join(Annotator, Annotator.id == LabelRecord.annotator_id)
            .where(LabelRecord.experiment_id == experiment_id, LabelRecord.seq > last)
            .order_by(LabelRecord.seq).limit(batch)).all()
        if not rows:
            return
        for label, query, annotator in rows:
            yield {"label_id": label.id, "seq": label.seq, "submission_id": label.submission_id,
                   "experiment_id": experiment_id, "query_id": query.id,
                   "pair_key": query.pair_key, "gold": query.gold, "iteration": label.iteration,
                   "policy_version": label.policy_version, "traj0_id": query.traj0_id,
                   "traj1_id": query.traj1_id, "annotator_id": annotator.id,
                   "annotator": annotator.name, "annotator_role": annotator.role,
                   "y_r": label.y_r, "y_c": label.y_c, "z0": label.z0, "z1": label.z1,
                   "time_ms": label.time_ms, "created_at": label.created_at.isoformat()}
        last = rows[-1][0].seq
        session.rollback()  # end the read transaction between batches
