"""Sampled estimators of the upper- and lower-level pieces for neural r_phi and c_psi.

Everything here is an expectation over labelled trajectory pairs drawn from the current policy
(algorithm.md section 4). M_phi (the reward-gradient successor features) is replaced by its
Monte-Carlo value along the sampled trajectory, so each piece costs one backward pass:

- sum_h M_phi(s_h, a_h)              ~ grad_phi sum_t w_t r_phi(s_t, a_t),  w_t = sum_{h<=t} gamma^(t-h)
- sum_h gamma^h A_c(s_h,a_h) M(s_h,a_h) ~ grad_phi sum_t u_t r_phi(s_t, a_t),
  u_t = gamma^t sum_{h<=t} A_c(s_h, a_h)   (unbiased: A_c has mean zero over actions)

The f-weighted score terms of grad F also need the baseline E_{a'} M(s_h, a'), which the
Monte-Carlo sum cannot give; `score_estimator` chooses: "mc" uses the Monte-Carlo sums with the
batch-mean f as REINFORCE baseline (centring the sums as well would change nothing, since the
centred f already sums to zero) -- cheap but biased, because the realised future and the visited
states both correlate with f; "lambda-only" drops the M-dependent score terms and keeps the path
through lambda (grad_lambda log pi needs only the cost critic, so that path is unbiased);
"successor" adds the last layers' score terms from a learned M (cbrlhf_core.upper.successor),
passed in as the batch's score_r*/score_c* sums, and drops the other layers' as lambda-only does;
"rollout" does the same with sums from counterfactual rollouts (cbrlhf_core.upper.rollout_scores). Their
measured error against the exact tabular answer is in docs/studies/hypergradient-estimators.md and is
printed by `cbrlhf gradcheck`.

Every estimator sums scores over the clip's own steps and leaves out its unrecorded lead-in
(a truncation): on HalfCheetah the lead-in's scores made the path through lambda 3.5x noisier
per iteration and removed no measurable bias (bench/lead_in_check.py).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from cbrlhf_core.config import SCORE_ESTIMATORS
from cbrlhf_core.data.replay import ConstraintWindows
from cbrlhf_core.losses import PairBatch, answered_mean, discounts, log_likelihood, per_step, questions
from cbrlhf_core.upper.hypergradient import UpperTerms


def flat_grad(out: Tensor, params: list[Tensor], retain_graph: bool = True) -> Tensor:
    if not params:
        return out.new_zeros(0)
    grads = torch.autograd.grad(out, params, retain_graph=retain_graph, allow_unused=True)
    return torch.cat([
        (g if g is not None else torch.zeros_like(p)).reshape(-1) for g, p in zip(grads, params)
    ])


def assign_flat_grad(params: list[Tensor], flat: Tensor) -> None:
    offset = 0
    for p in params:
        n = p.numel()
        p.grad = flat[offset:offset + n].view_as(p).to(p.dtype).clone()
        offset += n


def loss_stats(batch: PairBatch, parts: dict[str, Tensor], with_cost: bool) -> dict[str, float]:
    """F, L_r (eq. 3) and L_c (eq. 4) of one batch, as logged (losses.answered_mean)."""
    parts = {k: v.detach() for k, v in parts.items()}
    l_r = float(-answered_mean(batch, {"f_r": parts["f_r"]}))
    out = {"F": l_r, "L_r": l_r}
    if with_cost:
        out["L_c"] = float(-answered_mean(batch, {k: v for k, v in parts.items() if k != "f_r"}))
        out["F"] = l_r + out["L_c"]
    return out


def reinforce_weights(batch: PairBatch, parts: dict[str, Tensor]) -> Tensor:
    """The per-pair weight of the score terms: for each question q (y_r, y_c, z0, z1), its
    log-likelihood f_q less its mean over the pairs that answered q, on those pairs only, scaled
    by N / N_q. This is the score-function gradient of the mean loss over *answered* questions
    (what the labels measure), with each question's mean as baseline. An unanswered question
    contributes nothing: weighting it as f_q = 0 (a perfect fit) would steer the policy towards
    clips nobody can judge. With every question answered it is f - mean(f)."""
    n = batch.m_r.shape[0]
    weight = torch.zeros_like(batch.m_r)
    for f_q, m_q in questions(batch, parts):  # the normalisation of losses.answered_mean
        answered = m_q.sum()
        if float(answered) == 0:
            continue
        mean_q = (f_q * m_q).sum() / answered
        weight = weight + m_q * (f_q - mean_q) * (n / answered)
    return weight.detach()


def constraint_value(windows: ConstraintWindows, cost_model: nn.Module, gamma: float) -> Tensor:
    """J_c_hat on `windows`, as a function of the cost model: the weighted mean over runs of
    each worst window's discounted cost sum (the dual step's "clips-worst" measure)."""
    g = discounts(windows.mask.shape[1], gamma, windows.mask)
    sums = (per_step(cost_model, windows.obs, windows.act, windows.mask) * g).sum(-1)
    return (sums * windows.weight).sum() / windows.weight.sum()


def _successor_weights(T: int, gamma: float, like: Tensor) -> Tensor:
    """w_t = sum_{h<=t} gamma^(t-h): how often step t's reward gradient enters sum_h M(s_h,a_h)."""
    t = torch.arange(T, dtype=like.dtype, device=like.device)
    if gamma == 1.0:
        return t + 1
    return (1 - gamma ** (t + 1)) / (1 - gamma)


