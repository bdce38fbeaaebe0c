"""The label-acceptance rule is written once (services/labeling/acceptance.py): both ways a label
is stored -- the ORM reference path and the group-commit fast path -- must give the same answer
in every state a query and its leases can be in, and the same as the rule itself."""

from __future__ import annotations

import itertools
from datetime import timedelta

import pytest
from sqlmodel import Session

from cbrlhf.labeling import db, labels, schemas
from cbrlhf.labeling.acceptance import LeaseView, label_refusal
from cbrlhf.labeling.errors import ServiceError
from cbrlhf.labeling.label_writer import LabelWriter, _Fallback, _Pending
from cbrlhf.labeling.models import (
    Account,
    Experiment,
    Lease,
    Query,
    TrajectoryRecord,
    utcnow,
)
from cbrlhf.labeling.principal import Principal

STATUSES = ("pending", "cancelled", "complete")
LEASES = (None, "live", "expired")
COUNTS = ((0, 1), (0, 2), (1, 2))  # (labels done, labels wanted)
CASES = list(itertools.product(STATUSES, (False, True), LEASES, LEASES, COUNTS))


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    engine = db.make_engine(f"sqlite:///{tmp_path_factory.mktemp('acc') / 'labels.db'}")
    db.upgrade(engine)
    with Session(engine) as s:
        exp = Experiment(name="parity", env="Swimmer", algorithm="cb-rlhf")
        me, other = Account(name="me", role="annotator"), Account(name="other", role="annotator")
        s.add_all([exp, me, other])
        s.commit()
        trajs = [TrajectoryRecord(experiment_id=exp.id, key=f"t{i}", policy_version=0,
                                  iteration=1, seed=i, length=5, reward_return=0.0,
                                  cost_return=0.0) for i in range(2)]
        s.add_all(trajs)
        s.commit()
        ids = exp.id, me.id, other.id, trajs[0].id, trajs[1].id
    yield engine, ids
    engine.dispose()


def make_query(engine, ids, case, tag: str) -> int:
    status, gold, mine, theirs, (done, wanted) = case
    exp_id, me, other, t0, t1 = ids
    now = utcnow()
    with Session(engine) as s:
        q = Query(experiment_id=exp_id, iteration=1, pair_key=f"{tag}-{CASES.index(case)}",
                  traj0_id=t0, traj1_id=t1, policy_version=0, labels_wanted=wanted,
                  labels_done=done, status=status, gold=gold)
        s.add(q)
        s.commit()
        for who, state in ((me, mine), (other, theirs)):
            if state is not None:
                ttl = timedelta(minutes=5) if state == "live" else timedelta(minutes=-5)
                s.add(Lease(query_id=q.id, annotator_id=who, expires_at=now + ttl))
        s.commit()
        return q.id


def body_for(query_id: int, tag: str) -> schemas.LabelCreate:
    return schemas.LabelCreate(submission_id=f"sub-{tag}-{query_id}", query_id=query_id,
                               y_r=1, y_c=0, z0=-1, z1=1, time_ms=100)


@pytest.mark.parametrize("case", CASES, ids=lambda c: "-".join(map(str, c)))
def test_reference_path_fast_path_and_rule_agree(store, case):
    engine, ids = store
    status, gold, mine, theirs, (done, wanted) = case
    me = Principal(ids[1], "me", "annotator", None)
    leases = [LeaseView(a, state == "live") for a, state in ((ids[2], theirs), (ids[1], mine))
              if state is not None]
    refusal = label_refusal(query_id=0, status=status, gold=gold, labels_done=done,
                            labels_wanted=wanted, annotator_id=me.id, leases=leases)

    # the reference: labels.submit_label through the ORM
    ref_qid = make_query(engine, ids, case, "ref")
    with Session(engine, expire_on_commit=False) as s:
        try:
            labels.submit_label(s, me, body_for(ref_qid, "ref"))
            reference = None
        except ServiceError as e:
            assert e.status == 409
            reference = e.message

    # the fast path: the writer's statements in one transaction
    qid = make_query(engine, ids, case, "fast")
    writer = LabelWriter(engine)
    [fast] = writer._write([_Pending(me, body_for(qid, "fast"), None, None)])
    writer._discard_connection()
    fast_accepts = not isinstance(fast, _Fallback)
    if fast_accepts:
        assert fast[1] is True and fast[0]["query_id"] == qid

    assert (reference is None) == (refusal is None) == fast_accepts
    if refusal is not None:  # the same words, with the query's own id
        assert reference == refusal.replace("query 0", f"query {ref_qid}")
