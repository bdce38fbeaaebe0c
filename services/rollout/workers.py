"""Rollout workers and clip workers: Ray actors that roll out the current policy, and that
render clips.

The policy's weights go through the object store once per call; each rollout worker rolls out
its share of the seeds. Clips render on actors of their own (`ClipWorker`, one per rollout
worker), in processes of lower priority: Ray runs an actor's calls in order, so a rollout sent
to an actor that renders would wait behind the clips, and the trainer with it; in a process of
its own the rendering takes the cycles that training leaves. A clip is a function of (weights,
seed) and a video a function of the clip, so a worker that dies mid-task is restarted by Ray
(`max_restarts`) and the task retried (`max_task_retries`) with an identical result."""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np
import ray

from cbrlhf.rollout.gl import gl_environment
from cbrlhf.rollout.render import RenderError, RenderSettings
from cbrlhf_core.config import ExperimentConfig, from_dict, to_dict
from cbrlhf_core.data.trajectory import Trajectory
from cbrlhf_core.upper.rollout_scores import ScorePoints


@ray.remote
class RolloutWorker:
    def __init__(self, cfg: dict):
        from cbrlhf_core.rollout import LocalRollout

        self.cfg = from_dict(cfg)
        self.local = LocalRollout(self.cfg)

    def info(self) -> dict:
        return {"pid": os.getpid(), "node": ray.get_runtime_context().get_node_id(),
                "niceness": os.nice(0)}

    def rollout(self, actor_state: dict, policy_version: int, seeds: Sequence[int]) -> list[Trajectory]:
        return self.local(actor_state, policy_version, seeds)

    def score_differences(self, actor_state: dict, models: list, points, settings: dict):
        return self.local.score_differences(actor_state, models, points, **settings)

    def close(self) -> None:
        self.local.close()


CLIP_NICENESS = 10
"""How much lower a clip worker's priority is: clips are for the record and for people, who
wait seconds; the trainer and its rollouts come first on a core they share."""


@ray.remote(num_cpus=0)  # it takes the cycles left over (niced), so it reserves no CPU
class ClipWorker:
    def __init__(self, env: str, render: dict):
        from cbrlhf.rollout.render import ClipRenderer

        os.nice(CLIP_NICENESS)
        # the rendering self-test: a worker that cannot render fails here, with the package
        self.renderer = ClipRenderer(env, RenderSettings(**render))

    def info(self) -> dict:
        return {"pid": os.getpid(), "node": ray.get_runtime_context().get_node_id(),
                "gl": os.environ.get("MUJOCO_GL"), "fps": self.renderer.fps,
                "niceness": os.nice(0)}

    def render(self, trajectories: Sequence[Trajectory]) -> list[bytes]:
        return [self.renderer.clip(t) for t in trajectories]

    def render_and_upload(self, trajectories: Sequence[Trajectory], ids: Sequence[int],
                          service: ClipService) -> list[int]:
        """Render each clip and upload it as the clip of the trajectory id beside it: the
        videos go from this process to the service, through neither the object store nor
        the trainer. Returns the ids whose clips were uploaded."""
        from cbrlhf.labeling.client import LabelingClient

        with LabelingClient(service.url, service.token) as client:
            for traj_id, trajectory in zip(ids, trajectories):
                client.upload_clip(traj_id, self.renderer.clip(trajectory),
                                   name=f"{traj_id}.mp4")
        return list(ids)

    def close(self) -> None:
        self.renderer.close()


DEFAULT_RENDER = RenderSettings()


@dataclass(frozen=True)
class ClipService:
    """Where a clip worker uploads the clips it renders: the labeling service's URL and a
    token that may upload them (the trainer's)."""

    url: str
    token: str


def _split(items: Sequence, parts: int) -> list[list]:
    """Contiguous, nearly equal chunks (the order of the results is the order of the items)."""
    n = len(items)
    bounds = [round(i * n / parts) for i in range(parts + 1)]
    return [list(items[bounds[i]:bounds[i + 1]]) for i in range(parts)]


class RenderJob:
    """Clips rendering on the workers (cbrlhf.trainer.feedback.ClipJob): `result()` gives
    the clips in order, or the ids of the uploaded ones (`upload_clips_async`)."""

    def __init__(self, calls: list[ray.ObjectRef]):
        self.calls = calls

    def result(self) -> list:
        return [clip for part in ray.get(self.calls) for clip in part]

    def done(self) -> bool:
        ready, _ = ray.wait(self.calls, num_returns=len(self.calls), timeout=0)
        return len(ready) == len(self.calls)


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
        self.workers = [RolloutWorker.options(**options).remote(to_dict(cfg))
                        for _ in range(workers)]
        clip_options = {k: v for k, v in options.items() if k != "num_cpus"}
        self.clip_workers = [] if render is None else [
            ClipWorker.options(**clip_options).remote(cfg.env, asdict(render))
            for _ in range(workers)]
        try:
            self.info = ray.get([w.info.remote() for w in self.workers])
            self.clip_info = ray.get([w.info.remote() for w in self.clip_workers])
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
        """Start rendering the clips on the clip workers; returns at once. Rollouts do not
        wait for them: they run on the rollout workers."""
        return self._on_clip_workers(trajectories, lambda w, part: w.render.remote(part))

    def upload_clips_async(self, service: ClipService, trajectories: Sequence[Trajectory],
                           ids: Sequence[int]) -> RenderJob:
        """Start rendering the clips on the clip workers, each worker uploading its own to
        the service as the clip of the trajectory id beside it; returns at once."""
        return self._on_clip_workers(
            list(zip(trajectories, ids)), lambda w, part: w.render_and_upload.remote(
                [t for t, _ in part], [i for _, i in part], service))

    def _on_clip_workers(self, items: Sequence, call) -> RenderJob:
        """`call(worker, part)` on each clip worker with its contiguous share of the items."""
        if not self.clip_workers:
            raise RenderError("this worker pool was started without rendering")
        parts = _split(list(items), len(self.clip_workers))
        return RenderJob([call(w, part) for w, part in zip(self.clip_workers, parts) if part])

    def render_clips(self, trajectories: Sequence[Trajectory]) -> list[bytes]:
        return self.render_clips_async(trajectories).result()

    def shutdown(self) -> None:
        for w in self.workers + self.clip_workers:
            ray.kill(w, no_restart=True)
        self.workers, self.clip_workers = [], []

    close = shutdown
