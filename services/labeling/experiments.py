"""Experiments and their trajectories (clips are stored by cbrlhf.labeling.clips)."""

from __future__ import annotations

import logging

from sqlalchemy import func, select
from sqlalchemy.exc import IntegrityError
from sqlmodel import Session

from cbrlhf.labeling import schemas
from cbrlhf.labeling.core.security import SCOPED_ROLES, scope_refusal
from cbrlhf.labeling.errors import ServiceError, not_found
from cbrlhf.labeling.models import (
    Account,
    Assignment,
    Experiment,
    Query,
    TrajectoryRecord,
    utcnow,
)
from cbrlhf.labeling.principal import Principal
from cbrlhf.labeling.task_text import describe

log = logging.getLogger("cbrlhf.labeling")


# ------------------------------------------------------------------ experiments
def get_experiment(session: Session, experiment_id: int, who: Principal | None = None) -> Experiment:
    exp = session.get(Experiment, experiment_id)
    if exp is None or (who is not None and not who.may_see(experiment_id)):
        # a scoped token learns nothing about experiments it is not assigned to
        raise not_found(f"experiment {experiment_id}")
    return exp


def check_scope(who: Principal, experiment_id: int) -> None:
    """404, as for an experiment that does not exist, unless `who` may see the experiment
    (no lookup: the principal carries its scope)."""
    if not who.may_see(experiment_id):
        raise not_found(f"experiment {experiment_id}")


def may_create(who: Principal) -> None:
    """A token limited to experiments makes none: it could not see what it made."""
    if who.experiments is not None:
        raise ServiceError(403, f"this {who.role} token is limited to experiments "
                                f"{sorted(who.experiments)}: it cannot create experiments")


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
    fields = exp.model_dump(exclude={"label_seq"})
    problem = schemas.json_problem(fields["config"])
    if problem is not None:  # a row stored before the bound: flag it, answer the rest
        log.warning("experiment %s: its stored config is %s; shown as unreadable", exp.id, problem)
        fields["config"] = {"unreadable": f"the stored configuration is {problem}"}
    return schemas.ExperimentPublic(**fields, labels_received=exp.label_seq,
                                    queries_pending=pending, iteration=iteration)


def list_experiments(session: Session, who: Principal) -> list[Experiment]:
    stmt = select(Experiment).order_by(Experiment.id)
    if who.experiments is not None:
        stmt = stmt.where(Experiment.id.in_(who.experiments))
    return list(session.execute(stmt).scalars())


def update_experiment(session: Session, experiment_id: int, body: schemas.ExperimentUpdate,
                      who: Principal | None = None) -> Experiment:
    exp = get_experiment(session, experiment_id, who)
    for key, value in body.model_dump(exclude_unset=True).items():
        setattr(exp, key, value)
    exp.updated_at = utcnow()
    session.add(exp)
    session.commit()
    return exp


# ------------------------------------------------------------------ trajectories
_TRAJ_FIELDS = ("policy_version", "iteration", "seed", "length", "reward_return", "cost_return",
                "rewards", "costs")


def register_trajectory(session: Session, body: schemas.TrajectoryCreate,
                        who: Principal | None = None) -> tuple[TrajectoryRecord, bool]:
    """(record, created). The same key with the same content is the same trajectory."""
    return register_trajectories(session, [body], who)[0]


def register_trajectories(session: Session, bodies: list[schemas.TrajectoryCreate],
                          who: Principal | None = None) -> list[tuple[TrajectoryRecord, bool]]:
    """(record, created) per body, in order, in one transaction: all are registered or none.
    A key already registered with the same content is that trajectory; with other content the
    batch is refused (409)."""
    for experiment_id in dict.fromkeys(b.experiment_id for b in bodies):
        get_experiment(session, experiment_id, who)
    out: list[tuple[TrajectoryRecord, bool]] = []
    made: dict[tuple[int, str], TrajectoryRecord] = {}  # a key twice in one batch is one row
    for body in bodies:
        old = made.get((body.experiment_id, body.key)) or session.execute(
            select(TrajectoryRecord).where(TrajectoryRecord.experiment_id == body.experiment_id,
                                           TrajectoryRecord.key == body.key)).scalars().first()
        if old is not None:
            if any(getattr(old, f) != getattr(body, f) for f in _TRAJ_FIELDS):
                session.rollback()
                raise ServiceError(409, f"trajectory {body.key!r} is registered with other "
                                        f"content")
            out.append((old, False))
            continue
        rec = TrajectoryRecord(**body.model_dump())
        session.add(rec)
        made[(body.experiment_id, body.key)] = rec
        out.append((rec, True))
    try:
        session.commit()
    except IntegrityError:  # a concurrent retry registered some of them first
        session.rollback()
        return register_trajectories(session, bodies, who)
    return out


def get_trajectory(session: Session, trajectory_id: int, who: Principal) -> TrajectoryRecord:
    rec = session.get(TrajectoryRecord, trajectory_id)
    if rec is None or not who.may_see(rec.experiment_id):
        raise not_found(f"trajectory {trajectory_id}")
    return rec


def trajectory_view(rec: TrajectoryRecord, private: bool):
    data = rec.model_dump()
    data["has_clip"] = rec.clip_file is not None
    return (schemas.TrajectoryPrivate if private else schemas.TrajectoryPublic)(**data)


def assign(session: Session, experiment_id: int, account_id: int) -> None:
    get_experiment(session, experiment_id)
    account = session.get(Account, account_id)
    if account is None:
        raise not_found(f"account {account_id}")
    if account.role not in SCOPED_ROLES:  # its role conflicts with a scope
        raise ServiceError(409, scope_refusal(account.role))
    if session.get(Assignment, (account_id, experiment_id)) is None:
        session.add(Assignment(account_id=account_id, experiment_id=experiment_id))
        session.commit()
