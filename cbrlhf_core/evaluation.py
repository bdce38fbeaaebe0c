"""Evaluation of the current policy (paper section 7): N episodes on the ground truth.

cumulative return = GT reward return - GT cost return; violation rate = the fraction of
episodes whose cumulative GT cost is > 0.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from cbrlhf_core.envs import ConstrainedEnv
from cbrlhf_core.rollout import BatchPolicy, Lockstep, run_lockstep


@dataclass
class Episode:
    obs: np.ndarray
    actions: np.ndarray
    reward: float
    cost: float

    @property
    def length(self) -> int:
        return len(self.actions)


class EpisodeTask(Lockstep):
    """One evaluation episode from a seeded reset, up to `max_steps` steps."""

    def __init__(self, seed: int, max_steps: int, noise: np.ndarray | None):
        self.seed, self.max_steps, self.noise = seed, max_steps, noise
        self.obs_list: list[np.ndarray] = []
        self.actions: list[np.ndarray] = []
        self.reward = self.cost = 0.0

    def start(self, env: ConstrainedEnv) -> np.ndarray:
        self.obs, _ = env.reset(seed=self.seed)
        return self.obs

    def step(self, env: ConstrainedEnv, action: np.ndarray) -> np.ndarray | None:
        self.obs_list.append(self.obs)
        self.actions.append(action)
        self.obs, reward, terminated, truncated, info = env.step(action)
        self.reward += reward
        self.cost += info["cost"]
        done = terminated or truncated or len(self.actions) == self.max_steps
        return None if done else self.obs

    def episode(self) -> Episode:
        return Episode(np.asarray(self.obs_list, np.float32), np.asarray(self.actions, np.float32),
                       self.reward, self.cost)


def run_episodes(envs: Sequence[ConstrainedEnv], policy: BatchPolicy, episodes: int,
                 max_steps: int, seed: int, noise: np.ndarray | None = None) -> list[Episode]:
    """Episodes seeded seed, seed + 1, ..., in lockstep on `envs`; `noise` (episodes,
    max_steps, act_dim) makes the policy sample, None takes its mean."""
    tasks = [EpisodeTask(seed + i, max_steps, None if noise is None else noise[i])
             for i in range(episodes)]
    run_lockstep(envs, tasks, policy)
    return [t.episode() for t in tasks]


def summarize(episodes: list[Episode]) -> dict[str, float]:
    rewards = np.asarray([e.reward for e in episodes])
    costs = np.asarray([e.cost for e in episodes])
    returns = rewards - costs
    return {
        "eval/return": float(returns.mean()),
        "eval/return_std": float(returns.std()),
        "eval/reward_return": float(rewards.mean()),
        "eval/cost_return": float(costs.mean()),
        "eval/violation_rate": float((costs > 0).mean()),
        "eval/episode_length": float(np.mean([e.length for e in episodes])),
        "eval/episodes": float(len(episodes)),
    }
