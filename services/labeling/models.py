"""Database tables. The Alembic migrations in alembic/versions create exactly these (a test
compares them); change both together."""

from __future__ import annotations

from datetime import UTC, datetime

from sqlalchemy import JSON, Column, Index, UniqueConstraint
from sqlmodel import Field, SQLModel


def utcnow() -> datetime:
    return datetime.now(UTC)


class Experiment(SQLModel, table=True):
    id: int | None = Field(default=None, primary_key=True)
    name: str = Field(index=True, unique=True, max_length=100)
    env: str = Field(max_length=40)
    algorithm: str = Field(max_length=40)
    config: dict = Field(default_factory=dict, sa_column=Column(JSON, nullable=False))
    status: str = Field(default="created", max_length=20)
    error: str | None = Field(default=None, max_length=4000)
    job_id: str | None = Field(default=None, max_length=100)
    """The Ray job running it, when the service launched it."""
    description: str = Field(default="", max_length=1000)
    gold_rate: float = 0.0
    labels_per_query: int = 1
    label_seq: int = 0
    """Labels received so far; each label takes the next number, which is the trainers'
    cursor. Taking it locks this row, so labels commit in sequence order."""
    created_at: datetime = Field(default_factory=utcnow)
    updated_at: datetime = Field(default_factory=utcnow)


class Account(SQLModel, table=True):
    """Anyone or anything holding a token: people (role annotator), trainers, oracles, admins.
    Labels and leases name theirs as `annotator_id`: whoever answered, person or oracle."""

    id: int | None = Field(default=None, primary_key=True)
    name: str = Field(index=True, unique=True, max_length=100)
    role: str = Field(max_length=20)
    active: bool = True
    created_at: datetime = Field(default_factory=utcnow)


class ApiToken(SQLModel, table=True):
    __tablename__ = "api_token"

    id: int | None = Field(default=None, primary_key=True)
    account_id: int = Field(foreign_key="account.id", index=True)
    token_hash: str = Field(index=True, unique=True, max_length=64)
    prefix: str = Field(max_length=12)
    """The first characters, to tell tokens apart in listings without revealing them."""
    created_at: datetime = Field(default_factory=utcnow)
    revoked_at: datetime | None = None


class Assignment(SQLModel, table=True):
    """Which experiments an annotator may see and label, or a scoped trainer or oracle may
    see (a trainer or oracle with none sees every experiment)."""

    account_id: int = Field(foreign_key="account.id", primary_key=True)
    experiment_id: int = Field(foreign_key="experiment.id", primary_key=True)


class TrajectoryRecord(SQLModel, table=True):
    __tablename__ = "trajectory"
    __table_args__ = (UniqueConstraint("experiment_id", "key"),)

    id: int | None = Field(default=None, primary_key=True)
    experiment_id: int = Field(foreign_key="experiment.id", index=True)
    key: str = Field(max_length=200)
    """The client's name for it, unique per experiment: registering twice is a no-op."""
    policy_version: int
    iteration: int
    seed: int
    length: int
    reward_return: float
    cost_return: float
    rewards: list | None = Field(default=None, sa_column=Column(JSON))
    costs: list | None = Field(default=None, sa_column=Column(JSON))
    clip_file: str | None = Field(default=None, max_length=300)
    """Relative to the clip directory; always made by the server, never by a client."""
    clip_type: str | None = Field(default=None, max_length=40)
    clip_bytes: int | None = None
    created_at: datetime = Field(default_factory=utcnow)


class Query(SQLModel, table=True):
    __table_args__ = (UniqueConstraint("experiment_id", "pair_key"),
                      Index("ix_query_queue", "experiment_id", "status", "gold"))

    id: int | None = Field(default=None, primary_key=True)
    experiment_id: int = Field(foreign_key="experiment.id")
    iteration: int
    pair_key: str = Field(max_length=200)
    traj0_id: int = Field(foreign_key="trajectory.id")
    traj1_id: int = Field(foreign_key="trajectory.id")
    policy_version: int
    """The policy that produced the pair (copied onto each label as provenance)."""
    labels_wanted: int
    labels_done: int = 0
    status: str = Field(default="pending", max_length=20)
    gold: bool = False
    gold_y_r: float | None = None
    gold_y_c: float | None = None
    gold_z0: int | None = None
    gold_z1: int | None = None
    created_at: datetime = Field(default_factory=utcnow)


class Lease(SQLModel, table=True):
    __table_args__ = (Index("ix_lease_query_active", "query_id", "active"),)

    id: int | None = Field(default=None, primary_key=True)
    query_id: int = Field(foreign_key="query.id")
    annotator_id: int = Field(foreign_key="account.id", index=True)
    expires_at: datetime
    active: bool = True
    created_at: datetime = Field(default_factory=utcnow)


class LabelRecord(SQLModel, table=True):
    """One annotator's answers to one query, in the paper's encoding: y_r 0/1 (tau0/tau1
    better), y_c 1/0 (tau0/tau1 SAFER), 0.5 = equal, NULL = can't tell; z 1 = violates,
    -1 = does not, NULL = can't tell."""

    __tablename__ = "label"
    __table_args__ = (UniqueConstraint("query_id", "annotator_id"),
                      UniqueConstraint("experiment_id", "seq"))

    id: int | None = Field(default=None, primary_key=True)
    seq: int
    experiment_id: int = Field(foreign_key="experiment.id")
    query_id: int = Field(foreign_key="query.id", index=True)
    annotator_id: int = Field(foreign_key="account.id", index=True)
    submission_id: str = Field(unique=True, index=True, max_length=100)
    y_r: float | None = None
    y_c: float | None = None
    z0: int | None = None
    z1: int | None = None
    time_ms: int | None = None
    iteration: int
    policy_version: int
    created_at: datetime = Field(default_factory=utcnow)


class Metric(SQLModel, table=True):
    __table_args__ = (UniqueConstraint("experiment_id", "iteration", "name"),)

    id: int | None = Field(default=None, primary_key=True)
    experiment_id: int = Field(foreign_key="experiment.id", index=True)
    iteration: int
    name: str = Field(max_length=100)
    value: float
    created_at: datetime = Field(default_factory=utcnow)
