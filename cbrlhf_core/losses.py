"""The preference losses of the paper, in its label encoding (algorithm.md section 2).

- eq. 3: L_r = -E[(1-y_r) log s(J_r(t0)-J_r(t1)) + y_r log s(J_r(t1)-J_r(t0))]
- eq. 4: L_c = -E[(1-y_c) log s(J_c(t0)-J_c(t1)) + y_c log s(J_c(t1)-J_c(t0))
                  + log s(z0 J_c(t0)) + log s(z1 J_c(t1))]
y_r = 1 means tau1 is better; y_c = 1 means tau0 is SAFER (the paper's inversion: loss 4 is
written for it); z = 1 means the clip violates the constraint, -1 that it does not. "Equal" is
y = 0.5 (a soft Bradley-Terry target); a skipped answer has mask 0 and adds nothing.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import torch
from torch import Tensor, nn
from torch.nn.functional import logsigmoid


@dataclass
class PairBatch:
    """Labelled pairs (tau0, tau1) as tensors: obs (N, T, ...), actions (N, T, ...).

    step0/step1 (N, T) mark real steps (1) and padding after an early termination (0).
    adv_c*/var_qc*: per-step cost advantage A_c(s_t, a_t) and Var_{a~pi} Q_c(s_t, a) from the
    cost critic; score_r*/score_c*: per clip, sum_h (M - E_a' M) of the reward's and the cost's
    last layer from the successor critic or from rollouts; only the hypergradient needs them.
    state0/state1 (N, T, nq + nv): the MuJoCo state (qpos, then qvel) before each step, from
    which the rollout score estimator restarts the simulator (width 0 where unknown).
    """

    obs0: Tensor
    act0: Tensor
    obs1: Tensor
    act1: Tensor
    y_r: Tensor
    m_r: Tensor
    y_c: Tensor
    m_c: Tensor
    z0: Tensor
    m_z0: Tensor
    z1: Tensor
    m_z1: Tensor
    step0: Tensor | None = None
    step1: Tensor | None = None
    adv_c0: Tensor | None = None
    adv_c1: Tensor | None = None
    var_qc0: Tensor | None = None
    var_qc1: Tensor | None = None
    score_r0: Tensor | None = None
    score_r1: Tensor | None = None
    score_c0: Tensor | None = None
    score_c1: Tensor | None = None
    state0: Tensor | None = None
    state1: Tensor | None = None

    def __len__(self) -> int:
        return self.y_r.shape[0]

    def index(self, idx: Tensor) -> PairBatch:
        return PairBatch(**{f.name: None if getattr(self, f.name) is None
                            else getattr(self, f.name)[idx] for f in fields(self)})

    def concat(self, other: PairBatch) -> PairBatch:
        return PairBatch(**{f.name: None if getattr(self, f.name) is None
                            else torch.cat([getattr(self, f.name), getattr(other, f.name)])
                            for f in fields(self)})

    def to(self, device) -> PairBatch:
        return PairBatch(**{f.name: None if getattr(self, f.name) is None
                            else getattr(self, f.name).to(device) for f in fields(self)})


def discounts(length: int, gamma: float, like: Tensor) -> Tensor:
    return gamma ** torch.arange(length, dtype=like.dtype, device=like.device)


def window_sums(values: Tensor, length: int, gamma: float) -> Tensor:
    """sum_h gamma^h values[t + h] over h < length, for every window start t of a 1-D run of
    per-step values: the J of every clip-length window. A run no longer than `length` is one
    window of its own length."""
    kernel = discounts(min(length, len(values)), gamma, values)
    if len(values) <= length:
        return (values * kernel).sum().view(1)
    return torch.nn.functional.conv1d(values.view(1, 1, -1), kernel.view(1, 1, -1)).view(-1)


def per_step(model: nn.Module, obs: Tensor, act: Tensor, step_mask: Tensor | None) -> Tensor:
    out = model(obs, act)
    return out if step_mask is None else out * step_mask


def preference_loglik(j0: Tensor, j1: Tensor, y: Tensor, mask: Tensor) -> Tensor:
    """(1-y) log s(j0 - j1) + y log s(j1 - j0), per pair, 0 where the answer was skipped."""
    d = j0 - j1
    return mask * ((1 - y) * logsigmoid(d) + y * logsigmoid(-d))


def violation_loglik(j: Tensor, z: Tensor, mask: Tensor) -> Tensor:
    """log s(z J_c): calibrates the cost so that J_c(tau) > 0 iff tau violates (threshold 0)."""
    return mask * logsigmoid(z * j)


def clip_returns(batch: PairBatch, model, gamma: float) -> tuple[Tensor, Tensor]:
    """J(tau0), J(tau1): each clip's discounted sum of `model`'s per-step values. `model` is any
    (obs, act) -> per-step value: a model, or one that maps each member to its own slice."""
    g = discounts(batch.obs0.shape[batch.y_r.dim()], gamma, batch.y_r)  # (..., N, T, ...)
    return ((per_step(model, batch.obs0, batch.act0, batch.step0) * g).sum(-1),
            (per_step(model, batch.obs1, batch.act1, batch.step1) * g).sum(-1))


def reward_loglik(batch: PairBatch, reward_model, gamma: float) -> dict[str, Tensor]:
    """The bracket of eq. 3 per pair (`f_r`) and the clips' learned returns."""
    j_r0, j_r1 = clip_returns(batch, reward_model, gamma)
    return {"f_r": preference_loglik(j_r0, j_r1, batch.y_r, batch.m_r), "j_r0": j_r0, "j_r1": j_r1}


def cost_loglik(batch: PairBatch, cost_model, gamma: float) -> dict[str, Tensor]:
    """The bracket of eq. 4 per pair, as its preference part `f_c` and violation part `f_z`."""
    j_c0, j_c1 = clip_returns(batch, cost_model, gamma)
    f_c = preference_loglik(j_c0, j_c1, batch.y_c, batch.m_c)
    f_z = violation_loglik(j_c0, batch.z0, batch.m_z0) + violation_loglik(j_c1, batch.z1, batch.m_z1)
    return {"f_c": f_c, "f_z": f_z, "j_c0": j_c0, "j_c1": j_c1}


def log_likelihood(
    batch: PairBatch, reward_model: nn.Module, cost_model: nn.Module | None, gamma: float
) -> tuple[Tensor, dict[str, Tensor]]:
    """f(tau0, tau1) per pair: the bracket of eq. 3 plus, with a cost model, that of eq. 4."""
    parts = reward_loglik(batch, reward_model, gamma)
    if cost_model is None:
        return parts["f_r"], parts
    parts.update(cost_loglik(batch, cost_model, gamma))
    return parts["f_r"] + parts["f_c"] + parts["f_z"], parts


def questions(batch: PairBatch, parts: dict[str, Tensor]) -> list[tuple[Tensor, Tensor]]:
    """Each question's log-likelihood per pair and its answer mask: y_r, and with a cost
    model y_c, z0 and z1 (`parts` from log_likelihood or its pieces)."""
    out = [(parts["f_r"], batch.m_r)] if "f_r" in parts else []
    if "f_c" in parts:
        out += [(parts["f_c"], batch.m_c),
                (violation_loglik(parts["j_c0"], batch.z0, batch.m_z0), batch.m_z0),
                (violation_loglik(parts["j_c1"], batch.z1, batch.m_z1), batch.m_z1)]
    return out


def answered_mean(batch: PairBatch, parts: dict[str, Tensor]) -> Tensor:
    """The log-likelihood that F = L_r + L_c is minus: each question's mean over the pairs
    that answered it, summed over the questions. The one normalisation of the upper level:
    the direct term, the score terms' weights (upper/estimators.reinforce_weights) and the
    logged losses all use it. An unanswered question adds nothing (a skipped y_r is no
    perfect fit); with every answer given it is the mean of f over the pairs. Over the last
    axis: (..., N) gives (...)."""
    total = 0.0
    for f_q, m_q in questions(batch, parts):
        total = total + f_q.sum(-1) / m_q.sum(-1).clamp(min=1)
    return total


def reward_loss(batch: PairBatch, reward_model: nn.Module, gamma: float = 1.0) -> Tensor:
    """Eq. 3, averaged over the pairs whose y_r was answered."""
    return -answered_mean(batch, reward_loglik(batch, reward_model, gamma))


def cost_loss(batch: PairBatch, cost_model: nn.Module, gamma: float = 1.0) -> Tensor:
    """Eq. 4, each of its questions (y_c, z0, z1) averaged over the pairs that answered it."""
    return -answered_mean(batch, cost_loglik(batch, cost_model, gamma))
