"""End to end over loopback: `cbrlhf serve` (uvicorn), the HTTP oracle (`cbrlhf oracle` and
in-process clients) and the trainer-side HTTP feedback source, on SQLite and PostgreSQL."""

from __future__ import annotations

import subprocess
import threading

import numpy as np
import pytest

from cbrlhf.labeling.client import LabelingClient
from cbrlhf.oracle import run_oracle
from cbrlhf.trainer.feedback import HttpFeedbackSource
from cbrlhf_core.config import preset
from cbrlhf_core.data.trajectory import Trajectory, TrajectoryPair
from cbrlhf_core.feedback import SyntheticOracle
from cbrlhf_core.feedback.oracle import teacher_from_names
from cbrlhf_core.trainer import Trainer
from tests.servers import CBRLHF
from tests.services.conftest import ADMIN_TOKEN
from tests.services.http_run import same_numbers, train_over_http


def random_pairs(n: int, iteration: int, rng: np.random.Generator,
                 reward_mean: float = 0.0) -> list[TrajectoryPair]:
    def clip(seed: int) -> Trajectory:
        t = 5
        costs = np.where(rng.random(t) < 0.4, rng.random(t), 0.0) * (rng.random() < 0.6)
        return Trajectory(env="Swimmer", obs=np.zeros((t, 8), np.float32),
                          actions=np.zeros((t, 2), np.float32),
                          rewards=(reward_mean + rng.normal(size=t)).astype(np.float32),
                          costs=costs.astype(np.float32), qpos=np.zeros((t + 1, 5)),
                          qvel=np.zeros((t + 1, 5)), seed=seed, policy_version=iteration)
    return [TrajectoryPair(clip(2 * i), clip(2 * i + 1), iteration, f"{iteration}-{i}")
            for i in range(n)]


