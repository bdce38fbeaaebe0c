"""The trainer actor: Algorithm 1 for one experiment, on Ray, against the labeling service.

Each outer iteration: the inner loop; fresh pairs from the current policy on the rollout
workers; queries and their clips registered in the service; labels gathered until the quota
or the timeout; the upper-level update; metrics to the service, to metrics.jsonl and to
TensorBoard; a checkpoint. Ray restarts a killed trainer (`max_restarts`) and retries `run`
(`max_task_retries`): the new one resumes from the last checkpoint, which holds the label
cursor too, so it re-registers nothing and reads no label twice. A first start resumes only
when asked to (`resume`: the driver has checked the settings, checkpoint.open_run_dir)."""

from __future__ import annotations

import logging
import os
import threading
from functools import partial
from pathlib import Path

import ray

from cbrlhf.labeling.client import LabelingClient
from cbrlhf.run_options import PipelineOptions
from cbrlhf.trainer.feedback import HttpFeedbackSource
from cbrlhf_core.config import from_dict, to_dict

log = logging.getLogger("cbrlhf.trainer")


@ray.remote(max_concurrency=2)  # run() on one thread, progress() answered on the other
class TrainerActor:
    def __init__(self, cfg: dict, api: str, token: str, experiment_id: int, out_dir: str,
                 pipeline: PipelineOptions, resume: bool = False, clips_first: bool = True):
        from cbrlhf.rollout.workers import ClipService, RolloutPool
        from cbrlhf_core.trainer import Trainer

        self.cfg = from_dict(cfg)
        self.out_dir = Path(out_dir)
        self.experiment_id = experiment_id
        self.client = LabelingClient(api, token)
        # the workers land in this run's placement group (captured child actors)
        self.pool = RolloutPool(self.cfg, pipeline.workers, pipeline.cpus_per_worker,
                                pipeline.render(), pipeline.gl)
        self._lock = threading.Lock()
        self._progress = {"pid": os.getpid(), "iteration": 0, "iterations": self.cfg.iterations,
                          "env_steps": 0, "labels_received": 0, "labels_wanted": 0, "last": {}}
        self.source = HttpFeedbackSource(
            self.client, experiment_id, timeout_s=pipeline.label_timeout_s,
            labels_per_query=pipeline.labels_per_query,
            render_clips=(partial(self.pool.upload_clips_async, ClipService(api, token))
                          if pipeline.clips else None),
            # people see a query only with its clips; the synthetic oracle needs none
            clips_first=clips_first,
            on_progress=self._on_labels)
        checkpoint = self.out_dir / "checkpoint.pt"
        restarted = ray.get_runtime_context().was_current_actor_reconstructed
        if checkpoint.is_file() and not (resume or restarted):
            raise RuntimeError(f"{self.out_dir} already holds a run; resume it or choose "
                               f"another run directory")
        if checkpoint.is_file():  # the same run: asked to resume, or Ray restarted this actor
            self.trainer = Trainer.resume(checkpoint, self.source, self.pool, self.out_dir,
                                          config=self.cfg, on_iteration=self._on_iteration,
                                          tensorboard=pipeline.tensorboard)
            log.warning("resumed from %s at iteration %d", checkpoint, self.trainer.iteration)
        else:
            self.trainer = Trainer(self.cfg, self.source, self.pool, self.out_dir,
                                   on_iteration=self._on_iteration,
                                   tensorboard=pipeline.tensorboard)
        self._progress.update(iteration=self.trainer.iteration, env_steps=self.trainer.env_steps,
                              resumed_from=self.trainer.iteration)

    def _on_labels(self, received: int, wanted: int) -> None:
        with self._lock:
            self._progress.update(labels_received=received, labels_wanted=wanted)

    def _on_iteration(self, metrics: dict) -> None:
        k = metrics["iteration"]
        self.source.post_metrics(k, metrics)
        with self._lock:
            self._progress.update(iteration=k, env_steps=metrics.get("env_steps", 0),
                                  last=dict(metrics))
            if self.cfg.feedback.mode == "async":  # no round to wait for: what is in flight
                self._progress.update(labels_received=int(metrics.get("labels/used", 0)),
                                      labels_pending=int(metrics.get("labels/pending", 0)))

    def progress(self) -> dict:
        with self._lock:
            return dict(self._progress)

    def run(self) -> list[dict]:
        """Run the remaining outer iterations; the experiment's status follows."""
        self.client.update_experiment(self.experiment_id, status="running")
        try:
            history = self.trainer.run()
            self.source.finish_clips()  # the last iteration's clips, rendered meanwhile
        except Exception as exc:
            self.client.update_experiment(self.experiment_id, status="failed",
                                          error=f"{type(exc).__name__}: {exc}"[:4000])
            raise
        self.client.update_experiment(self.experiment_id, status="finished")
        return history

    def config(self) -> dict:
        return to_dict(self.cfg)

    def close(self) -> None:
        self.trainer.close()
        self.client.close()
