"""The ground truth for the bi-level part: hypergradients against finite differences.

On a random tabular CMDP (cbrlhf_core.envs.tabular) the function F(phi, psi) =
F(phi, psi, lambda*(phi, psi)) is deterministic, so the hypergradients H_phi, H_psi of eq. 7-8 --
assembled by the same `combine` the MuJoCo trainer uses -- must equal its central finite
differences, in the interior (lambda* > 0) and on the boundary (lambda* = 0). At a kink (lambda*
crossing 0) Proposition 1 must choose the subdifferential branch. That is the check, and
what `passed` reports. On request (`GradcheckSettings.samples`) two studies follow, which
measure rather than check: the sampled estimators of `cbrlhf_core.upper.estimators` against
the exact answer, and clips after a lead-in of unrecorded steps.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from cbrlhf_core.envs.tabular import (
    TabularCMDP,
    bias_bounds,
    empirical_transitions,
    pair_loglik,
    random_cmdp,
    successor_features,
)
from cbrlhf_core.losses import PairBatch
from cbrlhf_core.upper.estimators import estimate_upper_terms
from cbrlhf_core.upper.hypergradient import UpperTerms, combine


@dataclass
class GradcheckSettings:
    seed: int = 0
    states: int = 3
    actions: int = 2
    horizon: int = 3
    gamma: float = 0.9
    alpha: float = 1.0
    samples: tuple[int, ...] = ()
    """Pair counts of the studies; none (the default): the exact check alone."""
    fd_step: float = 1e-4
    eps: float = 1e-2
    """Radius eps_k of the Proposition 1 test (eps_k = 1/k^2; 1e-2 is outer iteration k = 10)."""
    tolerance: float = 1e-6


STUDY_SAMPLES = (100, 1000, 10000)
"""The pair counts the studies run at when none are given."""

# what each study's numbers mean, printed beside them
STUDY_NOTES = {
    "sampled": "Relative error against the exact hypergradient at the interior point; held to no "
               "bound, not in the verdict: mc and lambda-only are biased and do not shrink with "
               "pairs, exact-score and successor shrink towards 0.",
    "lead_in": "Relative error against finite differences of F of the clips; exact 'lead-in and "
               "clip' is held to the tolerance (in the verdict); exact 'clip only' is the "
               "truncation the trainer's clip-only score sums make; sampled cells: no bound.",
}


def _richardson_gradient(fun, x: np.ndarray, h: float) -> np.ndarray:
    """Central differences with one Richardson step: truncation error O(h^4) instead of O(h^2).
    lambda*(psi) can be strongly curved, so plain central differences are the weak link."""
    grad = np.empty_like(x)
    for i in range(x.size):
        def central(step: float, i: int = i) -> float:
            e = np.zeros_like(x)
            e[i] = step
            return (fun(x + e) - fun(x - e)) / (2 * step)
        grad[i] = (4 * central(h / 2) - central(h)) / 3
    return grad


def _rel_err(a: np.ndarray, b: np.ndarray) -> float:
    scale = max(np.linalg.norm(b), 1e-12)
    return float(np.linalg.norm(a - b) / scale)


def _finite_differences(cmdp: TabularCMDP, phi, psi, settings: GradcheckSettings,
                        clip_start: int = 0) -> tuple[np.ndarray, np.ndarray]:
    def objective(p, q):
        return cmdp.upper_objective(p, q, clip_start=clip_start)

    return (_richardson_gradient(lambda p: objective(p, psi), phi, settings.fd_step),
            _richardson_gradient(lambda q: objective(phi, q), psi, settings.fd_step))


def _case(cmdp: TabularCMDP, phi, psi, settings: GradcheckSettings) -> dict:
    lam = cmdp.lambda_star(phi, psi)
    terms = cmdp.exact_upper_terms(phi, psi, lam)
    hyper = combine(terms, eps=settings.eps)
    fd_phi, fd_psi = _finite_differences(cmdp, phi, psi, settings)
    return {
        "lambda_star": lam,
        "nu": terms.nu,
        "rel_err_phi": _rel_err(hyper.H_phi, fd_phi),
        "rel_err_psi": _rel_err(hyper.H_psi, fd_psi),
        "branch_phi": hyper.branch_phi,
        "branch_psi": hyper.branch_psi,
        "norm_H_phi": float(np.linalg.norm(hyper.H_phi)),
        "norm_H_psi": float(np.linalg.norm(hyper.H_psi)),
        "_terms": terms,
        "_hyper": hyper,
    }


class _LinearTabularModel(nn.Module):
    """r(s, a) = X[s, a] . w as a torch module, so the neural estimators run on the tabular case."""

    def __init__(self, features: np.ndarray, weight: np.ndarray):
        super().__init__()
        self.register_buffer("features", torch.as_tensor(features, dtype=torch.float64))
        self.weight = nn.Parameter(torch.as_tensor(weight, dtype=torch.float64).clone())

    def forward(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        return self.features[obs, act] @ self.weight


def _sampled_terms(cmdp, phi, psi, lam, n_pairs, rng, estimator) -> UpperTerms:
    """The library's sampled estimator on n_pairs pairs from pi. estimator "exact-score" runs it
    with the score terms off and adds them with the exact per-step scores of the tabular solution:
    the reference that shows the sampling itself is unbiased, so what remains is M's estimate.
    "successor" adds them with M learned from the same pairs' transitions (no exact M)."""
    sol = cmdp.solve(phi, psi, lam)
    s0, a0 = cmdp.sample_trajectories(sol, n_pairs, rng)
    s1, a1 = cmdp.sample_trajectories(sol, n_pairs, rng)
    lab = cmdp.oracle_labels(s0, a0, s1, a1)
    hs = np.arange(cmdp.horizon)
    adv = sol.adv_c()
    mean_q = (sol.pi * sol.q_c).sum(-1)
    var = (sol.pi * sol.q_c**2).sum(-1) - mean_q**2

    def t(x):
        return torch.as_tensor(x, dtype=torch.float64)

    ones = torch.ones(n_pairs, dtype=torch.float64)
    batch = PairBatch(
        obs0=torch.as_tensor(s0), act0=torch.as_tensor(a0),
        obs1=torch.as_tensor(s1), act1=torch.as_tensor(a1),
        y_r=t(lab["y_r"]), m_r=ones, y_c=t(lab["y_c"]), m_c=ones,
        z0=t(lab["z0"]), m_z0=ones, z1=t(lab["z1"]), m_z1=ones,
        adv_c0=t(adv[hs, s0, a0]), adv_c1=t(adv[hs, s1, a1]),
        var_qc0=t(var[hs, s0]), var_qc1=t(var[hs, s1]),
    )
    reward = _LinearTabularModel(cmdp.feat_r, phi)
    cost = _LinearTabularModel(cmdp.feat_c, psi)
    with torch.no_grad():
        j_c = float((cost(batch.obs0, batch.act0) * t(cmdp.discounts())).sum(-1).mean())
    terms, _ = estimate_upper_terms(
        batch, reward, cost, alpha=cmdp.alpha, lam=lam, gamma=cmdp.gamma, j_c=j_c,
        score_estimator="lambda-only" if estimator in ("exact-score", "successor") else estimator)
    out = UpperTerms(
        terms.grad_F_phi.numpy(), terms.grad_F_psi.numpy(), terms.grad_F_lambda,
        terms.d2G_dlambda2, terms.d2G_dphi_dlambda.numpy(), terms.d2G_dpsi_dlambda.numpy(),
        terms.lam, terms.nu,
    )
    if estimator in ("exact-score", "successor"):
        j_r0, j_c0, _, _ = cmdp.returns(phi, psi, s0, a0)
        j_r1, j_c1, _, _ = cmdp.returns(phi, psi, s1, a1)
        f = pair_loglik(j_r0, j_c0, j_r1, j_c1, lab)
        fd = f - f.mean()
        m_phi, m_psi = sol.m_phi, sol.m_psi
        if estimator == "successor":
            # M learned from the sampled transitions alone: the least-squares TD fixed point
            # (certainty equivalence), what tabular TD on these transitions converges to; the
            # policy is the learner's own, so only the dynamics are estimated
            p_hat = empirical_transitions(np.concatenate([s0, s1]), np.concatenate([a0, a1]),
                                          cmdp.n_states, cmdp.n_actions)
            m_phi = successor_features(sol.pi, p_hat, cmdp.feat_r, cmdp.gamma)
            m_psi = successor_features(sol.pi, p_hat, cmdp.feat_c, cmdp.gamma)
        m_phi = m_phi - np.einsum("hsa,hsak->hsk", sol.pi, m_phi)[:, :, None]
        m_psi = m_psi - np.einsum("hsa,hsak->hsk", sol.pi, m_psi)[:, :, None]
        score_phi = (m_phi[hs, s0, a0].sum(1) + m_phi[hs, s1, a1].sum(1)) / cmdp.alpha
        score_psi = -lam * (m_psi[hs, s0, a0].sum(1) + m_psi[hs, s1, a1].sum(1)) / cmdp.alpha
        score_lam = -(adv[hs, s0, a0].sum(1) + adv[hs, s1, a1].sum(1)) / cmdp.alpha
        out.grad_F_phi = out.grad_F_phi - fd @ score_phi / n_pairs
        out.grad_F_psi = out.grad_F_psi - fd @ score_psi / n_pairs
        out.grad_F_lambda = -float(fd @ score_lam / n_pairs)
    return out


