"""One experiment on Ray against the labeling service: what `cbrlhf run` does.

With no Ray address and no API it is the embedded default: a local Ray (dashboard off), the
labeling service in this process on SQLite in the run directory, and the HTTP oracle on a
thread. With an address and an API it joins them."""

from __future__ import annotations

import logging
import math
import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import ray
from ray.util.placement_group import placement_group, remove_placement_group
from ray.util.scheduling_strategies import PlacementGroupSchedulingStrategy

from cbrlhf.labeling.client import ApiError, LabelingClient
from cbrlhf.run_options import PipelineOptions
from cbrlhf.trainer.actor import TrainerActor
from cbrlhf_core.config import ExperimentConfig, TeacherConfig, to_dict

log = logging.getLogger("cbrlhf.pipeline")


@dataclass
class RunTarget:
    """Where an experiment runs and who labels it."""

    ray_address: str | None = None
    api: str | None = None
    token: str | None = None
    """A trainer token (or an admin token, which may also mint the oracle's)."""
    human: bool = False
    """Wait for people in the browser instead of starting the oracle."""
    teacher: TeacherConfig = field(default_factory=TeacherConfig)
    annotators: int = 1
    """The embedded oracle's annotators, labelling in parallel (one account each)."""
    label_delay_s: float = 0.0
    """Seconds each of them spends on a pair (a slow annotator)."""
    trainer_restarts: int = 3


@dataclass
class RunHandles:
    url: str
    experiment_id: int
    annotator_token: str | None = None
    admin_token_file: Path | None = None
    """The embedded service's admin token, for its dashboard."""


# Seconds between tries to join a cluster: a busy node's GCS can take a minute to answer.
JOIN_RETRY_IN_S = (2, 4, 8, 16, 32)


def start_ray(address: str | None) -> bool:
    """Join `address`, or start a local Ray; True if this process started it."""
    if ray.is_initialized():
        return False
    kwargs = {"logging_level": logging.WARNING, "log_to_driver": False}
    address = address or os.environ.get("RAY_ADDRESS")  # set for drivers of Ray jobs
    if address:
        for retry_in_s in (*JOIN_RETRY_IN_S, None):
            try:
                ray.init(address=address, **kwargs)
                return False
            except (ConnectionError, TimeoutError, RuntimeError) as exc:
                ray.shutdown()  # whatever the failed try had set up
                if retry_in_s is None:
                    raise
                reason = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
                log.warning("joining the Ray cluster at %s failed (%s); trying again in %d s",
                            address, reason, retry_in_s)
                time.sleep(retry_in_s)
    # address="local": a new cluster even where `ray start` left a cluster file behind.
    # Ray starts its workers at niceness 15, the trainer actor among them: beside any other
    # work on a laptop the run would crawl. Ours run at the driver's priority (the clip
    # workers lower their own, CLIP_NICENESS).
    ray.init(address="local", num_cpus=os.cpu_count() or 2, include_dashboard=False,
             _system_config={"worker_niceness": 0}, **kwargs)
    return True


