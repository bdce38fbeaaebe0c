"""A trainer on asynchronous HTTP feedback killed at each point of an outer iteration and
resumed from its checkpoint, as the Ray actor's restart does (`Trainer.resume`): against a real
service and the HTTP oracle, the resumed run loses no label, reads none twice, keeps asking,
and ends with the numbers of a run that was never interrupted."""

from __future__ import annotations

from collections import Counter

import pytest

from cbrlhf.labeling.client import LabelingClient
from cbrlhf.oracle import answer
from cbrlhf.trainer.feedback import HttpFeedbackSource
from cbrlhf_core.config import preset
from cbrlhf_core.feedback import SyntheticOracle
from cbrlhf_core.trainer import Trainer
from tests.servers import serving
from tests.services.conftest import ADMIN_TOKEN
from tests.services.http_run import same_numbers

ANSWERED_PER_ROUND = 2  # of the 4 pairs each iteration asks: the other two go stale


def async_config():
    cfg = preset("test")
    cfg.total_steps = 4 * cfg.steps_per_iter
    cfg.feedback.pairs_per_iter = 4
    cfg.feedback.mode = "async"
    return cfg


class Crash(Exception):
    """The trainer process dies here."""


class ScriptedRound(HttpFeedbackSource):
    """The HTTP source, with an annotator (the HTTP oracle) who answers the first
    ANSWERED_PER_ROUND pairs of each iteration as soon as they are asked, so that what has
    arrived at each collect does not depend on the clock; and, with `crash=(method, n)`, a
    trainer that dies right after the n-th call of `method` has done its work."""

    def __init__(self, trainer: LabelingClient, experiment_id: int, oracle: LabelingClient,
                 seed: int, crash: tuple[str, int] | None = None):
        super().__init__(trainer, experiment_id, poll_s=0.05)
        self.oracle_client, self.oracle = oracle, SyntheticOracle(seed=seed)
        self.crash = crash
        self.calls: Counter[str] = Counter()

    def _maybe_crash(self, method: str) -> None:
        self.calls[method] += 1
        if self.crash == (method, self.calls[method]):
            raise Crash(f"{method} #{self.calls[method]}")

    def submit(self, pairs, iteration):
        super().submit(pairs, iteration)
        chosen = {p.pair_key for p in pairs[:ANSWERED_PER_ROUND]}
        while True:  # the oldest pending queries first: this round's chosen ones
            leased = self.oracle_client.next_query(self.experiment_id)["query"]
            if leased is None or leased["pair_key"] not in chosen:
                if leased is not None:
                    self.oracle_client.release_lease(leased["query_id"])
                break
            lab = answer(self.oracle, leased)
            self.oracle_client.submit_label(leased["query_id"], lab.y_r, lab.y_c, lab.z0, lab.z1)
        self._maybe_crash("submit")

    def collect(self):
        out = super().collect()
        self._maybe_crash("collect")
        return out

    def withdraw(self, pair_keys, *, keep_started=True):
        out = super().withdraw(pair_keys, keep_started=keep_started)
        self._maybe_crash("withdraw")
        return out

    def state_dict(self):
        self._maybe_crash("state_dict")  # dies while writing the checkpoint
        return super().state_dict()


@pytest.fixture(scope="module")
def url(tmp_path_factory):
    data = tmp_path_factory.mktemp("service")
    with serving(data / "data", {"CBRLHF_ADMIN_TOKEN": ADMIN_TOKEN,
                                 "CBRLHF_DATABASE_URL": f"sqlite:///{data / 'labels.db'}"}) as url:
        yield url


def experiment(url: str, name: str):
    admin = LabelingClient(url, ADMIN_TOKEN)
    exp = admin.create_experiment(name, "Swimmer", "cb-rlhf")["id"]
    trainer = LabelingClient(url, admin.create_account(f"{name}-trainer", "trainer")["token"])
    oracle = LabelingClient(url, admin.create_account(f"{name}-oracle", "oracle")["token"])
    return admin, exp, trainer, oracle


@pytest.fixture(scope="module")
def uninterrupted(url):
    admin, exp, trainer_client, oracle = experiment(url, "calm")
    cfg = async_config()
    trainer = Trainer(cfg, ScriptedRound(trainer_client, exp, oracle, cfg.seed))
    history = trainer.run()
    trainer.close()
    return [same_numbers(m) for m in history], admin.queries(exp)


# (method, call): the iteration each call falls in, with two of four pairs answered per round:
# collect #2, withdraw #1, submit #2 and state_dict #2 are in iteration 2 (iteration 1 has
# nothing to withdraw); withdraw #3 is the last iteration's, which takes every query.
CRASHES = [("collect", 2), ("withdraw", 1), ("submit", 2), ("state_dict", 2), ("withdraw", 3)]


@pytest.mark.parametrize("crash", CRASHES, ids=[f"{m}-{n}" for m, n in CRASHES])
def test_a_trainer_killed_mid_iteration_resumes_with_every_label_once(url, uninterrupted,
                                                                      tmp_path, crash):
    reference, reference_queries = uninterrupted
    name = f"crash-{crash[0]}-{crash[1]}"
    admin, exp, trainer_client, oracle = experiment(url, name)
    cfg = async_config()
    out = tmp_path / "run"
    first = Trainer(cfg, ScriptedRound(trainer_client, exp, oracle, cfg.seed, crash), out_dir=out)
    with pytest.raises(Crash):
        first.run()
    first.close()
    assert first.iteration < cfg.iterations

    resumed = Trainer.resume(out / "checkpoint.pt", ScriptedRound(trainer_client, exp, oracle,
                                                                  cfg.seed), out_dir=out)
    history = resumed.run()
    resumed.close()

    # the queue keeps moving: each iteration asks what the uninterrupted run asked
    assert [m["labels/asked"] for m in history] == [m["labels/asked"] for m in reference]
    assert [m["labels/pending"] for m in history] == [m["labels/pending"] for m in reference]
    assert [same_numbers(m) for m in history] == reference
    # every label the service stored is used once, with the iteration its query was asked in
    stored = admin.labels_since(exp, 0)["labels"]
    assert history[-1]["labels/used"] == len(stored)
    assert Counter(resumed.label_iteration.tolist()) == Counter(lab["iteration"] for lab in stored)
    queries = admin.queries(exp)
    assert [(q["pair_key"], q["status"], q["labels_done"]) for q in queries] == [
        (q["pair_key"], q["status"], q["labels_done"]) for q in reference_queries]
    assert {q["status"] for q in queries} == {"complete", "cancelled"}
