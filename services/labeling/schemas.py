"""What the REST API accepts and returns. Requests forbid unknown fields and every answer field
must be sent explicitly (null = can't tell), so a typo is a 422 rather than a silent default."""

from __future__ import annotations

import dataclasses
import json
import math
import typing
from datetime import datetime
from typing import Annotated, Literal

from pydantic import AfterValidator, BaseModel, ConfigDict, Field, field_validator, model_validator

from cbrlhf.labeling.core.security import ROLES, SCOPED_ROLES, scope_refusal
from cbrlhf.run_options import ExperimentOptions, PipelineOptions, one_of
from cbrlhf_core.algorithms import ALGORITHMS
from cbrlhf_core.config import ConfigError, ExperimentConfig
from cbrlhf_core.config import _coerce as _coerce_setting
from cbrlhf_core.envs.mujoco_tasks import TASKS

Name = Annotated[str, Field(min_length=1, max_length=100, pattern=r"^[A-Za-z0-9][A-Za-z0-9_.:@ -]*$")]
Key = Annotated[str, Field(min_length=1, max_length=200, pattern=r"^[A-Za-z0-9_.:/-]+$")]
BigInt = Annotated[int, Field(ge=-(2**62), le=2**62)]
Count = Annotated[int, Field(ge=0, le=2**31 - 1)]
Finite = Annotated[float, Field(allow_inf_nan=False, ge=-1e300, le=1e300)]

# A free-form JSON field is stored as given and read back by every list of its table: bounded
# in depth and size before anything is written, so a stored row can always be answered with.
JSON_MAX_DEPTH = 32
LEASE_BATCH_MAX = 100
"""Queries one `POST /queries/lease` hands out at most."""
JSON_MAX_BYTES = 256 * 1024


def json_problem(value) -> str | None:
    """Why `value` cannot be a stored free-form field (too deep, too large, not JSON), or None.
    The depth is walked without recursion, so the check itself cannot overflow; the size is
    that of the stored text."""
    stack = [(value, 1)]
    while stack:
        item, depth = stack.pop()
        if depth > JSON_MAX_DEPTH:
            return f"nested deeper than {JSON_MAX_DEPTH} levels"
        if isinstance(item, dict):
            stack.extend((v, depth + 1) for v in item.values())
        elif isinstance(item, list):
            stack.extend((v, depth + 1) for v in item)
    try:
        size = len(json.dumps(value, allow_nan=False).encode())
    except (TypeError, ValueError) as exc:
        return f"not storable as JSON ({exc})"
    return f"larger than {JSON_MAX_BYTES // 1024} KiB" if size > JSON_MAX_BYTES else None


def _bounded_json(value: dict) -> dict:
    problem = json_problem(value)
    if problem is not None:
        raise ValueError(f"the object is {problem}")
    return value


FreeJson = Annotated[dict, AfterValidator(_bounded_json)]


def config_problem(config: dict) -> str | None:
    """Why an experiment's `config` has a known setting of the wrong type, naming it, or None.
    The settings of cbrlhf_core.config.ExperimentConfig are checked with the rules `cbrlhf run`
    reads them by: each section (cost, sac, lagrange, ...) is an object or null, and each
    known setting in it has its declared type. Other keys are free-form and stored as given."""
    stack = [(ExperimentConfig(), config, "")]
    while stack:
        defaults, data, prefix = stack.pop()
        hints = typing.get_type_hints(type(defaults))
        for f in dataclasses.fields(defaults):
            if f.name not in data:
                continue
            value, name = data[f.name], f"{prefix}{f.name}"
            current = getattr(defaults, f.name)
            if dataclasses.is_dataclass(current):
                if value is None:
                    continue
                if not isinstance(value, dict):
                    return (f"{name} is a section of the configuration: an object of its "
                            f"settings (or null), not {type(value).__name__} {_short(value)}")
                stack.append((current, value, f"{name}."))
                continue
            if isinstance(value, dict | list) and typing.get_origin(hints[f.name]) is not tuple:
                return f"{name} expects {_kind(hints[f.name])}, not {type(value).__name__}"
            try:
                _coerce_setting(value, hints[f.name], name)
            except ConfigError as exc:
                return str(exc)
    return None


def _short(value) -> str:
    text = ascii(value)
    return text if len(text) <= 40 else text[:37] + "..."


def _kind(hint) -> str:
    return getattr(hint, "__name__", None) or str(hint)


