"""Asynchronous feedback over HTTP, on SQLite and PostgreSQL: the trainer-side source takes
queries without waiting, withdraws none that someone is labelling, reads no label twice across
a restart, and a trainer on it never waits for a slow annotator."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from cbrlhf.labeling.client import ApiError, LabelingClient
from cbrlhf.oracle import run_oracle
from cbrlhf.trainer.feedback import HttpFeedbackSource
from cbrlhf_core.config import preset
from cbrlhf_core.feedback import AsyncFeedbackSource
from cbrlhf_core.feedback.oracle import teacher_from_names
from cbrlhf_core.trainer import Trainer
from tests.services.conftest import ADMIN_TOKEN
from tests.services.test_oracle_e2e import random_pairs


def clients(url: str, name: str):
    admin = LabelingClient(url, ADMIN_TOKEN)
    exp = admin.create_experiment(name, "Swimmer", "cb-rlhf")["id"]
    trainer = LabelingClient(url, admin.create_account(f"{name}-trainer", "trainer")["token"])
    return admin, exp, trainer


def answer(client: LabelingClient, query_id: int):
    return client.submit_label(query_id, 1, 0, -1, 1)


def test_withdrawing_spares_the_query_someone_is_labelling(server):
    admin, exp, trainer = clients(server, "spare")
    source = HttpFeedbackSource(trainer, exp)
    assert isinstance(source, AsyncFeedbackSource)
    source.submit(random_pairs(5, 1, np.random.default_rng(0)), 1)
    assert source.pending() == [f"1-{i}" for i in range(5)]
    assert source.collect() == []  # nothing answered yet, and no waiting for it

    person = LabelingClient(server, admin.create_account("person", "annotator", [exp])["token"])
    leased = person.next_query(exp)["query"]  # the oldest: 1-0, now being watched
    assert leased["pair_key"] == "1-0"
    gone = source.withdraw(source.pending())
    assert gone == [f"1-{i}" for i in range(1, 5)] and source.pending() == ["1-0"]
    statuses = {q["pair_key"]: q["status"] for q in admin.queries(exp)}
    assert statuses == {"1-0": "pending", **{f"1-{i}": "cancelled" for i in range(1, 5)}}

    answer(person, leased["query_id"])  # the person's answer still counts
    got = source.collect()
    assert [lab.pair_key for lab in got] == ["1-0"] and source.pending() == []
    assert person.next_query(exp)["query"] is None  # the withdrawn ones are gone


def test_withdrawing_at_the_end_takes_leased_queries_too(server):
    admin, exp, trainer = clients(server, "end")
    source = HttpFeedbackSource(trainer, exp)
    source.submit(random_pairs(2, 3, np.random.default_rng(1)), 3)
    person = LabelingClient(server, admin.create_account("late", "annotator", [exp])["token"])
    leased = person.next_query(exp)["query"]
    assert sorted(source.withdraw(source.pending(), keep_started=False)) == ["3-0", "3-1"]
    with pytest.raises(ApiError) as refused:
        answer(person, leased["query_id"])
    assert refused.value.status == 409


def test_a_restarted_source_reads_no_label_twice_and_loses_none(server):
    admin, exp, trainer = clients(server, "restart")
    source = HttpFeedbackSource(trainer, exp, labels_per_query=2)
    source.submit(random_pairs(3, 1, np.random.default_rng(2)), 1)
    a = LabelingClient(server, admin.create_account("a", "annotator", [exp])["token"])
    b = LabelingClient(server, admin.create_account("b", "annotator", [exp])["token"])
    for _ in range(3):
        answer(a, a.next_query(exp)["query"]["query_id"])
    assert len(source.collect()) == 3 and len(source.pending()) == 3  # each wants 2
    saved = source.state_dict()
    answer(b, b.next_query(exp)["query"]["query_id"])
    assert len(source.collect()) == 1  # read, then the trainer dies before its checkpoint

    again = HttpFeedbackSource(trainer, exp, labels_per_query=2)
    again.load_state_dict(saved)
    again.submit(random_pairs(3, 1, np.random.default_rng(2)), 1)  # the retried iteration
    assert [q["pair_key"] for q in admin.queries(exp)] == ["1-0", "1-1", "1-2"]  # no new ones
    for _ in range(2):
        answer(b, b.next_query(exp)["query"]["query_id"])
    got = again.collect()
    assert len(got) == 3 and again.pending() == []  # b's 3 answers, the first one once
    assert sorted(lab.annotator for lab in got) == ["b", "b", "b"]


def test_a_trainer_on_async_feedback_never_waits_for_a_slow_annotator(server):
    admin, exp, trainer_client = clients(server, "slow")
    oracle = LabelingClient(server, admin.create_account("slow-oracle", "oracle")["token"])
    cfg = preset("test")
    cfg.total_steps = 4 * cfg.steps_per_iter
    cfg.feedback.pairs_per_iter = 4
    cfg.feedback.mode = "async"
    stop = threading.Event()
    worker = threading.Thread(target=run_oracle, daemon=True, kwargs=dict(
        client=oracle, teacher=teacher_from_names(["rational"]), poll_s=0.05, delay_s=0.5,
        experiment=exp, should_stop=stop.is_set))
    worker.start()
    source = HttpFeedbackSource(trainer_client, exp, timeout_s=600, poll_s=0.05)
    trainer = Trainer(cfg, source)
    try:
        history = trainer.run()
    finally:
        stop.set()
        worker.join(10)
        trainer.close()
    # some labels arrive, and the run never stops for them: waiting for what it asked would
    # have taken the annotator's 0.5 s per pair
    asked = sum(m["labels/asked"] for m in history)
    assert 1 <= history[-1]["labels/used"] <= asked
    assert sum(m["time/feedback_s"] for m in history) < 0.5 * asked
    assert all(m["labels/pending"] <= 4 for m in history) and history[-1]["labels/pending"] == 0
    rows = admin.queries(exp)
    done = [q for q in rows if q["status"] == "complete"]
    assert len(done) == history[-1]["labels/used"]
    assert {q["status"] for q in rows} <= {"complete", "cancelled"}  # nothing left waiting


def test_a_label_stored_between_collect_and_withdraw_is_read_not_lost(server):
    admin, exp, trainer = clients(server, "race")
    source = HttpFeedbackSource(trainer, exp, labels_per_query=2)
    source.submit(random_pairs(1, 1, np.random.default_rng(3)), 1)
    assert source.collect() == []
    person = LabelingClient(server, admin.create_account("quick", "annotator", [exp])["token"])
    answer(person, person.next_query(exp)["query"]["query_id"])  # 1 of 2, after the collect
    # the service sees the answer the source has not read yet: the query has been started
    assert source.withdraw(["1-0"]) == [] and source.pending() == ["1-0"]
    assert [lab.annotator for lab in source.collect()] == ["quick"]
    assert admin.queries(exp)[0]["status"] == "pending"


def test_withdrawing_everything_reads_what_came_before_and_counts_only_cancelled(server):
    admin, exp, trainer = clients(server, "final")
    source = HttpFeedbackSource(trainer, exp, labels_per_query=2)
    source.submit(random_pairs(3, 4, np.random.default_rng(4)), 4)
    assert source.collect() == []
    a = LabelingClient(server, admin.create_account("a-final", "annotator", [exp])["token"])
    b = LabelingClient(server, admin.create_account("b-final", "annotator", [exp])["token"])
    ids = {q["pair_key"]: q["id"] for q in admin.queries(exp)}
    for who, key in ((a, "4-0"), (a, "4-1"), (b, "4-1")):  # 4-0 half answered, 4-1 complete
        answer(who, ids[key])
    # the complete query is not withdrawn; the half answered one is, and its answer, stored
    # before the cancel, is still read, like the complete one's
    assert sorted(source.withdraw(source.pending(), keep_started=False)) == ["4-0", "4-2"]
    got = source.collect()
    assert sorted((lab.pair_key, lab.annotator) for lab in got) == [
        ("4-0", "a-final"), ("4-1", "a-final"), ("4-1", "b-final")]
    assert source.pending() == [] and source.collect() == []
    statuses = {q["pair_key"]: (q["status"], q["labels_done"]) for q in admin.queries(exp)}
    assert statuses == {"4-0": ("cancelled", 1), "4-1": ("complete", 2), "4-2": ("cancelled", 0)}


def test_a_repeated_withdrawal_gets_the_same_answer(server):
    _, exp, trainer = clients(server, "again")
    source = HttpFeedbackSource(trainer, exp)
    source.submit(random_pairs(2, 1, np.random.default_rng(5)), 1)
    saved = source.state_dict()
    assert sorted(source.withdraw(source.pending())) == ["1-0", "1-1"]
    # a trainer that died after that cancel repeats it from its checkpoint
    again = HttpFeedbackSource(trainer, exp)
    again.load_state_dict(saved)
    assert sorted(again.withdraw(again.pending())) == ["1-0", "1-1"]
    assert again.pending() == [] and again.collect() == []
