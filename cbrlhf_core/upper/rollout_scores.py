"""Counterfactual rollouts from stored MuJoCo states: the score terms of grad F by simulation.

The score terms need, per clip, sum_h (M(s_h, a_h) - E_{a'~pi} M(s_h, a')) with M the
successor gradient of a model's parameters (algorithm.md section 4). From a stored state the
simulator is restored twice per rollout: once the taken action a_h is applied, once an action
a' ~ pi(s_h); then the current policy acts for `horizon` steps with the same noise in both
branches (common random numbers, so most of the two futures' variance cancels). The
difference of the branches' sums of gamma^t g(s_t, a_t), g the gradient of the model's value,
estimates M(s_h, a_h) - E M(s_h, a') without bias up to the truncation: gamma^horizon of the
tail is left out, less in practice since the paired branches' futures become alike.

Coverage: theta = each model's last layer (its output weights and bias), as for the learned
successor critic (upper/successor.py), where g(s, a) is the last hidden layer's features times
the output's derivative and costs no backward pass. The other layers get only the direct term.

Cost: a clip's score sum is estimated from `points` of its steps drawn uniformly without
replacement (sum = (T / points) x the sampled steps' sum, unbiased), each with `rollouts`
pairs of `horizon` steps: per clip 2 x points x rollouts x horizon simulator steps. Every
random number comes from the point's seed, so the result is a function of (policy, models,
points): a retried or redistributed task (the Ray rollout workers) reproduces it.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor, nn

from cbrlhf_core.losses import PairBatch
from cbrlhf_core.models.networks import StateActionModel
from cbrlhf_core.upper.successor import last_layer_gradient, last_layer_params


@dataclass
class ScorePoints:
    """Visited (state, action) pairs to estimate M(s,a) - E M(s,a') at: the simulator's state
    before the step (qpos, qvel), the action taken, and each point's seed."""

    qpos: np.ndarray  # (P, nq)
    qvel: np.ndarray  # (P, nv)
    action: np.ndarray  # (P, act_dim)
    seed: np.ndarray  # (P,) int64

    def __len__(self) -> int:
        return len(self.seed)

    def part(self, idx: Sequence[int] | slice) -> ScorePoints:
        return ScorePoints(self.qpos[idx], self.qvel[idx], self.action[idx], self.seed[idx])


@dataclass
class PointSelection:
    """Which clip each point belongs to, and its weight in that clip's score sum."""

    points: ScorePoints
    clip: np.ndarray  # (P,) index into the stacked clips [tau0 of each pair; tau1 of each pair]
    weight: np.ndarray  # (P,) valid steps of the clip / points drawn from it
    clips: int


def select_points(batch: PairBatch, nq: int, per_clip: int, seed: int) -> PointSelection:
    """Up to `per_clip` steps of every clip of `batch` (both sides), drawn uniformly without
    replacement from its real steps; `batch.state*` holds the MuJoCo state before each step."""
    if batch.state0 is None or batch.state0.shape[-1] <= nq:
        raise ValueError("the rollout score estimator needs the clips' MuJoCo states, and these "
                         "pairs have none (clips of a MuJoCo task keep qpos/qvel per step)")
    n, length = batch.obs0.shape[:2]
    state = torch.cat([batch.state0, batch.state1]).cpu().numpy()
    act = torch.cat([batch.act0, batch.act1]).cpu().numpy()
    steps = (np.ones((2 * n, length), np.float32) if batch.step0 is None else
             torch.cat([batch.step0, batch.step1]).cpu().numpy())
    rng = np.random.default_rng(seed)
    clip, step, weight = [], [], []
    for i in range(2 * n):
        valid = np.flatnonzero(steps[i] > 0)
        chosen = np.sort(rng.choice(valid, size=min(per_clip, len(valid)), replace=False))
        clip += [i] * len(chosen)
        step += chosen.tolist()
        weight += [len(valid) / len(chosen)] * len(chosen)
    clip_a, step_a = np.asarray(clip, np.int64), np.asarray(step, np.int64)
    rows = state[clip_a, step_a]
    seeds = rng.integers(0, 2**62, size=len(clip_a), dtype=np.int64)
    points = ScorePoints(rows[:, :nq], rows[:, nq:], act[clip_a, step_a], seeds)
    return PointSelection(points, clip_a, np.asarray(weight, np.float64), 2 * n)


def clip_score_sums(selection: PointSelection, values: np.ndarray) -> np.ndarray:
    """Per clip, the weighted sum of its points' M - E M estimates: (clips, dim)."""
    out = np.zeros((selection.clips, values.shape[-1]), np.float64)
    np.add.at(out, selection.clip, values * selection.weight[:, None])
    return out


@torch.no_grad()
def rollout_score_differences(envs: list, actor: nn.Module, models: Sequence[StateActionModel],
                              qpos, qvel, action: Tensor, *, gamma: float, horizon: int,
                              seed: int) -> list[Tensor]:
    """For each of len(envs) rollouts r, from (qpos, qvel): d_r = sum_t gamma^t g(s_t, a_t)
    [taken action first] - the same [a'_r ~ pi(s) first], with common random numbers after the
    first step; one (rollouts, dim) tensor per model, g its last layer's gradient. mean_r d_r
    estimates M(s, a) - E_{a'~pi} M(s, a'); an episode that ends stops adding."""
    device = action.device
    bases = [env.unwrapped for env in envs]
    n = len(bases)

    def branch(first_action: Tensor) -> list[Tensor]:
        noise = torch.Generator(device=device).manual_seed(seed + 1)  # shared by both branches
        obs = []
        for base in bases:
            base.set_state(qpos, qvel)
            obs.append(base._get_obs())
        obs_t = torch.as_tensor(np.asarray(obs), dtype=torch.float32, device=device)
        act = first_action
        alive = torch.ones(n, device=device)
        totals: list[Tensor | None] = [None] * len(models)
        for t in range(horizon):
            w = (alive * gamma**t).unsqueeze(-1)
            for j, model in enumerate(models):
                g = last_layer_gradient(model, obs_t, act) * w
                totals[j] = g if totals[j] is None else totals[j] + g
            out = [base.step(a) for base, a in zip(bases, act.cpu().numpy())]
            obs_t = torch.as_tensor(np.asarray([o[0] for o in out]), dtype=torch.float32,
                                    device=device)
            alive = alive * torch.as_tensor([0.0 if o[2] else 1.0 for o in out], device=device)
            if not bool(alive.any()):
                break
            act, _ = actor.sample(obs_t, generator=noise)
        return totals

    taken = branch(action.reshape(1, -1).expand(n, -1))
    bases[0].set_state(qpos, qvel)
    s = torch.as_tensor(np.asarray([bases[0]._get_obs()]), dtype=torch.float32, device=device)
    first = torch.Generator(device=device).manual_seed(seed)
    other, _ = actor.sample(s.expand(n, -1), generator=first)
    return [a - b for a, b in zip(taken, branch(other))]


def counterfactual_scores(envs: list, actor: nn.Module, models: Sequence[StateActionModel],
                          points: ScorePoints, *, gamma: float, horizon: int) -> np.ndarray:
    """mean_r d_r at every point, the models' parts side by side: (P, sum of dims)."""
    out = []
    for i in range(len(points)):
        action = torch.as_tensor(points.action[i], dtype=torch.float32)
        diffs = rollout_score_differences(envs, actor, models, points.qpos[i], points.qvel[i],
                                          action, gamma=gamma, horizon=horizon,
                                          seed=int(points.seed[i]))
        out.append(torch.cat([d.mean(0) for d in diffs]).double().numpy())
    dim = sum(p.numel() for m in models for p in last_layer_params(m))
    return np.stack(out) if out else np.zeros((0, dim))