def test_http_oracle_gives_the_core_oracles_labels(server):
    admin = LabelingClient(server, ADMIN_TOKEN)
    exp = admin.create_experiment("e2e", "Swimmer", "cb-rlhf")["id"]
    trainer = LabelingClient(server, admin.create_account("trainer", "trainer")["token"])
    oracle_token = admin.create_account("oracle", "oracle")["token"]
    pairs = random_pairs(40, 1, np.random.default_rng(0))

    # the oracle command, with noisy teachers, labels as the queries appear
    oracle = subprocess.Popen([CBRLHF, "oracle", "--api", server, "--token", oracle_token,
                               "--teacher", "stochastic", "--teacher", "mistake", "--seed", "3",
                               "--max-labels", "40"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    source = HttpFeedbackSource(trainer, exp, timeout_s=120, poll_s=0.1)
    got = source.label(pairs, 1)
    out, _ = oracle.communicate(timeout=60)
    assert oracle.returncode == 0, out.decode()
    assert b"gave 40 label(s)" in out

    teacher = teacher_from_names(["stochastic", "mistake"])
    expected = SyntheticOracle(teacher, seed=3).label(pairs, 1)
    strip = [(lab.pair_key, lab.y_r, lab.y_c, lab.z0, lab.z1) for lab in got]
    assert strip == [(lab.pair_key, lab.y_r, lab.y_c, lab.z0, lab.z1) for lab in expected]
    assert len({(lab.y_r, lab.y_c) for lab in got}) > 1 and {-1, 1} <= {lab.z0 for lab in got}
    assert {k: source.last_round[k] for k in ("wanted", "received", "timed_out")} == {
        "wanted": 40, "received": 40, "timed_out": False}
    # the cursor moved past them: nothing is read twice
    assert trainer.labels_since(exp, source.cursor)["labels"] == []
    rows = admin.queries(exp)
    assert len(rows) == 40 and {q["status"] for q in rows} == {"complete"}


def test_http_oracle_reads_relative_thresholds_like_the_core_oracle(server):
    """B-Pref's skip and equal thresholds are fractions of the batch's mean clip return: the
    service gives the HTTP oracle that mean, and its answers equal the in-process oracle's."""
    admin = LabelingClient(server, ADMIN_TOKEN)
    exp = admin.create_experiment("relative", "Swimmer", "cb-rlhf")["id"]
    trainer = LabelingClient(server, admin.create_account("trainer", "trainer")["token"])
    oracle_client = LabelingClient(server, admin.create_account("oracle", "oracle")["token"])
    pairs = random_pairs(30, 1, np.random.default_rng(1), reward_mean=1.0)
    teacher = teacher_from_names(["skip", "equal"], skip_threshold=0.9, equal_threshold=0.3)
    source = HttpFeedbackSource(trainer, exp, timeout_s=120, poll_s=0.1)
    worker = threading.Thread(target=run_oracle, args=(oracle_client, teacher),
                              kwargs={"seed": 4, "max_labels": 30})
    worker.start()
    got = source.label(pairs, 1)
    worker.join(timeout=60)
    expected = SyntheticOracle(teacher, seed=4).label(pairs, 1)
    strip = [(lab.pair_key, lab.y_r, lab.y_c, lab.z0, lab.z1) for lab in got]
    assert strip == [(lab.pair_key, lab.y_r, lab.y_c, lab.z0, lab.z1) for lab in expected]
    assert any(lab.empty for lab in got)  # skipped: the whole query is withdrawn
    assert any(lab.y_r == 0.5 for lab in got) and any(lab.y_r in (0, 1) for lab in got)


def test_trainer_over_http_matches_the_in_process_run(server):
    """The core trainer with the HTTP feedback source and oracle follows exactly the run with
    the in-process oracle: same labels, same updates, same metrics."""
    cfg = preset("test")
    cfg.total_steps = 2 * cfg.steps_per_iter
    reference = Trainer(cfg, SyntheticOracle(cfg.feedback.teacher, seed=cfg.seed))
    expected = reference.run()
    reference.close()

    admin = LabelingClient(server, ADMIN_TOKEN)
    history, exp = train_over_http(server, admin, cfg, "trainer-e2e")
    assert [same_numbers(m) for m in history] == [same_numbers(m) for m in expected]
    labels = admin.labels_since(exp, 0)["labels"]
    assert len(labels) == 2 * cfg.feedback.pairs_per_iter
    assert len({lab["query_id"] for lab in labels}) == len(labels)  # one label per query
    stored = {(m["iteration"], m["name"]): m["value"] for m in admin.metrics(exp)}
    assert stored[(2, "lagrange/lambda")] == pytest.approx(history[-1]["lagrange/lambda"])


@pytest.mark.parametrize("batch", [1, 8])  # leased one at a time, or several per request
def test_concurrent_annotators_never_share_a_query(server, batch):
    admin = LabelingClient(server, ADMIN_TOKEN)
    exp = admin.create_experiment(f"crowd-{batch}", "Swimmer", "parl")["id"]
    trainer = LabelingClient(server, admin.create_account("trainer", "trainer")["token"])
    n = 80
    pairs = random_pairs(n, 1, np.random.default_rng(1))
    _ask(trainer, exp, pairs)
    clients = [LabelingClient(server, admin.create_account(f"o{i}-{batch}", "oracle")["token"])
               for i in range(12)]
    counts = [0] * len(clients)

    def work(i):
        counts[i] = run_oracle(clients[i], teacher_from_names(["rational"]), idle_exit_s=0.5,
                               poll_s=0.05, batch=batch)
    threads = [threading.Thread(target=work, args=(i,)) for i in range(len(clients))]
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    labels = trainer.labels_since(exp, 0, limit=1000)["labels"]
    assert len({lab["query_id"] for lab in labels}) == len(labels)  # no query labelled twice
    assert len(labels) == n and sum(counts) == n  # every 2xx answer stored, once
    assert sorted(lab["seq"] for lab in labels) == list(range(1, n + 1))
    assert sum(c > 0 for c in counts) >= 2  # the work was shared


def _ask(trainer: LabelingClient, exp: int, pairs: list[TrajectoryPair]) -> None:
    """Register the pairs' clips and queue them as queries of iteration 1."""
    queries = []
    for p in pairs:
        t0 = trainer.register_trajectory(**_traj(exp, p.tau0, f"{p.pair_key}/0"))["id"]
        t1 = trainer.register_trajectory(**_traj(exp, p.tau1, f"{p.pair_key}/1"))["id"]
        queries.append({"experiment_id": exp, "iteration": 1, "pair_key": p.pair_key,
                        "traj0_id": t0, "traj1_id": t1})
    trainer.create_queries(queries)


def _traj(exp: int, tau: Trajectory, key: str) -> dict:
    return dict(experiment_id=exp, key=key, policy_version=0, iteration=1, seed=tau.seed,
                length=len(tau), reward_return=float(tau.rewards.sum()),
                cost_return=float(tau.costs.sum()), rewards=[float(x) for x in tau.rewards],
                costs=[float(x) for x in tau.costs])


def test_an_idle_oracle_backs_off_and_still_answers_a_new_burst(server):
    """While nothing is pending the oracle's wait doubles up to max_poll_s (fewer empty asks
    of the service); queries that then arrive are answered within about that bound."""
    import time

    admin = LabelingClient(server, ADMIN_TOKEN)
    exp = admin.create_experiment("backoff", "Swimmer", "parl")["id"]
    trainer = LabelingClient(server, admin.create_account("trainer-b", "trainer")["token"])

    class CountingClient(LabelingClient):  # the real client, counting its asks
        asks = 0

        def lease_queries(self, count, experiment_id=None):
            CountingClient.asks += 1
            return super().lease_queries(count, experiment_id)

    oracle = CountingClient(server, admin.create_account("oracle-b", "oracle")["token"])
    done = threading.Event()
    worker = threading.Thread(target=run_oracle, args=(oracle, teacher_from_names(["rational"])),
                              kwargs={"experiment": exp, "poll_s": 0.05, "max_poll_s": 0.4,
                                      "should_stop": done.is_set}, daemon=True)
    worker.start()
    time.sleep(2.0)
    idle_asks = CountingClient.asks
    # 0.05, 0.1, 0.2, 0.4, 0.4, ... s: about 7 asks in 2 s, where a fixed 0.05 s would make 40
    assert 3 <= idle_asks <= 12, idle_asks
    pairs = random_pairs(6, 1, np.random.default_rng(3))
    _ask(trainer, exp, pairs)
    asked = time.monotonic()
    while len(trainer.labels_since(exp, 0)["labels"]) < len(pairs):
        assert time.monotonic() - asked < 5, "the burst was not answered"
        time.sleep(0.05)
    done.set()
    worker.join(5)
    assert time.monotonic() - asked < 0.4 + 2.0  # the backed-off wait, plus the answering
