"""Rollouts of the current policy: clips for labelling, deterministic in (policy, seed).

A clip starts after a seeded number of unrecorded steps (so clips show the middle of episodes,
not only their start) and records obs, actions, ground-truth reward and cost, and the MuJoCo
state before every step. The same (policy weights, seed) always give the same clip, so a
retried rollout task reproduces its result instead of creating a new one.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
import torch

from cbrlhf_core.config import ExperimentConfig
from cbrlhf_core.data.trajectory import Trajectory
from cbrlhf_core.envs import ConstrainedEnv, make_env
from cbrlhf_core.upper.rollout_scores import ScorePoints, counterfactual_scores

BatchPolicy = Callable[[np.ndarray, "np.ndarray | None"], np.ndarray]
"""(observations (N, obs_dim), each row's noise for this step (N, act_dim) or None) ->
actions (N, act_dim)."""

LANES = 64
"""Simulators stepped in lockstep: the policy runs once per step for all of them."""


def make_experiment_env(cfg: ExperimentConfig, **kwargs) -> ConstrainedEnv:
    return make_env(cfg.env, cfg.cost.spec(cfg.env), max_episode_steps=cfg.episode_steps, **kwargs)


def grow_lanes(envs: list[ConstrainedEnv], tasks: int, cfg: ExperimentConfig) -> list:
    """`envs` with simulators added, up to one per task and at most LANES (made on first use)."""
    while len(envs) < min(tasks, LANES):
        envs.append(make_experiment_env(cfg))
    return envs


def actor_policy(actor: torch.nn.Module) -> BatchPolicy:
    """The actor as a batched policy: sampled with the rows' noise, its mean without."""
    device = next(actor.parameters()).device

    def policy(obs: np.ndarray, noise: np.ndarray | None) -> np.ndarray:
        o = torch.as_tensor(obs, dtype=torch.float32, device=device)
        z = None if noise is None else torch.as_tensor(noise, dtype=torch.float32, device=device)
        return actor.act_rows(o, z).cpu().numpy()

    return policy


class Lockstep:
    """One task on one simulator, stepped by `run_lockstep`: `start` resets the simulator and
    returns the first observation, `step` takes one action and returns the next observation,
    or None when the task is done; `noise` holds each step's policy noise (None: the mean)."""

    noise: np.ndarray | None = None
    steps = 0

    def start(self, env: ConstrainedEnv) -> np.ndarray:
        raise NotImplementedError

    def step(self, env: ConstrainedEnv, action: np.ndarray) -> np.ndarray | None:
        raise NotImplementedError


def run_lockstep(envs: Sequence[ConstrainedEnv], tasks: Sequence[Lockstep],
                 policy: BatchPolicy) -> None:
    """Run every task, up to len(envs) at a time, with one policy call per step for all the
    running ones; a simulator that finishes its task takes the next. A task's result does not
    depend on its neighbours (the policy computes each row alone). The tasks of one call all
    sample (noise) or all take the mean."""
    queue = iter(tasks)
    running: dict[int, tuple[Lockstep, np.ndarray]] = {}

    def take(lane: int) -> None:
        for task in queue:
            running[lane] = (task, task.start(envs[lane]))
            return

    for lane in range(min(len(envs), len(tasks))):
        take(lane)
    while running:
        lanes = list(running)
        obs = np.stack([running[lane][1] for lane in lanes])
        noise = None if tasks[0].noise is None else np.stack(
            [task.noise[task.steps] for task, _ in map(running.get, lanes)])
        actions = policy(obs, noise)
        for lane, action in zip(lanes, actions):
            task = running[lane][0]
            next_obs = task.step(envs[lane], action)
            task.steps += 1
            if next_obs is None:
                del running[lane]
                take(lane)
            else:
                running[lane] = (task, next_obs)


class ClipTask(Lockstep):
    """A clip: `skip` unrecorded steps, then up to `clip_length` recorded ones with the MuJoCo
    state before every step (and after the last)."""

    def __init__(self, seed: int, skip: int, clip_length: int, noise: np.ndarray | None,
                 policy_version: int, env_name: str):
        self.seed, self.skip, self.clip_length, self.noise = seed, skip, clip_length, noise
        self.policy_version, self.env_name = policy_version, env_name
        self.trajectory: Trajectory | None = None
        self.parts: dict[str, list] = {k: [] for k in
                                       ("obs", "actions", "rewards", "costs", "qpos", "qvel")}

    def start(self, env: ConstrainedEnv) -> np.ndarray:
        self.obs, _ = env.reset(seed=self.seed)
        env.action_space.seed(self.seed)
        self.to_skip = self.skip
        return self.obs

    def step(self, env: ConstrainedEnv, action: np.ndarray) -> np.ndarray | None:
        if self.to_skip > 0:
            self.to_skip -= 1
            self.obs, _, terminated, truncated, _ = env.step(action)
            if terminated or truncated:  # too short an episode for this start: start over, recorded
                self.obs, _ = env.reset(seed=self.seed + 1)
                self.skip = self.to_skip = 0
            return self.obs
        parts = self.parts
        q, v = env.get_state()
        parts["qpos"].append(q)
        parts["qvel"].append(v)
        parts["obs"].append(self.obs)
        parts["actions"].append(action)
        self.obs, reward, terminated, truncated, info = env.step(action)
        parts["rewards"].append(reward)
        parts["costs"].append(info["cost"])
        if not (terminated or truncated or len(parts["actions"]) == self.clip_length):
            return self.obs
        q, v = env.get_state()
        parts["qpos"].append(q)
        parts["qvel"].append(v)
        self.trajectory = Trajectory(
            env=self.env_name, obs=np.asarray(parts["obs"], dtype=np.float32),
            actions=np.asarray(parts["actions"], dtype=np.float32),
            rewards=np.asarray(parts["rewards"], dtype=np.float64),
            costs=np.asarray(parts["costs"], dtype=np.float64),
            qpos=np.asarray(parts["qpos"]), qvel=np.asarray(parts["qvel"]), seed=self.seed,
            policy_version=self.policy_version, start_step=self.skip,
            terminated=bool(terminated))
        return None


def rollout_clips(envs: Sequence[ConstrainedEnv], policy: BatchPolicy, seeds: Sequence[int], *,
                  clip_length: int, start_max: int, policy_version: int, env_name: str,
                  act_dim: int | None = None) -> list[Trajectory]:
    """One clip per seed: it starts after a seeded 0..start_max unrecorded steps; with
    `act_dim`, the policy samples with noise drawn from the seed (a clip is a function of the
    policy and its seed alone)."""
    tasks = []
    for seed in map(int, seeds):
        skip, noise = clip_plan(seed, start_max, clip_length, act_dim)
        tasks.append(ClipTask(seed, skip, clip_length, noise, policy_version, env_name))
    run_lockstep(envs, tasks, policy)
    return [t.trajectory for t in tasks]


def clip_plan(seed: int, start_max: int, clip_length: int,
              act_dim: int | None) -> tuple[int, np.ndarray | None]:
    """A seed's clip: its unrecorded lead-in (0..start_max steps) and the policy noise of the
    lead-in and the clip (None without `act_dim`: the policy's mean)."""
    skip = int(np.random.default_rng(seed).integers(0, start_max + 1))
    if act_dim is None:
        return skip, None
    gen = torch.Generator().manual_seed(seed)
    return skip, torch.randn((skip + clip_length, act_dim), generator=gen).numpy()


def rollout_clips_with_lead_ins(envs: Sequence[ConstrainedEnv], policy: BatchPolicy,
                                seeds: Sequence[int], *, clip_length: int, start_max: int,
                                policy_version: int, env_name: str,
                                act_dim: int | None = None) -> list[tuple[Trajectory, int]]:
    """`rollout_clips`' clips with their lead-ins recorded: per seed, the trajectory from the
    episode's start to the clip's end and the clip's first step in it. Where the episode does
    not end inside the lead-in, trajectory[skip:] is that seed's clip, step for step."""
    tasks, skips = [], []
    for seed in map(int, seeds):
        skip, noise = clip_plan(seed, start_max, clip_length, act_dim)
        tasks.append(ClipTask(seed, 0, skip + clip_length, noise, policy_version, env_name))
        skips.append(skip)
    run_lockstep(envs, tasks, policy)
    return [(t.trajectory, skip) for t, skip in zip(tasks, skips)]


class LocalRollout:
    """Clips from an actor's weights, in this process (the Ray rollout workers wrap the same)."""

    def __init__(self, cfg: ExperimentConfig,
                 actor_factory: Callable[[], torch.nn.Module] | None = None):
        self.cfg = cfg
        self.env = make_experiment_env(cfg)
        # Every call loads the weights it is given: the initial ones are never used, and
        # drawing them must not shift the caller's random numbers (an in-process rollout and
        # a Ray worker must leave the trainer's torch RNG alike).
        with torch.random.fork_rng(devices=[]):
            if actor_factory is None:  # the Lagrangian SAC actor of the experiment's task
                from cbrlhf_core.lower.sac import Actor

                space = self.env.action_space
                self.actor = Actor(self.env.observation_space.shape[0], space.shape[0],
                                   cfg.sac.hidden, space.low, space.high)
            else:
                self.actor = actor_factory()
        self._lanes: list = []  # simulators for clips in lockstep, made on first use
        self._branch_envs: list = []  # simulators for counterfactual rollouts, made on first use

    def __call__(self, actor_state: dict, policy_version: int,
                 seeds: Sequence[int]) -> list[Trajectory]:
        self.actor.load_state_dict(actor_state)
        fb = self.cfg.feedback
        return rollout_clips(grow_lanes(self._lanes, len(seeds), self.cfg),
                             actor_policy(self.actor), seeds,
                             clip_length=fb.clip_length,
                             start_max=fb.start_max(self.cfg.episode_steps),
                             policy_version=policy_version, env_name=self.cfg.env,
                             act_dim=self.env.action_space.shape[0])

    def score_differences(self, actor_state: dict, models: Sequence[torch.nn.Module],
                          points: ScorePoints, *, gamma: float, horizon: int,
                          rollouts: int) -> np.ndarray:
        """M(s,a) - E M(s,a') of the models' last layers at each point, by `rollouts` pairs of
        counterfactual rollouts of the actor (upper/rollout_scores.py): (points, dims)."""
        self.actor.load_state_dict(actor_state)
        while len(self._branch_envs) < rollouts:
            self._branch_envs.append(make_experiment_env(self.cfg))
            self._branch_envs[-1].reset(seed=len(self._branch_envs))
        return counterfactual_scores(self._branch_envs[:rollouts], self.actor, models, points,
                                     gamma=gamma, horizon=horizon)

    def close(self) -> None:
        self.env.close()
        for env in self._lanes + self._branch_envs:
            env.close()
