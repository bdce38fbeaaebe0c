"""Evaluation of the current policy (paper section 7): N episodes on the ground truth.

cumulative return = GT reward return - GT cost return; violation rate = the fraction of
episodes whose cumulative GT cost is > 0.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cbrlhf_core.envs import ConstrainedEnv
from cbrlhf_core.rollout import Policy


@dataclass
class Episode:
    obs: np.ndarray
    actions: np.ndarray
    reward: float
    cost: float

    @property
    def length(self) -> int:
        return len(self.actions)


def run_episodes(env: ConstrainedEnv, policy: Policy, episodes: int, max_steps: int,
                 seed: int) -> list[Episode]:
    out = []
    for i in range(episodes):
        obs, _ = env.reset(seed=seed + i)
        observations, actions, r_sum, c_sum = [], [], 0.0, 0.0
        for _ in range(max_steps):
            action = policy(obs)
            observations.append(obs)
            actions.append(action)
            obs, reward, terminated, truncated, info = env.step(action)
            r_sum += reward
            c_sum += info["cost"]
            if terminated or truncated:
                break
        out.append(Episode(np.asarray(observations, np.float32), np.asarray(actions, np.float32),
                           r_sum, c_sum))
    return out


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