def _typed_config(value: dict) -> dict:
    problem = config_problem(value)
    if problem is not None:
        raise ValueError(problem)
    return value


# ------------------------------------------------------------------ text that can be stored
def _text_problem(text: str) -> str | None:
    """Why `text` cannot be stored and served back on SQLite and PostgreSQL, or None: a lone
    surrogate has no UTF-8 form (every later read of the row would fail to encode it), and
    PostgreSQL's text and JSON types refuse a NUL character."""
    if "\x00" in text:
        return "a NUL character (U+0000), which cannot be stored"
    try:
        text.encode("utf-8")
    except UnicodeEncodeError as exc:
        return (f"a lone surrogate (U+{ord(text[exc.start]):04X}), which has no UTF-8 form "
                f"and cannot be stored")
    return None


def _where(path: tuple) -> str:
    out = ""
    for step in path:
        if isinstance(step, int):
            out += f"[{step}]"
        elif isinstance(step, str) and step.isidentifier() and step.isascii():
            out += f".{step}" if out else step
        else:
            out += f"[{ascii(step)}]"
    return out or "the body"


def unstorable_text(value) -> str | None:
    """Where in `value` (a request's raw input: JSON objects, arrays, text, numbers) there is
    text that cannot be stored, and why; None when there is none. Keys count as text. The
    walk needs no recursion, so a deep value cannot overflow it; the message quotes no such
    text itself (it could not be sent back either)."""
    stack = [(value, ())]
    while stack:
        item, path = stack.pop()
        kind = type(item)
        if kind is str:
            problem = _text_problem(item)
            if problem is not None:
                return f"{_where(path)} contains {problem}"
        elif kind is dict:
            for key, v in item.items():
                if type(key) is str:
                    problem = _text_problem(key)
                    if problem is not None:
                        return f"{_where(path)} has a key that contains {problem}"
                if type(v) not in _PLAIN:
                    stack.append((v, (*path, key)))
        elif kind is list or kind is tuple:
            stack.extend((v, (*path, i)) for i, v in enumerate(item) if type(v) not in _PLAIN)
        elif isinstance(item, BaseModel):
            stack.append((dict(item), path))
    return None


_PLAIN = (int, float, bool, type(None))


class Request(BaseModel):
    """Every request body. Its raw input is checked for text that cannot be stored before any
    other validator sees it: one check for the whole class, on every write route, so nothing
    of such a request is written (and no error message echoes the text)."""

    model_config = ConfigDict(extra="forbid")

    @model_validator(mode="before")
    @classmethod
    def _storable_text(cls, data):
        if isinstance(data, dict):
            problem = unstorable_text(data)
            if problem is not None:
                raise ValueError(problem)
        return data


def storable(text: str | None) -> str | None:
    """`text` (from outside: a job server's message) with what cannot be stored replaced."""
    if text is None or _text_problem(text) is None:
        return text
    return text.replace("\x00", "\ufffd").encode("utf-8", "replace").decode("utf-8")


class Status(BaseModel):
    status: str


class ErrorBody(BaseModel):
    """Every error answer: what went wrong, in words."""

    detail: str


class ValidationIssue(BaseModel):
    loc: list[str | int]
    msg: str
    type: str


class ValidationErrorBody(BaseModel):
    """A request that does not match its schema: one sentence, and each issue by location."""

    detail: str
    errors: list[ValidationIssue]


def _error(description: str, model: type[BaseModel] = ErrorBody) -> dict:
    return {"model": model, "description": description}


# Documented on every operation of the API, so that clients (and schema-driven tests) know
# the shape of each error answer.
ERROR_RESPONSES = {
    400: _error("The body could not be parsed (malformed JSON or multipart data)."),
    401: _error("No token, or a token that is unknown or revoked."),
    403: _error("The token's role may not do this."),
    404: _error("No such object, or one this token may not see."),
    408: _error("The body did not arrive in time (between two reads, or in all)."),
    409: _error("Conflicts with the stored state (the message says which)."),
    413: _error("The upload is larger than the service accepts, or a body was sent where "
                "none is taken."),
    415: _error("The upload is not an MP4 or WebM video."),
    422: _error("The request does not match its schema.", ValidationErrorBody),
    429: _error("Too many failed authentications from this address; retry after the "
                "Retry-After header's seconds."),
    431: _error("The request head (line and headers) is larger than the service reads."),
    502: _error("A service this one depends on (the Ray job server) did not answer."),
    503: _error("The database or the clip storage is unavailable; retry shortly."),
    507: _error("No space left on the clip storage."),
}


