"""A run that nobody labels says so: a warning every iteration whose queries got no answer, in
the trainer's log, on `cbrlhf run`'s screen and in its final summary; and with
`feedback.wait_first_label` the policy does not train on the unfitted reward: an iteration
waits for the first label, however long that takes."""

from __future__ import annotations

import logging
import subprocess
import threading
import time

import pytest
import torch

from cbrlhf.labeling.client import LabelingClient
from cbrlhf.trainer.feedback import HttpFeedbackSource
from cbrlhf_core.config import preset
from cbrlhf_core.trainer import Trainer
from tests.servers import CBRLHF
from tests.services.conftest import ADMIN_TOKEN


def async_run(iterations: int, pairs: int = 2):
    cfg = preset("test")
    cfg.total_steps = iterations * cfg.steps_per_iter
    cfg.feedback.pairs_per_iter = pairs
    cfg.feedback.mode = "async"
    return cfg


def experiment(url: str, name: str):
    admin = LabelingClient(url, ADMIN_TOKEN)
    exp = admin.create_experiment(name, "Swimmer", "cb-rlhf")["id"]
    trainer = LabelingClient(url, admin.create_account(f"{name}-trainer", "trainer")["token"])
    return admin, exp, trainer


def test_every_iteration_whose_queries_got_no_answer_warns(server, caplog):
    _, exp, client = experiment(server, "nobody")
    trainer = Trainer(async_run(3), HttpFeedbackSource(client, exp, poll_s=0.05))
    with caplog.at_level(logging.WARNING, logger="cbrlhf.trainer"):
        history = trainer.run()
    trainer.close()
    # iteration 1 has asked, nothing could have come yet; from then on its queries wait
    assert [m["labels/none_arrived"] for m in history] == [0, 2, 2]
    warned = [r.getMessage() for r in caplog.records if "no label arrived" in r.getMessage()]
    assert warned == [f"iteration {k}: no label arrived for the 2 queries waiting (0 labels so "
                      f"far)" for k in (2, 3)]


def test_waiting_for_the_first_label_holds_the_policy_until_someone_answers(server, caplog):
    admin, exp, client = experiment(server, "hold")
    cfg = async_run(2)
    cfg.feedback.wait_first_label = True
    progress = []
    source = HttpFeedbackSource(client, exp, poll_s=0.05,
                                on_progress=lambda got, wanted: progress.append((got, wanted)))
    actors = []
    trainer = Trainer(cfg, source, on_iteration=lambda m: actors.append(
        {k: v.clone() for k, v in trainer.sac.actor.state_dict().items()}))
    untrained = {k: v.clone() for k, v in trainer.sac.actor.state_dict().items()}
    result = {}
    worker = threading.Thread(target=lambda: result.update(history=trainer.run()), daemon=True)
    with caplog.at_level(logging.WARNING, logger="cbrlhf.trainer"):
        worker.start()
        deadline = time.monotonic() + 60
        while len(admin.queries(exp)) < 2 and time.monotonic() < deadline:
            time.sleep(0.1)
        time.sleep(1.0)
        assert worker.is_alive() and actors == []  # iteration 1 waits
        assert progress and progress[-1] == (0, 2)
        person = LabelingClient(server, admin.create_account("late", "annotator", [exp])["token"])
        person.submit_label(person.next_query(exp)["query"]["query_id"], 1, 0, -1, 1)
        worker.join(120)
    trainer.close()
    history = result["history"]
    assert [m["labels/received"] for m in history] == [1, 0]
    assert any("waiting for the first label" in r.getMessage() for r in caplog.records)
    # the first inner loop ran before any label: it collected steps and left the policy alone
    for name, value in untrained.items():
        assert torch.equal(actors[0][name], value), name
    assert any(not torch.equal(actors[1][n], v) for n, v in untrained.items())


@pytest.mark.ray
@pytest.mark.slow
def test_a_human_run_nobody_labels_says_so(tmp_path):
    proc = subprocess.run([CBRLHF, "run", "--human", "--preset", "test", "--steps", "600",
                           "--pairs-per-iter", "2", "--no-clips", "--workers", "1",
                           "--out", str(tmp_path / "run")],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    said = " ".join((proc.stdout + proc.stderr).split())  # as wrapped for the terminal
    # each iteration's line as the progress shows it (iteration 2's may fall between two
    # looks of the progress bar at so short an iteration; the last one's never does)
    assert "warning: iteration 3: no label arrived for the 2 queries waiting (0 labels so far)" \
        in said, said
    assert "no label arrived in this run (iterations 2, 3 waited for answers)" in said, said
