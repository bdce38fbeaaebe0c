"""The upper level's gradient, one strategy per kind (algorithm.md sections 3-4, 6).

Each strategy fills the `.grad` of the reward and cost models' parameters for one upper-level
step and reports what it measured; the trainer owns the loop around it (the step sizes
alpha_k, beta_k, the label window, the optimisers). `AlgorithmSpec.upper_step` names one:

Every step logs F, L_r and L_c on the labelled minibatch of its direct term; the hypergradient
also logs them on the iteration's fresh pairs (`F_fresh`, `L_r_fresh`, `L_c_fresh`).

- `BradleyTerryStep`: the direct gradient of F = L_r + L_c (eq. 3-5) on a minibatch of labels
  -- PEBBLE and Safe RLHF;
- `HypergradientStep`: F through the soft-optimal policy and, with a cost model, through the
  dual solution lambda* (eq. 7-10 with Proposition 1), from the fresh pairs of the current
  policy -- CB-RLHF, and PARL (no cost: no lambda, so H = grad F).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import torch
from torch import Tensor, nn

from cbrlhf_core.config import UpperConfig
from cbrlhf_core.data.replay import ConstraintWindows
from cbrlhf_core.losses import (
    PairBatch,
    answered_mean,
    cost_loglik,
    discounts,
    log_likelihood,
    per_step,
    reward_loglik,
)
from cbrlhf_core.lower.sac import LagrangianSAC
from cbrlhf_core.upper.estimators import (
    assign_flat_grad,
    constraint_value,
    estimate_upper_terms,
    flat_grad,
    loss_stats,
)
from cbrlhf_core.upper.hypergradient import SUBDIFFERENTIAL, combine


def _members_fitted_alone(model: nn.Module | None, fit: str) -> int:
    """How many minibatches `model` takes per step: one per member when an ensemble fits
    member by member, else one."""
    return model.ensemble if model is not None and fit == "members" else 1


class BradleyTerryStep:
    """The direct gradient of F on the labelled minibatch.

    An ensemble with `ensemble_fit="members"` fits as B-Pref's does: member j has its own loss
    on its own minibatch (`minibatches` of them are drawn per step, slice j for member j), so
    the members agree where labels are dense and differ where they are scarce -- what PEBBLE's
    disagreement sampling reads. The policy still sees the members' mean. F, L_r and L_c are
    then the members' mean losses on their own minibatches."""

    def __init__(self, reward_model: nn.Module, cost_model: nn.Module | None, gamma: float,
                 reward_fit: str = "members", cost_fit: str = "members"):
        self.reward_model, self.cost_model, self.gamma = reward_model, cost_model, gamma
        self.reward_members = _members_fitted_alone(reward_model, reward_fit)
        self.cost_members = _members_fitted_alone(cost_model, cost_fit)
        self.minibatches = max(self.reward_members, self.cost_members)

    def prepare(self, fresh: PairBatch, eps: float, iteration: int) -> None:
        """Once per outer iteration, before the steps (nothing to prepare here)."""

    def gradients(self, direct: PairBatch) -> dict[str, float]:
        """`direct`: one minibatch (N, ...), or with `minibatches` > 1 one per member
        (minibatches, N, ...)."""
        if self.minibatches == 1:
            _, parts = log_likelihood(direct, self.reward_model, self.cost_model, self.gamma)
            (-answered_mean(direct, parts)).backward()
            return loss_stats(direct, parts, self.cost_model is not None)
        loss, stats = 0.0, {}
        for model, members, part in ((self.reward_model, self.reward_members, "r"),
                                     (self.cost_model, self.cost_members, "c")):
            if model is None:
                continue
            own = direct.index(slice(0, members))
            value = model.each_member if members > 1 else _first_slice(model)
            loglik = (reward_loglik if part == "r" else cost_loglik)(own, value, self.gamma)
            per_member = answered_mean(own, loglik)  # (members,)
            loss = loss - per_member.sum()  # each member's loss, summed over members
            stats[f"L_{part}"] = float(-per_member.detach().mean())
        loss.backward()
        stats["F"] = stats["L_r"] + stats.get("L_c", 0.0)
        return stats

    def summary(self, steps: int) -> dict[str, float]:
        return {}


def _first_slice(model: nn.Module):
    """A model without members of its own fitted beside an ensemble: it reads slice 0."""
    return lambda obs, act: model(obs[:1], act[:1])


