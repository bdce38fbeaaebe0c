"""Rollout workers: Ray actors that roll out the current policy and render clips.

The policy's weights go through the object store once per call; each worker rolls out its
share of the seeds. A clip is a function of (weights, seed) and a video a function of the
clip, so a worker that dies mid-task is restarted by Ray (`max_restarts`) and the task retried
(`max_task_retries`) with an identical result."""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import asdict

import numpy as np
import ray

from cbrlhf.rollout.gl import gl_environment
from cbrlhf.rollout.render import RenderError, RenderSettings
from cbrlhf_core.config import ExperimentConfig, from_dict, to_dict
from cbrlhf_core.data.trajectory import Trajectory
from cbrlhf_core.upper.rollout_scores import ScorePoints


@ray.remote
class RolloutWorker:
    def __init__(self, cfg: dict, render: dict | None):
        from cbrlhf.rollout.render import ClipRenderer
        from cbrlhf_core.rollout import LocalRollout

        self.cfg = from_dict(cfg)
        self.local = LocalRollout(self.cfg)
        # the rendering self-test: a worker that cannot render fails here, with the package
        self.renderer = ClipRenderer(self.cfg.env, RenderSettings(**render)) if render else None

    def info(self) -> dict:
        return {"pid": os.getpid(), "node": ray.get_runtime_context().get_node_id(),
                "gl": os.environ.get("MUJOCO_GL"),
                "fps": None if self.renderer is None else self.renderer.fps}

    def rollout(self, actor_state: dict, policy_version: int, seeds: Sequence[int]) -> list[Trajectory]:
        return self.local(actor_state, policy_version, seeds)

    def score_differences(self, actor_state: dict, models: list, points, settings: dict):
        return self.local.score_differences(actor_state, models, points, **settings)

    def render(self, trajectories: Sequence[Trajectory]) -> list[bytes]:
        if self.renderer is None:
            raise RenderError("this worker pool was started without rendering")
        return [self.renderer.clip(t) for t in trajectories]

    def close(self) -> None:
        self.local.close()
        if self.renderer is not None:
            self.renderer.close()


DEFAULT_RENDER = RenderSettings()


def _split(items: Sequence, parts: int) -> list[list]:
    """Contiguous, nearly equal chunks (the order of the results is the order of the items)."""
    n = len(items)
    bounds = [round(i * n / parts) for i in range(parts + 1)]
    return [list(items[bounds[i]:bounds[i + 1]]) for i in range(parts)]


class RenderJob:
    """Clips rendering on the workers (cbrlhf.trainer.feedback.ClipJob)."""

    def __init__(self, calls: list[ray.ObjectRef]):
        self.calls = calls

    def result(self) -> list[bytes]:
        return [clip for part in ray.get(self.calls) for clip in part]


class RolloutPool:
    """A pool of rollout workers; callable as the core trainer's rollout function."""

    def __init__(self, cfg: ExperimentConfig, workers: int = 2, cpus_per_worker: float = 1.0,
                 render: RenderSettings | None = DEFAULT_RENDER, gl: str = "auto",
                 max_restarts: int = -1, max_task_retries: int = 3):
        if workers < 1:
            raise ValueError(f"workers must be at least 1, got {workers}")
        options = {"num_cpus": cpus_per_worker, "max_restarts": max_restarts,
                   "max_task_retries": max_task_retries,
                   "runtime_env": {"env_vars": gl_environment(gl, cpus_per_worker)}}
        settings = None if render is None else asdict(render)
        self.workers = [RolloutWorker.options(**options).remote(to_dict(cfg), settings)
                        for _ in range(workers)]
        try:
            self.info = ray.get([w.info.remote() for w in self.workers])
        except ray.exceptions.RayActorError as exc:
            self.shutdown()
            message = str(exc.__cause__ or exc).strip().splitlines()[-1]
            if "RenderError" in str(exc) or "rendering" in message:  # the self-test failed
                raise RenderError(message) from None
            raise RuntimeError(f"a rollout worker did not start: {message}") from None
        self._weights: tuple[int, ray.ObjectRef] | None = None

    def _weights_ref(self, actor_state: dict, policy_version: int) -> ray.ObjectRef:
        if self._weights is None or self._weights[0] != policy_version:
            self._weights = (policy_version, ray.put(actor_state))
        return self._weights[1]

    def __call__(self, actor_state: dict, policy_version: int,
                 seeds: Sequence[int]) -> list[Trajectory]:
        ref = self._weights_ref(actor_state, policy_version)
        chunks = _split(list(seeds), len(self.workers))
        calls = [w.rollout.remote(ref, policy_version, c) for w, c in zip(self.workers, chunks) if c]
        return [t for part in ray.get(calls) for t in part]

    def score_differences(self, actor_state: dict, models: Sequence, points: ScorePoints, *,
                          gamma: float, horizon: int, rollouts: int) -> np.ndarray:
        """The counterfactual rollouts of the rollout score estimator, the points split over
        the workers; every point carries its seed, so the split does not change the result."""
        actor_ref, models_ref = ray.put(actor_state), ray.put(list(models))
        settings = {"gamma": gamma, "horizon": horizon, "rollouts": rollouts}
        chunks = _split(list(range(len(points))), len(self.workers))
        calls = [w.score_differences.remote(actor_ref, models_ref, points.part(c), settings)
                 for w, c in zip(self.workers, chunks) if c]
        return np.concatenate(ray.get(calls))

    def render_clips_async(self, trajectories: Sequence[Trajectory]) -> RenderJob:
        """Start rendering the clips on the workers; returns at once. A worker renders after
        the calls it already has and before later ones (Ray runs an actor's calls in order)."""
        chunks = _split(list(trajectories), len(self.workers))
        return RenderJob([w.render.remote(c) for w, c in zip(self.workers, chunks) if c])

    def render_clips(self, trajectories: Sequence[Trajectory]) -> list[bytes]:
        return self.render_clips_async(trajectories).result()

    def shutdown(self) -> None:
        for w in self.workers:
            ray.kill(w, no_restart=True)
        self.workers = []

    close = shutdown