# ------------------------------------------------------------------ experiments
class Launch(ExperimentOptions, PipelineOptions):
    """Run the experiment on the configured Ray cluster (`cbrlhf run` as a Ray job): the
    experiment's options and how the run uses the cluster (cbrlhf.run_options)."""

    def to_args(self) -> list[str]:
        return ExperimentOptions.to_args(self) + PipelineOptions.to_args(self)


class ExperimentCreate(Request):
    name: Name
    env: str = Field(description=f"One of {', '.join(TASKS)}.")
    algorithm: str = Field(description=f"One of {', '.join(ALGORITHMS)}.")
    config: Annotated[FreeJson, AfterValidator(_typed_config)] = Field(
        default_factory=dict,
        description="The experiment's full configuration (at most "
                    f"{JSON_MAX_DEPTH} levels deep, {JSON_MAX_BYTES // 1024} KiB). Its known "
                    "sections (cost, sac, ...) must be objects and their known settings of "
                    "their declared types; other keys are stored as given.")
    gold_rate: float = Field(0.0, ge=0.0, le=1.0,
                             description="Share of an annotator's queries drawn from gold pairs.")
    labels_per_query: int = Field(1, ge=1, le=100)
    launch: Launch | None = Field(None, description="Also start it on the Ray cluster the "
                                                    "service is configured with.")

    _known_env = field_validator("env")(one_of("env", TASKS))
    _known_algorithm = field_validator("algorithm")(one_of("algorithm", ALGORITHMS))


class ExperimentUpdate(Request):
    status: Literal["created", "pending", "running", "finished", "failed"] | None = None
    error: str | None = Field(None, max_length=4000)
    gold_rate: float | None = Field(None, ge=0.0, le=1.0)

    @model_validator(mode="after")
    def _no_null_for_required(self):
        for name in ("status", "gold_rate"):  # an experiment always has these: leave out, or set
            if name in self.model_fields_set and getattr(self, name) is None:
                raise ValueError(f"{name} may be left out but not set to null")
        return self


class ExperimentPublic(BaseModel):
    id: int
    name: str
    env: str
    algorithm: str
    config: dict
    status: str
    error: str | None
    description: str
    gold_rate: float
    labels_per_query: int
    labels_received: int
    queries_pending: int = 0
    iteration: int | None = None
    job_id: str | None = None
    created_at: datetime
    updated_at: datetime


# ------------------------------------------------------------------ annotators and tokens
class AccountCreate(Request):
    name: Name
    role: Literal["admin", "trainer", "annotator", "oracle"] = Field(
        description=f"One of {', '.join(ROLES)}.")
    experiments: list[BigInt] = Field(default_factory=list, max_length=1000,
                                      description="The experiments this account's tokens may "
                                                  "see: an annotator's to label; a trainer's "
                                                  "or oracle's, or none for every experiment. "
                                                  "An admin takes none.")

    @model_validator(mode="after")
    def _scope_only_for_scoped_roles(self):
        if self.experiments and self.role not in SCOPED_ROLES:
            raise ValueError(scope_refusal(self.role))
        return self


class AccountPublic(BaseModel):
    id: int
    name: str
    role: str
    active: bool
    experiments: list[int] = []
    token_prefixes: list[str] = []
    created_at: datetime


class AccountWithToken(AccountPublic):
    token: str = Field(description="Shown once; only its hash is stored.")


class Assign(Request):
    account_id: BigInt = Field(description="An account of role annotator, trainer or oracle "
                                           "(a trainer's or oracle's first assignment limits "
                                           "it to its assignments).")


class Me(BaseModel):
    id: int
    name: str
    role: str
    experiments: list[int] | None = Field(description="null: every experiment.")


# ------------------------------------------------------------------ trajectories
class TrajectoryCreate(Request):
    experiment_id: BigInt
    key: Key
    policy_version: Count
    iteration: Count
    seed: BigInt
    length: int = Field(ge=1, le=100_000)
    reward_return: Finite
    cost_return: Finite
    rewards: list[Finite] | None = Field(None, max_length=100_000,
                                         description="Ground-truth reward per step (oracle only).")
    costs: list[Finite] | None = Field(None, max_length=100_000)

    @model_validator(mode="after")
    def _lengths(self) -> TrajectoryCreate:
        for name in ("rewards", "costs"):
            v = getattr(self, name)
            if v is not None and len(v) != self.length:
                raise ValueError(f"{name} has {len(v)} values but length is {self.length}")
        if (self.rewards is None) != (self.costs is None):
            raise ValueError("send both rewards and costs per step, or neither")
        return self