ScoreSums = Callable[[PairBatch, int], dict[str, Tensor]]
"""(fresh pairs, iteration) -> their last layers' score sums, as PairBatch's score_r*/score_c*
fields: from the learned successor critic, or from counterfactual rollouts."""


class HypergradientStep:
    """The hypergradient of F from the fresh pairs of the current policy; without fresh pairs
    (every label timed out) there is nothing to differentiate through the policy, and the step
    is the direct Bradley-Terry gradient. `score_sums` supplies the score terms of the
    estimators that compute them outside the batch ("successor", "rollout")."""

    def __init__(self, reward_model: nn.Module, cost_model: nn.Module | None,
                 sac: LagrangianSAC, cfg: UpperConfig, gamma: float, score_estimator: str,
                 j_c_hat, score_sums: ScoreSums | None = None,
                 constraint_windows: Callable[[], ConstraintWindows | None] | None = None):
        self.reward_model, self.cost_model, self.sac = reward_model, cost_model, sac
        self.score_sums = score_sums
        # () -> the windows the dual step measures J_c on ("clips-worst"), so that lambda* is
        # differentiated for the constraint lambda solves; None: J_c of the fresh clips
        self.constraint_windows = constraint_windows
        self.cfg, self.gamma, self.score_estimator = cfg, gamma, score_estimator
        self.j_c_hat = j_c_hat  # () -> float: the dual step's measure of J_c(pi)
        # the hypergradient is of the ensemble mean (the model the policy optimises), so an
        # ensemble fits through its mean here, one minibatch per step
        self.direct_only = BradleyTerryStep(reward_model, cost_model, gamma, "mean", "mean")
        self.minibatches = 1
        self.params_r = list(reward_model.parameters())
        self.params_c = list(cost_model.parameters()) if cost_model is not None else []

    def prepare(self, fresh: PairBatch, eps: float, iteration: int) -> None:
        self.eps, self.last = eps, {}
        self.counts = {"phi": 0, "psi": 0, "clipped": 0}
        self.fresh = fresh if len(fresh) > 0 else None
        self.j_c = 0.0
        self.constraint, self.constraint_stats = None, {}
        if self.fresh is not None and self.cost_model is not None:
            samples = self.cfg.action_samples
            adv0, var0 = self.sac.cost_advantage(fresh.obs0, fresh.act0, samples)
            adv1, var1 = self.sac.cost_advantage(fresh.obs1, fresh.act1, samples)
            self.fresh = dataclasses.replace(
                fresh, adv_c0=adv0 * fresh.step0, adv_c1=adv1 * fresh.step1,
                var_qc0=var0 * fresh.step0, var_qc1=var1 * fresh.step1)
            self.j_c = self.j_c_hat()  # nu = -J_c(pi) on the boundary
            if self.constraint_windows is not None:
                self.constraint = self.constraint_windows()
                self.constraint_stats = self._constraint_difference(self.fresh)
        self.score_norms = {}
        if self.fresh is not None and self.score_sums is not None:
            sums = self.score_sums(fresh, iteration)
            self.fresh = dataclasses.replace(self.fresh, **sums)
            for part, name in (("r", "reward"), ("c", "cost")):
                if f"score_{part}0" in sums:  # the clips' mean score-sum norm, per model
                    both = torch.cat([sums[f"score_{part}0"], sums[f"score_{part}1"]])
                    self.score_norms[f"upper/score_norm_{name}"] = float(both.norm(dim=-1).mean())

    def gradients(self, direct: PairBatch) -> dict[str, float]:
        if self.fresh is None:
            return self.direct_only.gradients(direct)
        terms, stats = estimate_upper_terms(
            self.fresh, self.reward_model, self.cost_model, alpha=self.sac.alpha,
            lam=self.sac.lam, gamma=self.gamma, j_c=self.j_c,
            score_estimator=self.score_estimator, direct=direct, constraint=self.constraint)
        if self.cost_model is None:  # no constraint, no lambda*: H = grad F through pi
            assign_flat_grad(self.params_r, terms.grad_F_phi)
            self.last = {"upper/norm_grad_F_phi": float(terms.grad_F_phi.norm())}
            return stats
        if not self.cfg.lambda_path:  # upper.lambda_path=off: grad F through pi alone
            assign_flat_grad(self.params_r, terms.grad_F_phi)
            assign_flat_grad(self.params_c, terms.grad_F_psi)
            self.last = {"upper/norm_grad_F_phi": float(terms.grad_F_phi.norm()),
                         "upper/norm_grad_F_psi": float(terms.grad_F_psi.norm()),
                         "upper/grad_F_lambda": terms.grad_F_lambda}
            return stats
        hyper = combine(terms, eps=self.eps, curvature_floor=self.cfg.curvature_floor,
                        lambda_capped=self.sac.lambda_capped,
                        # over the iteration's steps at most one step's worth of the path
                        # through lambda*, as Algorithm 1 takes (algorithm.md section 8, D3)
                        indirect_ratio_max=self.cfg.indirect_ratio_max / self.cfg.updates_per_iter)
        assign_flat_grad(self.params_r, hyper.g_phi)
        assign_flat_grad(self.params_c, hyper.g_psi)
        self.counts["phi"] += hyper.branch_phi == SUBDIFFERENTIAL
        self.counts["psi"] += hyper.branch_psi == SUBDIFFERENTIAL
        self.counts["clipped"] += hyper.indirect_clipped
        self.last = {f"upper/norm_{n}": v for n, v in hyper.norms().items()}
        self.last.update({"upper/norm_grad_F_phi": float(terms.grad_F_phi.norm()),
                          "upper/norm_grad_F_psi": float(terms.grad_F_psi.norm()),
                          "upper/grad_F_lambda": terms.grad_F_lambda,
                          "upper/d2G_dlambda2": terms.d2G_dlambda2,
                          "upper/nu": terms.nu,
                          "upper/kappa_phi": hyper.kappa_phi,
                          "upper/kappa_psi": hyper.kappa_psi,
                          "upper/curvature_floored": float(hyper.curvature_floored)})
        return stats

    def _constraint_difference(self, fresh: PairBatch) -> dict[str, float]:
        """How far grad_psi J_c of the windows lambda solves for (the worst per episode) is from
        that of the fresh clips' mean, which the derivative used before: their cosine and norm
        ratio (docs/algorithm.md, D1)."""
        if self.constraint is None:
            return {}
        obs = torch.cat([fresh.obs0, fresh.obs1])
        act = torch.cat([fresh.act0, fresh.act1])
        mask = None if fresh.step0 is None else torch.cat([fresh.step0, fresh.step1])
        g = discounts(obs.shape[1], self.gamma, obs)
        mean = (per_step(self.cost_model, obs, act, mask) * g).sum(-1).mean()
        g_mean = flat_grad(mean, self.params_c, retain_graph=False)
        g_worst = flat_grad(constraint_value(self.constraint, self.cost_model, self.gamma),
                            self.params_c, retain_graph=False)
        norms = g_mean.norm() * g_worst.norm()
        return {"upper/j_c_grad_cos_worst_mean":
                float(g_mean @ g_worst / norms) if norms > 0 else 0.0,
                "upper/j_c_grad_norm_ratio_worst_mean":
                float(g_worst.norm() / g_mean.norm()) if g_mean.norm() > 0 else 0.0}

    def summary(self, steps: int) -> dict[str, float]:
        """Norms and branch data of the last step; the Proposition 1 branch shares."""
        out = {**self.last, **self.score_norms, **self.constraint_stats}
        if self.fresh is not None and self.cost_model is not None:
            out["upper/subdifferential_phi"] = self.counts["phi"] / steps
            out["upper/subdifferential_psi"] = self.counts["psi"] / steps
            out["upper/indirect_clipped"] = self.counts["clipped"] / steps
        return out


def make_upper_step(kind: str, *, reward_model: nn.Module, cost_model: nn.Module | None,
                    sac: LagrangianSAC, cfg: UpperConfig, gamma: float, score_estimator: str,
                    j_c_hat, reward_fit: str = "members", cost_fit: str = "members",
                    score_sums: ScoreSums | None = None,
                    constraint_windows: Callable[[], ConstraintWindows | None] | None = None,
                    ) -> BradleyTerryStep | HypergradientStep:
    if kind == "bradley-terry":
        return BradleyTerryStep(reward_model, cost_model, gamma, reward_fit, cost_fit)
    if kind == "hypergradient":
        return HypergradientStep(reward_model, cost_model, sac, cfg, gamma, score_estimator,
                                 j_c_hat, score_sums, constraint_windows)
    raise ValueError(f"unknown upper-level step {kind!r}")
