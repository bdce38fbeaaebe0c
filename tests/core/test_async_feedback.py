"""Asynchronous feedback in the trainer (feedback.mode "async"): the queue's bound, the
staleness rule of the score terms, withdrawal of stale queries, and exact resume, against a
source whose annotators answer a fixed number of iterations late."""

import pytest
import torch

from cbrlhf_core.config import ConfigError, preset
from cbrlhf_core.feedback import AsyncFeedbackSource, SyntheticOracle
from cbrlhf_core.trainer import Trainer


class LateAnnotators:
    """Answers each pair at the `lag`-th collect after it was submitted, at most `per_collect`
    pairs per collect, oldest first (the labeling service's order). Deterministic, so two runs
    that submit the same pairs get the same answers at the same iterations."""

    def __init__(self, lag: int, per_collect: int | None = None, seed: int = 0):
        self.oracle = SyntheticOracle(seed=seed)
        self.lag, self.per_collect = lag, per_collect
        self.waiting: dict[str, list] = {}  # key -> [pair, collects seen]
        self.submitted: list[tuple[int, int]] = []  # (iteration, pairs)
        self.withdrawn: list[str] = []

    def submit(self, pairs, iteration):
        self.submitted.append((iteration, len(pairs)))
        for p in pairs:
            self.waiting[p.pair_key] = [p, 0]

    def collect(self):
        for entry in self.waiting.values():
            entry[1] += 1
        due = [k for k, (_, seen) in self.waiting.items() if seen >= self.lag]
        due = due[: self.per_collect] if self.per_collect is not None else due
        pairs = [self.waiting.pop(k)[0] for k in due]
        return [self.oracle.label_pair(p, self.oracle.rng_for(p.pair_key)) for p in pairs]

    def pending(self):
        return list(self.waiting)

    def withdraw(self, pair_keys, *, keep_started=True):
        gone = [k for k in pair_keys if k in self.waiting]
        for k in gone:
            del self.waiting[k]
        self.withdrawn += gone
        return gone

    def state_dict(self):
        return {"waiting": {k: list(v) for k, v in self.waiting.items()}}

    def load_state_dict(self, state):
        self.waiting = {k: list(v) for k, v in state["waiting"].items()}


def tiny_async(algo="cb-rlhf", iterations=4, **feedback):
    cfg = preset("test")
    cfg.algorithm = algo
    cfg.total_steps = cfg.steps_per_iter * iterations
    cfg.feedback.pairs_per_iter = 4
    cfg.feedback.mode = "async"
    for name, value in feedback.items():
        setattr(cfg.feedback, name, value)
    return cfg


def drop_times(history):
    return [{k: v for k, v in m.items() if not k.startswith("time/")} for m in history]


def test_the_test_source_is_an_async_source():
    assert isinstance(LateAnnotators(1), AsyncFeedbackSource)


def test_async_needs_a_source_that_does_not_wait():
    with pytest.raises(ConfigError, match="async"):
        Trainer(tiny_async(), SyntheticOracle())


def test_labels_one_iteration_late_feed_every_term():
    source = LateAnnotators(lag=1)
    trainer = Trainer(tiny_async(), source)
    history = trainer.run()
    trainer.close()
    # asked at k, answered at k + 1: the last iteration asks nothing (no update would use it)
    assert [m["labels/asked"] for m in history] == [4, 4, 4, 0]
    assert [m["labels/received"] for m in history] == [0, 4, 4, 4]
    assert history[-1]["labels/used"] == 12
    assert [m.get("labels/staleness_mean") for m in history[1:]] == [1.0, 1.0, 1.0]
    # staleness 1 <= max_staleness 1: the score terms get the iteration's arrivals
    assert [m["labels/score_window"] for m in history[1:]] == [4, 4, 4]
    assert trainer.label_iteration.tolist() == [1] * 4 + [2] * 4 + [3] * 4


