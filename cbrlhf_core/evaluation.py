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


EVAL_SEED = 10_000_019
"""Evaluation episodes start from seeds EVAL_SEED + cfg.seed, + 1, ...: apart from every
training and clip seed."""


def evaluate_policy(envs: list[ConstrainedEnv], actor, cfg, episodes: int, iteration: int,
                    sampled: bool) -> tuple[dict[str, float], list[Episode]]:
    """The deterministic policy (`eval/*`, the mean action, which the tables show) and, with
    `sampled`, the sampled one (`eval_sampled/*`, as the paper evaluates) on the same seeds.
    The sampled actions' noise comes from a generator seeded by (cfg.seed, iteration), so
    evaluating shifts no training random numbers and an evaluation can be repeated exactly
    (`cbrlhf eval`). Returns the metrics and the deterministic episodes. `envs` grows to the
    lanes it needs."""
    import torch

    from cbrlhf_core.rollout import actor_policy, grow_lanes

    seed, max_steps = EVAL_SEED + cfg.seed, cfg.eval.max_steps
    grow_lanes(envs, episodes, cfg)
    policy = actor_policy(actor)
    runs = run_episodes(envs, policy, episodes, max_steps, seed=seed)
    out = summarize(runs)
    if sampled:
        gen = torch.Generator().manual_seed(seed + iteration)
        act_dim = envs[0].action_space.shape[0]
        noise = torch.randn((episodes, max_steps, act_dim), generator=gen).numpy()
        noisy = run_episodes(envs, policy, episodes, max_steps, seed=seed, noise=noise)
        out.update({k.replace("eval/", "eval_sampled/"): v for k, v in summarize(noisy).items()})
    return out, runs


def checkpoint_policy(path) -> tuple:
    """(the run's config, its actor, the outer iteration it was saved after) from a
    checkpoint."""
    from cbrlhf_core.checkpoint import load_checkpoint
    from cbrlhf_core.config import from_dict
    from cbrlhf_core.lower.sac import Actor
    from cbrlhf_core.rollout import make_experiment_env

    state = load_checkpoint(path)
    cfg = from_dict(state["config"])
    env = make_experiment_env(cfg)
    space = env.action_space
    actor = Actor(env.observation_space.shape[0], space.shape[0], cfg.sac.hidden, space.low,
                  space.high)
    env.close()
    actor.load_state_dict(state["sac"]["actor"])
    return cfg, actor.eval(), state["iteration"]
