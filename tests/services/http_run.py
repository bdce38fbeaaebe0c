"""The core trainer with its feedback over HTTP: the trainer-side feedback source and the HTTP
oracle beside it, against a running service. Shared by the end-to-end and chaos tests."""

from __future__ import annotations

import threading
from collections.abc import Callable

from cbrlhf.labeling.client import LabelingClient
from cbrlhf.oracle import run_oracle
from cbrlhf.trainer.feedback import HttpFeedbackSource
from cbrlhf_core.config import ExperimentConfig
from cbrlhf_core.trainer import Trainer


def train_over_http(url: str, admin: LabelingClient, cfg: ExperimentConfig, name: str,
                    started: Callable[[int], None] | None = None) -> tuple[list[dict], int]:
    """(history, experiment id); `started(experiment id)` is called once the oracle runs."""
    exp = admin.create_experiment(name, cfg.env, cfg.algorithm)["id"]
    trainer_client = LabelingClient(url, admin.create_account(f"{name}-trainer", "trainer")["token"])
    oracle_client = LabelingClient(url, admin.create_account(f"{name}-oracle", "oracle")["token"])
    stop = threading.Event()
    oracle = threading.Thread(target=run_oracle, daemon=True, kwargs=dict(
        client=oracle_client, teacher=cfg.feedback.teacher, seed=cfg.seed, poll_s=0.05,
        should_stop=stop.is_set))
    oracle.start()
    try:
        if started is not None:
            started(exp)
        source = HttpFeedbackSource(trainer_client, exp, timeout_s=120, poll_s=0.05)
        trainer = Trainer(cfg, source, on_iteration=lambda m: source.post_metrics(m["iteration"], m))
        history = trainer.run()
        trainer.close()
    finally:
        stop.set()
        oracle.join(10)
        trainer_client.close()
        oracle_client.close()
    return history, exp


def same_numbers(m: dict) -> dict:
    """A metrics row without its timings (nor whether the HTTP source timed out, which the
    in-process oracle never does)."""
    return {k: v for k, v in m.items() if not k.startswith("time/") and k != "labels/timed_out"}