def test_labels_older_than_the_staleness_limit_feed_only_the_direct_term():
    source = LateAnnotators(lag=2)
    trainer = Trainer(tiny_async(iterations=5, max_staleness=2, max_pending=8), source)
    history = trainer.run()
    trainer.close()
    assert [m["labels/received"] for m in history] == [0, 0, 4, 4, 4]
    assert [m["labels/score_window"] for m in history[2:]] == [4, 4, 4]

    strict = LateAnnotators(lag=2)
    trainer = Trainer(tiny_async(iterations=5, max_staleness=1, max_pending=8), strict)
    history = trainer.run()
    trainer.close()
    # every query waits two iterations, so at staleness 1 each is withdrawn unanswered
    # (none has been started) and replaced by a fresh one: nothing ever arrives
    assert [m["labels/received"] for m in history] == [0] * 5
    assert len(strict.withdrawn) == 16 and "labels/score_window" not in history[-1]


def test_the_queue_is_topped_up_to_its_bound_and_no_further():
    source = LateAnnotators(lag=1, per_collect=1)  # one answer per iteration
    # PEBBLE's replay queries do not go stale: nothing is withdrawn before the end
    trainer = Trainer(tiny_async("pebble", iterations=5, max_pending=6), source)
    history = trainer.run()
    trainer.close()
    assert [m["labels/asked"] for m in history] == [4, 3, 1, 1, 0]
    assert all(m["labels/pending"] <= 6 for m in history)
    assert [m["labels/received"] for m in history] == [0, 1, 1, 1, 1]
    # the answers come oldest first; what still waits at the end is withdrawn
    assert trainer.label_iteration.tolist() == [1, 1, 1, 1]
    assert history[-1]["labels/pending"] == 0 and history[-1]["labels/withdrawn"] == 5
    assert source.withdrawn == ["2-0", "2-1", "2-2", "3-0", "4-0"]


def test_stale_unanswered_queries_of_the_current_policy_make_room_for_fresh_ones():
    source = LateAnnotators(lag=1, per_collect=1)
    trainer = Trainer(tiny_async(iterations=4), source)
    history = trainer.run()
    trainer.close()
    # at each iteration the previous one's 3 unanswered queries go, and 4 fresh ones come
    assert [m["labels/asked"] for m in history] == [4, 4, 4, 0]
    assert [m["labels/withdrawn"] for m in history] == [0, 3, 3, 3]
    assert [m["labels/staleness_mean"] for m in history[1:]] == [1.0, 1.0, 1.0]


def test_an_async_run_resumes_exactly(tmp_path):
    def cfg():
        return tiny_async(iterations=4, max_pending=6, max_staleness=2)

    full = Trainer(cfg(), LateAnnotators(lag=2, per_collect=3))
    reference = drop_times(full.run())
    weights = {k: v.clone() for k, v in full.reward_model.state_dict().items()}
    full.close()

    first = Trainer(cfg(), LateAnnotators(lag=2, per_collect=3), out_dir=tmp_path)
    first.outer_iteration(1)
    first.outer_iteration(2)
    assert first.pending  # the checkpoint holds pairs still waiting
    first.close()
    resumed = Trainer.resume(tmp_path / "checkpoint.pt", LateAnnotators(lag=2, per_collect=3))
    assert set(resumed.pending) == set(resumed.feedback.pending())
    history = drop_times(resumed.run())
    resumed.close()
    assert history == reference
    for name, value in resumed.reward_model.state_dict().items():
        assert torch.equal(value, weights[name]), name


@pytest.mark.parametrize("field,value", [("mode", "later"), ("max_pending", 0),
                                         ("max_staleness", -1)])
def test_bad_async_settings_are_refused_with_their_name(field, value):
    cfg = tiny_async()
    setattr(cfg.feedback, field, value)
    with pytest.raises(ConfigError, match=f"feedback.{field}"):
        cfg.validate()