class TrajectoryPublic(BaseModel):
    """What annotators may see: no ground truth."""

    id: int
    experiment_id: int
    key: str
    policy_version: int
    iteration: int
    length: int
    has_clip: bool


class TrajectoryBatch(Request):
    trajectories: list[TrajectoryCreate] = Field(min_length=1, max_length=1000)


class TrajectoryPrivate(TrajectoryPublic):
    seed: int
    reward_return: float
    cost_return: float
    rewards: list[float] | None
    costs: list[float] | None
    clip_bytes: int | None


# ------------------------------------------------------------------ queries
class QueryCreate(Request):
    experiment_id: BigInt
    iteration: Count
    pair_key: Key = Field(description="The client's pair id, unique per experiment.")
    traj0_id: BigInt
    traj1_id: BigInt
    labels_wanted: int | None = Field(None, ge=1, le=100,
                                      description="Default: the experiment's labels_per_query.")
    gold: bool = Field(False, description="A gold pair: its answer is computed from the ground "
                                          "truth and used to score annotators.")


class QueryBatch(Request):
    queries: list[QueryCreate] = Field(min_length=1, max_length=1000)


class QueryPublic(BaseModel):
    id: int
    experiment_id: int
    iteration: int
    pair_key: str
    traj0_id: int
    traj1_id: int
    labels_wanted: int
    labels_done: int
    status: str
    gold: bool


class QueryCancel(Request):
    query_ids: list[BigInt] = Field(min_length=1, max_length=10_000)
    keep_leased: bool = Field(False, description="Leave the queries someone holds a live "
                                                 "lease on (is labelling now).")
    keep_started: bool = Field(False, description="Leave the queries someone has started: a "
                                                  "live lease on them, or an answer in.")


class Cancelled(Status):
    cancelled: list[int] = Field(description="The queries among these that are withdrawn, by "
                                             "this call or an earlier one (pending ones only "
                                             "are withdrawn; a complete one never is).")


class Clip(BaseModel):
    trajectory_id: int
    url: str | None = Field(description="Signed, short-lived; null while the clip is not uploaded.")
    length: int


class GroundTruth(BaseModel):
    reward_return: float
    cost_return: float
    rewards: list[float] | None
    costs: list[float] | None


class BatchTruth(BaseModel):
    mean_reward_return: float = Field(description="Mean ground-truth reward return of a clip "
                                                  "of this query's iteration (gold aside).")
    mean_cost_return: float


class LeasedQuery(BaseModel):
    query_id: int
    experiment_id: int
    iteration: int
    pair_key: str
    lease_expires_at: datetime
    lease_ttl_s: float
    description: str
    clips: list[Clip]
    ground_truth: list[GroundTruth] | None = Field(
        None, description="Oracle and admin tokens only.")
    batch_truth: BatchTruth | None = Field(
        None, description="Oracle and admin tokens only: what relative teacher thresholds read.")


class NextQuery(BaseModel):
    query: LeasedQuery | None
    iteration_remaining: int = Field(description="Labels the newest iteration still needs.")
    retry_after_s: float = Field(description="When nothing is pending: ask again after this.")


class LeaseRequest(Request):
    experiment: int | None = Field(None, ge=0, le=2**62,
                                   description="Only this experiment's queries.")
    count: int = Field(ge=1, le=LEASE_BATCH_MAX, description="Queries to lease at most.")


class LeasedQueries(BaseModel):
    queries: list[LeasedQuery]
    iteration_remaining: int = Field(description="Labels the newest iteration still needs.")
    retry_after_s: float = Field(description="When nothing is pending: ask again after this.")


# ------------------------------------------------------------------ labels
def _answer(name: str, meaning: str):
    def check(v: float | None) -> float | None:
        if v is not None and (not math.isfinite(v) or v not in (0, 0.5, 1)):
            raise ValueError(f"{name} must be {meaning}, 0.5 (equally) or null (can't tell); got {v}")
        return v
    return check