def _lead_in(cmdp: TabularCMDP, phi, psi, settings: GradcheckSettings) -> dict:
    """Clips that start after a lead-in of unrecorded steps (as the MuJoCo clips do): the
    exact hypergradient sums the scores of every step from the start and must match finite
    differences; summing the clip's steps only leaves out how the policy moves the clip's
    start state. Per lead-in length, the relative error of both against finite differences,
    exactly and from sampled pairs (exact per-step scores: the sampling error, plus the
    truncation for the clip only)."""
    lam = cmdp.lambda_star(phi, psi)
    sol = cmdp.solve(phi, psi, lam)
    out = {}
    for start in range(1, cmdp.horizon):
        fd = np.concatenate(_finite_differences(cmdp, phi, psi, settings, start))
        errs = {}
        for name, whole in (("lead-in and clip", True), ("clip only", False)):
            h = combine(cmdp.exact_upper_terms(phi, psi, lam, start, lead_in_scores=whole),
                        eps=settings.eps)
            errs[name] = _rel_err(np.concatenate([h.H_phi, h.H_psi]), fd)
            errs[f"sampled, {name}"] = {}
            for n in settings.samples:
                rng = np.random.default_rng(settings.seed + 2000 + n)
                s0, a0 = cmdp.sample_trajectories(sol, n, rng)
                s1, a1 = cmdp.sample_trajectories(sol, n, rng)
                h = combine(cmdp.sampled_upper_terms(phi, psi, lam, s0, a0, s1, a1, start, whole),
                            eps=settings.eps)
                errs[f"sampled, {name}"][str(n)] = _rel_err(np.concatenate([h.H_phi, h.H_psi]), fd)
        out[str(start)] = errs
    return out


