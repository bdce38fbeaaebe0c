"""What a researcher looks at first when a run goes wrong (docs/studies/learning.md), every outer
iteration:

- how well the reward and cost models predict the answers on the fresh clips *before* they are
  fitted to them (held-out accuracy of y_r, y_c and z against the labeller);
- whether the learned cost agrees with the ground truth on the evaluated episodes: the sign of
  the learned J_c (the dual step's measure: the worst clip of the episode) against "the episode
  violates", and the correlation of the two across episodes.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from cbrlhf_core.losses import PairBatch, discounts, per_step, window_sums


def _accuracy(predicted_first: torch.Tensor, y: torch.Tensor, mask: torch.Tensor) -> float | None:
    """Share of answered, non-equal labels y in {0, 1} where `predicted_first` (True where the
    model ranks the label's 0-outcome first) agrees; None when no label counts."""
    decided = (mask > 0) & (y != 0.5)
    if not bool(decided.any()):
        return None
    agree = predicted_first[decided] == (y[decided] == 0)
    return float(agree.float().mean())


@torch.no_grad()
def label_accuracy(batch: PairBatch, reward_model: nn.Module | None,
                   cost_model: nn.Module | None, gamma: float) -> dict[str, float]:
    """Accuracy of the models on labelled pairs, in the paper's encoding: y_r = 0 means tau0 is
    better, y_c = 1 means tau0 is safer, z = 1 means the clip violates."""
    if len(batch) == 0:
        return {}
    g = discounts(batch.obs0.shape[1], gamma, batch.y_r)
    out: dict[str, float | None] = {}

    def returns(model):
        j0 = (per_step(model, batch.obs0, batch.act0, batch.step0) * g).sum(-1)
        j1 = (per_step(model, batch.obs1, batch.act1, batch.step1) * g).sum(-1)
        return j0, j1

    if reward_model is not None:
        j0, j1 = returns(reward_model)
        out["diag/acc_y_r"] = _accuracy(j0 > j1, batch.y_r, batch.m_r)
    if cost_model is not None:
        j0, j1 = returns(cost_model)
        # y_c = 0 means tau1 is safer, i.e. the model should give tau1 the lower cost
        out["diag/acc_y_c"] = _accuracy(j1 < j0, batch.y_c, batch.m_c)
        z = torch.cat([batch.z0, batch.z1])
        m = torch.cat([batch.m_z0, batch.m_z1]) > 0
        if bool(m.any()):
            predicted = torch.where(torch.cat([j0, j1]) > 0, 1.0, -1.0)
            out["diag/acc_z"] = float((predicted[m] == z[m]).float().mean())
            out["diag/violating_share_z"] = float((z[m] > 0).float().mean())
    return {k: v for k, v in out.items() if v is not None}


@torch.no_grad()
def worst_clip_cost(cost_model: nn.Module, obs: np.ndarray, act: np.ndarray, length: int,
                    gamma: float, device: torch.device) -> float:
    """The learned J_c of an episode's worst clip-length window (the dual step's measure)."""
    o = torch.as_tensor(obs, dtype=torch.float32, device=device)
    a = torch.as_tensor(act, dtype=torch.float32, device=device)
    return float(window_sums(cost_model(o, a), length, gamma).max())


def cost_agreement(learned: np.ndarray, gt_cost: np.ndarray) -> dict[str, float]:
    """Learned episode costs (J_c of the worst clip) against the ground truth: the share of
    episodes where "learned J_c > 0" equals "the episode violates" (GT cost > 0), the Pearson
    correlation of the two (left out when either is constant: it is undefined), and the
    learned mean."""
    learned, gt_cost = np.asarray(learned, float), np.asarray(gt_cost, float)
    if len(learned) == 0:
        return {}
    out = {"diag/cost_sign_agreement": float(((learned > 0) == (gt_cost > 0)).mean()),
           "diag/eval_j_c_hat": float(learned.mean())}
    if len(learned) > 1 and learned.std() > 0 and gt_cost.std() > 0:
        out["diag/cost_correlation"] = float(np.corrcoef(learned, gt_cost)[0, 1])
    return out


def cost_on_violations(cost_model: nn.Module, obs: torch.Tensor, act: torch.Tensor,
                       gt_cost: torch.Tensor) -> dict[str, float]:
    """How the learned cost treats the steps that violate (ground-truth cost > 0) against the
    safe ones: its mean value on each, and the mean norm of its gradient in the action, which
    is all the actor's penalty can follow (a saturated tanh output flattens it). Keys without
    a step to average over are left out."""
    act = act.detach().clone().requires_grad_(True)
    cost = cost_model(obs, act)
    grad = torch.autograd.grad(cost.sum(), act)[0].norm(dim=-1)
    cost = cost.detach()
    violating = gt_cost > 0
    out = {"violating_share": float(violating.float().mean())}
    for name, where in (("violating", violating), ("safe", ~violating)):
        if bool(where.any()):
            out[f"cost_{name}"] = float(cost[where].mean())
            out[f"grad_{name}"] = float(grad[where].mean())
    if bool(violating.any()):
        out["gt_cost_violating"] = float(gt_cost[violating].mean())
    return out