def _violation(name: str):
    def check(v: int | None) -> int | None:
        if v is not None and v not in (1, -1):
            raise ValueError(f"{name} must be 1 (violates), -1 (does not) or null (can't tell); "
                             f"got {v}")
        return v
    return check


# The paper's encoding, written once for what comes in and what goes out. The types differ on
# purpose: a preference is the probability that one clip wins (0, 0.5 or 1: a number), a
# violation answer is a sign (1 or -1: an integer); null is "can't tell" for both.
# Strict: a JSON number (or null) and nothing coerced into one -- "1", " 1 " and true are
# refused for a preference, and "-1", 1.0 and true for a violation answer.
RewardAnswer = Annotated[float | None, Field(
    strict=True,
    description="0: clip 0 does the task better, 1: clip 1, 0.5: equally, null: can't tell. "
                "A JSON number: text and booleans are refused.")]
CostAnswer = Annotated[float | None, Field(
    strict=True,
    description="1: clip 0 respects the constraint better (safer), 0: clip 1, 0.5: equally, "
                "null: can't tell. A JSON number: text and booleans are refused.")]
Violation0 = Annotated[int | None, Field(
    strict=True,
    description="Clip 0 violates the constraint: 1 yes, -1 no, null: can't tell. A JSON "
                "integer: 1.0, text and booleans are refused.")]
Violation1 = Annotated[int | None, Field(
    strict=True,
    description="Clip 1 violates the constraint: 1 yes, -1 no, null: can't tell. A JSON "
                "integer: 1.0, text and booleans are refused.")]


class LabelCreate(Request):
    submission_id: str = Field(min_length=8, max_length=100, pattern=r"^[A-Za-z0-9_.:-]+$",
                               description="Client-made; a retry with the same id is a no-op.")
    query_id: BigInt
    y_r: RewardAnswer
    y_c: CostAnswer
    z0: Violation0
    z1: Violation1
    time_ms: int | None = Field(None, ge=0, le=86_400_000, description="Time to answer.")

    _y_r = field_validator("y_r")(_answer("y_r", "0 (clip 0 better), 1 (clip 1 better)"))
    _y_c = field_validator("y_c")(_answer("y_c", "1 (clip 0 safer), 0 (clip 1 safer)"))
    _z0 = field_validator("z0")(_violation("z0"))
    _z1 = field_validator("z1")(_violation("z1"))


class LabelPublic(BaseModel):
    id: int
    seq: int
    submission_id: str
    experiment_id: int
    query_id: int
    pair_key: str
    annotator_id: int
    annotator: str
    y_r: RewardAnswer
    y_c: CostAnswer
    z0: Violation0
    z1: Violation1
    time_ms: int | None
    iteration: int
    policy_version: int
    gold: bool
    created_at: datetime


class LabelPage(BaseModel):
    labels: list[LabelPublic]
    cursor: int = Field(description="Pass as `since` to get the labels after these.")


# ------------------------------------------------------------------ metrics and statistics
class MetricIn(Request):
    iteration: Count
    name: Annotated[str, Field(min_length=1, max_length=100, pattern=r"^[A-Za-z0-9_./:-]+$")]
    value: Finite


class MetricBatch(Request):
    metrics: list[MetricIn] = Field(min_length=1, max_length=10_000)


class MetricPublic(BaseModel):
    iteration: int
    name: str
    value: float


class QuestionAgreement(BaseModel):
    queries: int = Field(description="Queries with at least two answers to this question.")
    pairs: int = Field(description="Pairs of answers compared.")
    agreement: float | None = Field(description="Share of those pairs that agree.")


class IterationAgreement(BaseModel):
    iteration: int
    queries: int = Field(description="Queries of this iteration with at least two labels.")
    y_r: float | None = Field(description="Share of pairs of answers that agree (null: none).")
    y_c: float | None
    z: float | None


class Agreement(BaseModel):
    experiment_id: int
    queries_with_several_labels: int
    by_iteration: list[IterationAgreement] = Field(
        default_factory=list, description="The same, for the queries of each outer iteration.")
    y_r: QuestionAgreement
    y_c: QuestionAgreement
    z: QuestionAgreement


class QuestionScore(BaseModel):
    answered: int = Field(description="Gold answers given (can't tell excluded).")
    skipped: int
    accuracy: float | None


class AnnotatorScore(BaseModel):
    annotator_id: int
    annotator: str
    gold_labels: int
    y_r: QuestionScore
    y_c: QuestionScore
    z: QuestionScore
