"""Evaluation of the current policy (paper section 7): N episodes on the ground truth.

cumulative return = GT reward return - GT cost return; violation rate = the fraction of
episodes whose cumulative GT cost is > 0.
"""

from __future__ import annotations

import numpy as np

from cbrlhf_core.envs import ConstrainedEnv
from cbrlhf_core.rollout import Policy


def evaluate(env: ConstrainedEnv, policy: Policy, episodes: int, max_steps: int,
             seed: int) -> dict[str, float]:
    rewards, costs, lengths = [], [], []
    for i in range(episodes):
        obs, _ = env.reset(seed=seed + i)
        r_sum, c_sum, steps = 0.0, 0.0, 0
        for steps in range(1, max_steps + 1):  # noqa: B007 (steps is read after the loop)
            obs, reward, terminated, truncated, info = env.step(policy(obs))
            r_sum += reward
            c_sum += info["cost"]
            if terminated or truncated:
                break
        rewards.append(r_sum)
        costs.append(c_sum)
        lengths.append(steps)
    rewards_a, costs_a = np.asarray(rewards), np.asarray(costs)
    returns = rewards_a - costs_a
    return {
        "eval/return": float(returns.mean()),
        "eval/return_std": float(returns.std()),
        "eval/reward_return": float(rewards_a.mean()),
        "eval/cost_return": float(costs_a.mean()),
        "eval/violation_rate": float((costs_a > 0).mean()),
        "eval/episode_length": float(np.mean(lengths)),
        "eval/episodes": float(episodes),
    }