def estimate_upper_terms(
    onpolicy: PairBatch,
    reward_model: nn.Module,
    cost_model: nn.Module | None,
    *,
    alpha: float,
    lam: float,
    gamma: float,
    j_c: float,
    score_estimator: str = "mc",
    direct: PairBatch | None = None,
    constraint: ConstraintWindows | None = None,
) -> tuple[UpperTerms, dict[str, float]]:
    """Estimate grad F (eq. 5 through pi, appendix A.4) and the second derivatives of G.

    `onpolicy` are pairs drawn from the current policy with their labels and cost-critic values;
    `direct` (optional) are labelled pairs for the direct term grad_phi f only (e.g. a minibatch of
    all labels so far); without it the direct term uses `onpolicy`. `j_c` is the lower level's
    estimate of J_c(pi), used for nu on the boundary. `constraint` (optional) are the windows
    that J_c is measured on (ReplayBuffer.worst_windows, the "clips-worst" dual step's); the
    direct derivative of J_c in psi is then theirs, so that lambda* is differentiated for the
    constraint lambda solves; without it J_c is the mean over the fresh clips. Returns the
    terms and scalar diagnostics.
    """
    if score_estimator not in SCORE_ESTIMATORS:
        raise ValueError(f"score_estimator must be one of {SCORE_ESTIMATORS}, got {score_estimator!r}")
    params_r = [p for p in reward_model.parameters() if p.requires_grad]
    params_c = [] if cost_model is None else [p for p in cost_model.parameters() if p.requires_grad]
    params = params_r + params_c
    n_r = sum(p.numel() for p in params_r)
    N, T = onpolicy.y_r.shape[0], onpolicy.obs0.shape[1]
    like = onpolicy.y_r

    _, parts = log_likelihood(onpolicy, reward_model, cost_model, gamma)
    direct = onpolicy if direct is None else direct
    parts_direct = (parts if direct is onpolicy else
                    log_likelihood(direct, reward_model, cost_model, gamma)[1])
    surrogate = -answered_mean(direct, parts_direct)
    # each loss on a stated batch: the direct term's minibatch, and the fresh pairs ("_fresh")
    stats = {**loss_stats(direct, parts_direct, cost_model is not None),
             **{f"{k}_fresh": v for k, v in loss_stats(onpolicy, parts,
                                                       cost_model is not None).items()}}

    has_critic = onpolicy.adv_c0 is not None
    grad_F_lambda = 0.0
    fd = reinforce_weights(onpolicy, parts)
    if score_estimator == "mc":
        w = _successor_weights(T, gamma, like)
        s_r0 = (per_step(reward_model, onpolicy.obs0, onpolicy.act0, onpolicy.step0) * w).sum(-1)
        s_r1 = (per_step(reward_model, onpolicy.obs1, onpolicy.act1, onpolicy.step1) * w).sum(-1)
        # grad_phi log pi = (1/alpha)(M - E M)   (eq. 11)
        surrogate = surrogate - (fd * (s_r0 + s_r1)).sum() / (N * alpha)
        if cost_model is not None and lam != 0.0:
            s_c0 = (per_step(cost_model, onpolicy.obs0, onpolicy.act0, onpolicy.step0) * w).sum(-1)
            s_c1 = (per_step(cost_model, onpolicy.obs1, onpolicy.act1, onpolicy.step1) * w).sum(-1)
            # grad_psi log pi = -(lambda/alpha)(M_psi - E M_psi)
            surrogate = surrogate + lam * (fd * (s_c0 + s_c1)).sum() / (N * alpha)
    if cost_model is not None and has_critic:
        # grad_lambda log pi = -(1/alpha) A_c: needs only the cost critic, no estimate of M
        score_lam = -(onpolicy.adv_c0.sum(-1) + onpolicy.adv_c1.sum(-1)) / alpha
        grad_F_lambda = -float((fd * score_lam).sum() / N)
    grad_F = flat_grad(surrogate, params)
    if score_estimator in ("successor", "rollout") and onpolicy.score_r0 is not None:
        # the last layers' score terms from M (learned, or by rollouts): the last
        # entries of each model's flat gradient are its last layer's weight and bias
        s_r = onpolicy.score_r0 + onpolicy.score_r1
        grad_F[n_r - s_r.shape[-1]:n_r] -= (fd @ s_r).to(grad_F.dtype) / (N * alpha)
        if cost_model is not None and onpolicy.score_c0 is not None and lam != 0.0:
            s_c = onpolicy.score_c0 + onpolicy.score_c1
            grad_F[grad_F.numel() - s_c.shape[-1]:] += lam * (fd @ s_c).to(grad_F.dtype) / (N * alpha)

    d2G_ll, cross_phi, cross_psi = 0.0, like.new_zeros(n_r), like.new_zeros(grad_F.numel() - n_r)
    if cost_model is not None and has_critic:
        g = discounts(T, gamma, like)
        var = torch.cat([onpolicy.var_qc0, onpolicy.var_qc1])
        adv = torch.cat([onpolicy.adv_c0, onpolicy.adv_c1])
        obs = torch.cat([onpolicy.obs0, onpolicy.obs1])
        act = torch.cat([onpolicy.act0, onpolicy.act1])
        steps = (None if onpolicy.step0 is None
                 else torch.cat([onpolicy.step0, onpolicy.step1]))
        d2G_ll = float((var * g).sum(-1).mean() / alpha)
        u = g * torch.cumsum(adv, dim=-1)
        c = per_step(cost_model, obs, act, steps)
        lower = ((per_step(reward_model, obs, act, steps) * u).sum(-1).mean()
                 + (constraint_value(constraint, cost_model, gamma) if constraint is not None
                    else (c * g).sum(-1).mean())
                 - lam / alpha * (c * u).sum(-1).mean())
        cross = flat_grad(lower, params, retain_graph=False)
        cross_phi = -cross[:n_r] / alpha  # d2G/dphi dlambda = -(1/alpha) Cov(M_phi, Q_c)
        cross_psi = -cross[n_r:]  # d2G/dpsi dlambda = -grad_psi J_c
    terms = UpperTerms(
        grad_F_phi=grad_F[:n_r],
        grad_F_psi=grad_F[n_r:],
        grad_F_lambda=grad_F_lambda,
        d2G_dlambda2=d2G_ll,
        d2G_dphi_dlambda=cross_phi,
        d2G_dpsi_dlambda=cross_psi,
        lam=lam,
        nu=-j_c if lam == 0.0 else 0.0,
    )
    return terms, stats