def _sampled_study(cmdp: TabularCMDP, phi, psi, interior: dict,
                   settings: GradcheckSettings) -> dict:
    """Per estimator and pair count, the sampled hypergradient's relative error against the
    exact one at the interior point."""
    exact = np.concatenate([interior["_hyper"].H_phi, interior["_hyper"].H_psi])
    estimators = {}
    for estimator in ("mc", "lambda-only", "successor", "exact-score"):
        errs = {}
        for n in settings.samples:
            terms = _sampled_terms(cmdp, phi, psi, interior["lambda_star"], n,
                                   np.random.default_rng(settings.seed + 1000 + n), estimator)
            h = combine(terms, eps=settings.eps)
            errs[str(n)] = _rel_err(np.concatenate([h.H_phi, h.H_psi]), exact)
        estimators[estimator] = errs
    return {"samples": list(settings.samples), "estimators": estimators}


def run_gradcheck(settings: GradcheckSettings) -> dict:
    rng = np.random.default_rng(settings.seed)
    cmdp = random_cmdp(rng, settings.states, settings.actions, settings.horizon,
                       gamma=settings.gamma, alpha=settings.alpha)
    phi = rng.normal(size=cmdp.feat_r.shape[-1])
    psi = rng.normal(size=cmdp.feat_c.shape[-1])
    b0, b1 = bias_bounds(cmdp, phi, psi)

    def with_bias(b):
        q = psi.copy()
        q[-1] = b
        return q

    interior_psi = with_bias(b0 + 0.3 * (b1 - b0))
    interior = _case(cmdp, phi, interior_psi, settings)
    boundary = _case(cmdp, phi, with_bias(b0 - 0.5 * (b1 - b0)), settings)
    kink_psi = with_bias(b0)
    kink_lam = cmdp.lambda_star(phi, kink_psi)
    kink_terms = cmdp.exact_upper_terms(phi, kink_psi, kink_lam)
    kink_hyper = combine(kink_terms, eps=settings.eps)

    result = {
        "settings": {k: v for k, v in settings.__dict__.items()},
        "bias_bounds": [b0, b1],
        "interior": {k: v for k, v in interior.items() if not k.startswith("_")},
        "boundary": {k: v for k, v in boundary.items() if not k.startswith("_")},
        "kink": {
            "lambda_star": kink_lam,
            "nu": kink_terms.nu,
            "branch_phi": kink_hyper.branch_phi,
            "branch_psi": kink_hyper.branch_psi,
            "kappa_phi": kink_hyper.kappa_phi,
            "kappa_psi": kink_hyper.kappa_psi,
        },
    }
    exact_errors = [interior["rel_err_phi"], interior["rel_err_psi"],
                    boundary["rel_err_phi"], boundary["rel_err_psi"]]
    if settings.samples:
        lead_in = _lead_in(cmdp, phi, interior_psi, settings)
        result["studies"] = {
            "sampled": _sampled_study(cmdp, phi, interior_psi, interior, settings),
            "lead_in": lead_in,
        }
        exact_errors += [errs["lead-in and clip"] for errs in lead_in.values()]
    worst = max(exact_errors)
    result["max_rel_err"] = worst
    result["passed"] = bool(
        worst <= settings.tolerance
        and interior["lambda_star"] > 0
        and boundary["lambda_star"] == 0
        and "subdifferential" in (kink_hyper.branch_phi, kink_hyper.branch_psi)
    )
    return result
