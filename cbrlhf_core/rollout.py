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

Policy = Callable[[np.ndarray], np.ndarray]


def make_experiment_env(cfg: ExperimentConfig, **kwargs) -> ConstrainedEnv:
    return make_env(cfg.env, cfg.cost.spec(cfg.env), max_episode_steps=cfg.episode_steps, **kwargs)


def rollout_clip(env: ConstrainedEnv, policy: Policy, *, seed: int, clip_length: int,
                 skip_steps: int, policy_version: int, env_name: str) -> Trajectory:
    obs, _ = env.reset(seed=seed)
    env.action_space.seed(seed)
    for _ in range(skip_steps):
        obs, _, terminated, truncated, _ = env.step(policy(obs))
        if terminated or truncated:  # too short an episode for this start: start over, recorded
            obs, _ = env.reset(seed=seed + 1)
            skip_steps = 0
            break
    observations, actions, rewards, costs, qpos, qvel = [], [], [], [], [], []
    terminated = False
    for _ in range(clip_length):
        q, v = env.get_state()
        qpos.append(q)
        qvel.append(v)
        action = policy(obs)
        observations.append(obs)
        actions.append(action)
        obs, reward, terminated, truncated, info = env.step(action)
        rewards.append(reward)
        costs.append(info["cost"])
        if terminated or truncated:
            break
    q, v = env.get_state()
    qpos.append(q)
    qvel.append(v)
    return Trajectory(
        env=env_name, obs=np.asarray(observations, dtype=np.float32),
        actions=np.asarray(actions, dtype=np.float32),
        rewards=np.asarray(rewards, dtype=np.float64), costs=np.asarray(costs, dtype=np.float64),
        qpos=np.asarray(qpos), qvel=np.asarray(qvel), seed=seed, policy_version=policy_version,
        start_step=skip_steps, terminated=bool(terminated))


class LocalRollout:
    """Clips from an actor's weights, in this process (the Ray rollout workers wrap the same)."""

    def __init__(self, cfg: ExperimentConfig,
                 actor_factory: Callable[[], torch.nn.Module] | None = None):
        self.cfg = cfg
        self.env = make_experiment_env(cfg)
        if actor_factory is None:  # the Lagrangian SAC actor of the experiment's task
            from cbrlhf_core.lower.sac import Actor

            space = self.env.action_space
            self.actor = Actor(self.env.observation_space.shape[0], space.shape[0],
                               cfg.sac.hidden, space.low, space.high)
        else:
            self.actor = actor_factory()
        self._branch_envs: list = []  # simulators for counterfactual rollouts, made on first use

    def __call__(self, actor_state: dict, policy_version: int,
                 seeds: Sequence[int]) -> list[Trajectory]:
        self.actor.load_state_dict(actor_state)
        fb = self.cfg.feedback
        out = []
        for seed in seeds:
            gen = torch.Generator().manual_seed(int(seed))
            start_max = fb.start_max(self.cfg.episode_steps)
            skip = int(np.random.default_rng(int(seed)).integers(0, start_max + 1))

            @torch.no_grad()
            def policy(obs, gen=gen):
                o = torch.as_tensor(obs, dtype=torch.float32).unsqueeze(0)
                return self.actor.sample(o, generator=gen)[0][0].numpy()

            out.append(rollout_clip(self.env, policy, seed=int(seed),
                                    clip_length=fb.clip_length, skip_steps=skip,
                                    policy_version=policy_version, env_name=self.cfg.env))
        return out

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
        for env in self._branch_envs:
            env.close()