def run_experiment(cfg: ExperimentConfig, out_dir: Path, target: RunTarget,
                   pipeline: PipelineOptions,
                   on_start: Callable[[RunHandles], None] = lambda h: None,
                   on_progress: Callable[[dict], None] = lambda p: None,
                   resume: bool = False) -> list[dict]:
    """Run `cfg` into `out_dir`; with `resume`, continue the run its checkpoint holds (the
    caller has resolved `cfg` against it: checkpoint.open_run_dir)."""
    from cbrlhf.labeling.embedded import EmbeddedService
    from cbrlhf.oracle import run_oracle
    from cbrlhf.sweep import log_session

    out_dir.mkdir(parents=True, exist_ok=True)
    log_session(out_dir, "start")  # which code, on which processor, worked on the run when
    started_ray = start_ray(target.ray_address)
    service = None
    stop = threading.Event()
    oracle_threads: list[threading.Thread] = []
    actor = None
    group = None
    try:
        if target.api is None:
            service = EmbeddedService(out_dir / "service")
            url, admin_token = service.url, service.admin_token
        else:
            url, admin_token = target.api, None
        boss = LabelingClient(url, admin_token or target.token or "", retry_s=30)
        me = boss.me()
        if me["role"] == "admin":
            admin_token = admin_token or target.token
        exp = boss.find_or_create_experiment(out_dir.name, cfg.env, cfg.algorithm, json_safe(to_dict(cfg)),
                                             labels_per_query=pipeline.labels_per_query or 1)
        # The tokens made here see this experiment only: a run cannot touch another's.
        if admin_token:
            trainer_token = _token(boss, f"trainer-{exp['id']}", "trainer", [exp["id"]])
        else:
            trainer_token = target.token
        annotator_token = None
        if target.human and admin_token:
            annotator_token = _token(boss, f"annotator-{exp['id']}", "annotator", [exp["id"]])
        elif admin_token and (target.api is None or not target.human):
            for i in range(target.annotators):  # an account each: leases are per annotator
                name = f"oracle-{exp['id']}" + (f"-{i}" if i else "")
                oracle_client = LabelingClient(url, _token(boss, name, "oracle", [exp["id"]]))
                # queries come once an iteration: backing off to 0.4 s while idle costs the
                # first answer at most that (the trainer waits for it: 1.6 s was a tenth of a
                # demo iteration), and the service half the empty asks
                oracle_threads.append(threading.Thread(
                    target=run_oracle, name=name, daemon=True,
                    kwargs={"client": oracle_client, "teacher": target.teacher, "seed": cfg.seed,
                            "experiment": exp["id"], "poll_s": 0.2, "max_poll_s": 0.4,
                            "should_stop": stop.is_set,
                            "delay_s": target.label_delay_s}))
            for thread in oracle_threads:
                thread.start()
        on_start(RunHandles(url, exp["id"], annotator_token,
                            service.settings.admin_token_path if service else None))
        group = _reserve(pipeline, on_progress)
        actor = TrainerActor.options(
            num_cpus=pipeline.trainer_cpus, max_restarts=target.trainer_restarts,
            max_task_retries=target.trainer_restarts,
            # bundle 0 by name: "any bundle" is matched against the sum of a node's bundles,
            # so a node holding two workers' halves looked like room for the trainer's whole
            # CPU, and its lease waited there for good (docs/deployment.md)
            scheduling_strategy=PlacementGroupSchedulingStrategy(
                group, placement_group_bundle_index=0,
                placement_group_capture_child_tasks=True)).remote(
            to_dict(cfg), url, trainer_token, exp["id"], str(out_dir.resolve()), pipeline,
            resume, clips_first=target.human)
        done = actor.run.remote()
        while True:
            ready, _ = ray.wait([done], timeout=0.5)
            if ready:
                break
            try:
                on_progress(ray.get(actor.progress.remote(), timeout=5))
            except (ray.exceptions.RayActorError, ray.exceptions.GetTimeoutError):
                pass  # restarting: it resumes from its checkpoint
        history = ray.get(done)
        on_progress(ray.get(actor.progress.remote()))
        return history
    finally:
        stop.set()
        if actor is not None:
            try:
                ray.get(actor.close.remote(), timeout=30)
            except Exception:  # noqa: BLE001 - the actor may already be gone
                pass
            ray.kill(actor, no_restart=True)
        if group is not None:
            remove_placement_group(group)
        for thread in oracle_threads:
            thread.join(10 + target.label_delay_s)
        if service is not None:
            service.stop()
        if started_ray:
            ray.shutdown()
        log_session(out_dir, "end")


def _reserve(pipeline: PipelineOptions, on_progress: Callable[[dict], None]):
    """One placement group per run: the trainer and its rollout workers start together or
    wait together, so concurrent runs never hold a trainer whose workers cannot start."""
    bundles = [{"CPU": pipeline.trainer_cpus}] + [{"CPU": pipeline.cpus_per_worker}] * pipeline.workers
    need = sum(b["CPU"] for b in bundles)
    have = ray.cluster_resources().get("CPU", 0)
    if need > have:
        raise RuntimeError(f"this run needs {need:g} Ray CPUs (trainer {pipeline.trainer_cpus:g} + "
                           f"{pipeline.workers} workers x {pipeline.cpus_per_worker:g}) but the "
                           f"cluster has {have:g}; use fewer --workers or --cpus-per-worker")
    group = placement_group(bundles, strategy="SPREAD")
    while True:
        ready, _ = ray.wait([group.ready()], timeout=1.0)
        if ready:
            return group
        on_progress({"waiting": True})


def json_safe(value):
    """The config for JSON: infinities and NaN (e.g. the rational teacher's beta) as strings."""
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)
    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_safe(v) for v in value]
    return value


def _token(admin: LabelingClient, name: str, role: str, experiments: list[int]) -> str:
    """A token for `name`, made now (the name gets a suffix if it is taken)."""
    for attempt in range(100):
        try:
            suffix = "" if attempt == 0 else f"-{int(time.time())}-{attempt}"
            return admin.create_account(name + suffix, role, experiments)["token"]
        except ApiError as exc:
            if exc.status != 409:
                raise
    raise RuntimeError(f"could not create a token for {name}")
