"""What is computed from stored labels and metrics: metric series, agreement between
annotators, gold scores, exports."""

from __future__ import annotations

from sqlalchemy import select, update
from sqlmodel import Session

from cbrlhf.labeling import schemas
from cbrlhf.labeling.experiments import get_experiment
from cbrlhf.labeling.models import (
    Account,
    Experiment,
    LabelRecord,
    Metric,
    Query,
    utcnow,
)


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
    rows = session.execute(select(LabelRecord.query_id, Query.iteration, LabelRecord.y_r,
                                  LabelRecord.y_c, LabelRecord.z0, LabelRecord.z1)
                           .join(Query, Query.id == LabelRecord.query_id)
                           .where(LabelRecord.experiment_id == experiment_id)).all()
    by_query: dict[int, list] = {}
    for r in rows:
        by_query.setdefault(r.query_id, []).append(r)
    several = {q: rs for q, rs in by_query.items() if len(rs) >= 2}
    questions = {"y_r": lambda rs: [[r.y_r for r in rs]],
                 "y_c": lambda rs: [[r.y_c for r in rs]],
                 "z": lambda rs: [[r.z0 for r in rs], [r.z1 for r in rs]]}

    def score(extract, groups) -> schemas.QuestionAgreement:
        queries = pairs = agree = 0
        for rs in groups:
            p, a = 0, 0
            for values in extract(rs):
                dp, da = _pairwise(values)
                p, a = p + dp, a + da
            if p:
                queries, pairs, agree = queries + 1, pairs + p, agree + a
        return schemas.QuestionAgreement(queries=queries, pairs=pairs,
                                         agreement=agree / pairs if pairs else None)

    by_iteration: dict[int, list] = {}
    for rs in several.values():
        by_iteration.setdefault(rs[0].iteration, []).append(rs)
    return schemas.Agreement(
        experiment_id=experiment_id, queries_with_several_labels=len(several),
        by_iteration=[schemas.IterationAgreement(
            iteration=k, queries=len(groups),
            **{q: score(extract, groups).agreement for q, extract in questions.items()})
            for k, groups in sorted(by_iteration.items())],
        **{q: score(extract, several.values()) for q, extract in questions.items()})


def gold_scores(session: Session, experiment_id: int) -> list[schemas.AnnotatorScore]:
    get_experiment(session, experiment_id)
    rows = session.execute(
        select(LabelRecord, Query, Account.name)
        .join(Query, Query.id == LabelRecord.query_id)
        .join(Account, Account.id == LabelRecord.annotator_id)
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


_FORMULA_START = ("=", "+", "-", "@", "\t", "\r")


def csv_safe(row: dict) -> dict:
    """`row` for a CSV file that people open in a spreadsheet: a text cell that starts like a
    formula (=, +, -, @, tab, carriage return) gets a leading `'`, as OWASP recommends, so
    that it is shown, not run. Numbers (a z of -1) are left as they are."""
    return {k: "'" + v if isinstance(v, str) and v.startswith(_FORMULA_START) else v
            for k, v in row.items()}


def export_rows(session: Session, experiment_id: int, batch: int = 1000):
    """Every label of the experiment with its provenance, in sequence order, streamed a page at
    a time. Each page is read in a transaction of its own that ends before any of it is
    yielded: the consumer writes to a client that may read slowly or not at all, and no
    transaction (on SQLite: the process-wide writer lock) may wait on a client."""
    get_experiment(session, experiment_id)
    session.rollback()
    last = 0
    while True:
        rows = session.execute(
            select(LabelRecord, Query, Account)
            .join(Query, Query.id == LabelRecord.query_id)
            .join(Account, Account.id == LabelRecord.annotator_id)
            .where(LabelRecord.experiment_id == experiment_id, LabelRecord.seq > last)
            .order_by(LabelRecord.seq).limit(batch)).all()
        page = [{"label_id": label.id, "seq": label.seq, "submission_id": label.submission_id,
                 "experiment_id": experiment_id, "query_id": query.id,
                 "pair_key": query.pair_key, "gold": query.gold, "iteration": label.iteration,
                 "policy_version": label.policy_version, "traj0_id": query.traj0_id,
                 "traj1_id": query.traj1_id, "annotator_id": annotator.id,
                 "annotator": annotator.name, "annotator_role": annotator.role,
                 "y_r": label.y_r, "y_c": label.y_c, "z0": label.z0, "z1": label.z1,
                 "time_ms": label.time_ms, "created_at": label.created_at.isoformat()}
                for label, query, annotator in rows]
        session.rollback()  # the page is in memory: end its transaction before the client waits
        if not page:
            return
        yield from page
        last = page[-1]["seq"]
