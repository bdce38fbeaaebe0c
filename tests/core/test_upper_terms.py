"""Every piece of UpperTerms that training uses, pinned: the library's sampled estimator
(`estimate_upper_terms`) against the exact tabular answer (algorithm.md section 5) piece by
piece, and against finite differences of the formulas of algorithm.md section 4 on a small
neural case. Each tolerance is about twice the error measured at the test's fixed seed; each
test also checks that the piece negated, zeroed or doubled would fail it, so that none can
pass with a sign flipped."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from cbrlhf_core.envs.tabular import bias_bounds, random_cmdp
from cbrlhf_core.gradcheck import GradcheckSettings, _rel_err, _sampled_terms
from cbrlhf_core.losses import PairBatch, answered_mean, log_likelihood, violation_loglik
from cbrlhf_core.models.networks import StateActionModel
from cbrlhf_core.upper.estimators import estimate_upper_terms

PAIRS = 20_000
# measured at seed 7 with PAIRS pairs: grad_F_phi 0.026 (with the exact score sums added),
# grad_F_psi 0.0078, grad_F_lambda 0.042, d2G/dlambda2 0.0042, d2G/dphi dlambda 0.018,
# d2G/dpsi dlambda 0.0016
TOLERANCE = {"grad_F_phi": 0.06, "grad_F_psi": 0.02, "grad_F_lambda": 0.09,
             "d2G_dlambda2": 0.01, "d2G_dphi_dlambda": 0.04, "d2G_dpsi_dlambda": 0.004}
MUTATIONS = {"negated": -1.0, "zeroed": 0.0, "doubled": 2.0}


def _case(boundary: bool = False):
    """The gradcheck's CMDP (3 states, 2 actions, horizon 3) at an interior point (lambda* >
    0) or on the boundary (lambda* = 0)."""
    s = GradcheckSettings()
    rng = np.random.default_rng(s.seed)
    cmdp = random_cmdp(rng, s.states, s.actions, s.horizon, gamma=s.gamma, alpha=s.alpha)
    phi = rng.normal(size=cmdp.feat_r.shape[-1])
    psi = rng.normal(size=cmdp.feat_c.shape[-1])
    b0, b1 = bias_bounds(cmdp, phi, psi)
    psi[-1] = b0 - 0.5 * (b1 - b0) if boundary else b0 + 0.3 * (b1 - b0)
    return cmdp, phi, psi, cmdp.lambda_star(phi, psi)


def _assert_pinned(name: str, estimate, exact) -> None:
    estimate, exact = np.atleast_1d(estimate), np.atleast_1d(exact)
    err = _rel_err(estimate, exact)
    assert err <= TOLERANCE[name], f"{name}: relative error {err:.4f}"
    for mutation, factor in MUTATIONS.items():
        assert _rel_err(factor * estimate, exact) > TOLERANCE[name], (name, mutation)


@pytest.fixture(scope="module")
def interior():
    cmdp, phi, psi, lam = _case()
    assert lam > 0
    exact = cmdp.exact_upper_terms(phi, psi, lam)
    rng = lambda: np.random.default_rng(7)  # noqa: E731  the same pairs for both
    return {"exact": exact,
            # the library's terms as training computes them (score terms through lambda only)
            "library": _sampled_terms(cmdp, phi, psi, lam, PAIRS, rng(), "lambda-only"),
            # the same, with the exact score sums of phi and psi added on the same pairs
            "scored": _sampled_terms(cmdp, phi, psi, lam, PAIRS, rng(), "exact-score")}


@pytest.mark.parametrize("name", ["d2G_dlambda2", "d2G_dphi_dlambda", "d2G_dpsi_dlambda",
                                  "grad_F_lambda"])
def test_the_lower_level_terms_and_the_path_through_lambda_match_the_exact_ones(interior, name):
    _assert_pinned(name, getattr(interior["library"], name), getattr(interior["exact"], name))


@pytest.mark.parametrize("name", ["grad_F_phi", "grad_F_psi"])
def test_the_direct_terms_with_the_exact_scores_match_the_exact_gradient(interior, name):
    """The library gives the direct term (lambda-only drops the phi and psi scores); with the
    exact score sums added on the same pairs it must be the exact grad F."""
    _assert_pinned(name, getattr(interior["scored"], name), getattr(interior["exact"], name))


def test_nu_on_the_boundary_is_minus_the_unconstrained_cost():
    cmdp, phi, psi, lam = _case(boundary=True)
    assert lam == 0.0
    exact = cmdp.exact_upper_terms(phi, psi, lam)
    library = _sampled_terms(cmdp, phi, psi, lam, PAIRS, np.random.default_rng(7), "lambda-only")
    assert exact.nu > 0
    TOLERANCE["nu"] = 0.02  # measured 0.006
    _assert_pinned("nu", library.nu, exact.nu)
    interior_terms = _sampled_terms(*_case()[:3], 0.3, 100, np.random.default_rng(0),
                                    "lambda-only")
    assert interior_terms.nu == 0.0  # off the boundary nu is 0


# ---------------------------------------------------------------- the neural case
def _neural_case(lam: float = 1.3, alpha: float = 0.4, gamma: float = 0.9):
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(1)
    n, t, d, k = 5, 4, 3, 2

    def r(*shape):
        return torch.randn(*shape, generator=gen, dtype=torch.float64)

    def bern(p=0.5):
        return (torch.rand(n, generator=gen, dtype=torch.float64) < p).double()

    ones = torch.ones(n, dtype=torch.float64)
    z = lambda: 2 * bern() - 1  # noqa: E731
    batch = PairBatch(r(n, t, d), r(n, t, k), r(n, t, d), r(n, t, k), bern(), ones, bern(),
                      ones.clone(), z(), ones.clone(), z(), ones.clone(),
                      adv_c0=r(n, t), adv_c1=r(n, t), var_qc0=r(n, t).abs(),
                      var_qc1=r(n, t).abs())
    reward = StateActionModel(d, k, (6,), output="linear").double()
    cost = StateActionModel(d, k, (6,)).double()  # tanh output, as trained
    return batch, reward, cost, dict(alpha=alpha, lam=lam, gamma=gamma, j_c=0.0,
                                     score_estimator="lambda-only")


def _numeric_gradient(fun, model: torch.nn.Module, h: float = 1e-6) -> torch.Tensor:
    params = list(model.parameters())
    flat = torch.nn.utils.parameters_to_vector(params).detach()
    out = torch.zeros_like(flat)
    with torch.no_grad():
        for i in range(flat.numel()):
            for sign in (1, -1):
                shifted = flat.clone()
                shifted[i] += sign * h
                torch.nn.utils.vector_to_parameters(shifted, params)
                out[i] += sign * float(fun()) / (2 * h)
        torch.nn.utils.vector_to_parameters(flat, params)
    return out


def test_neural_terms_match_finite_differences_of_their_formulas():
    """On a small float64 network pair: the direct terms are the gradients of the batch's loss
    F; d2G/dphi dlambda = -(1/alpha) grad_phi E[sum_t u_t r_phi], d2G/dpsi dlambda =
    -grad_psi (E[sum_h gamma^h c_psi] - (lambda/alpha) E[sum_t u_t c_psi]) with u_t = gamma^t
    sum_{h<=t} A_c; d2G/dlambda2 = (1/alpha) E[sum_t gamma^t Var Q_c]; grad_F_lambda =
    -E[(f - mean f) * score_lambda], score_lambda = -(1/alpha) sum_t A_c."""
    batch, reward, cost, kw = _neural_case()
    alpha, lam, gamma = kw["alpha"], kw["lam"], kw["gamma"]
    terms, _ = estimate_upper_terms(batch, reward, cost, **kw)
    both = lambda f: torch.cat([f(batch.obs0, batch.act0, batch.adv_c0),  # noqa: E731
                                f(batch.obs1, batch.act1, batch.adv_c1)])
    g = gamma ** torch.arange(batch.obs0.shape[1], dtype=torch.float64)

    def loss():
        return -answered_mean(batch, log_likelihood(batch, reward, cost, gamma)[1])

    def u_sum(model):
        return both(lambda o, a, adv: (model(o, a) * g * torch.cumsum(adv, -1)).sum(-1)).mean()

    def psi_lower():
        return (both(lambda o, a, _: (cost(o, a) * g).sum(-1)).mean()
                - lam / alpha * u_sum(cost))

    numeric = {"grad_F_phi": _numeric_gradient(loss, reward),
               "grad_F_psi": _numeric_gradient(loss, cost),
               "d2G_dphi_dlambda": -_numeric_gradient(lambda: u_sum(reward), reward) / alpha,
               "d2G_dpsi_dlambda": -_numeric_gradient(psi_lower, cost)}
    var = torch.cat([batch.var_qc0, batch.var_qc1])
    with torch.no_grad():
        f = log_likelihood(batch, reward, cost, gamma)[0]
    score_lam = -(batch.adv_c0.sum(-1) + batch.adv_c1.sum(-1)) / alpha
    values = {"d2G_dlambda2": float((var * g).sum(-1).mean() / alpha),
              "grad_F_lambda": -float(((f - f.mean()) * score_lam).mean())}
    for name, expected in numeric.items():
        got = getattr(terms, name).detach()
        assert expected.norm() > 1e-3, name
        assert _rel_err(got.numpy(), expected.numpy()) < 1e-6, name
        for factor in MUTATIONS.values():
            assert _rel_err(factor * got.numpy(), expected.numpy()) > 0.5, name
    for name, expected in values.items():
        assert getattr(terms, name) == pytest.approx(expected, rel=1e-12), name
        assert abs(expected) > 1e-3, name


def test_grad_F_lambda_weights_only_the_answered_questions():
    """A question nobody answered contributes nothing to the path through lambda: with the
    cost questions of one pair unanswered, grad_F_lambda is that of the answered ones alone."""
    batch, reward, cost, kw = _neural_case()
    masked = dataclasses.replace(batch, m_c=batch.m_c.clone(), m_z0=batch.m_z0.clone(),
                                 m_z1=batch.m_z1.clone())
    for m in (masked.m_c, masked.m_z0, masked.m_z1):
        m[0] = 0.0
    full, _ = estimate_upper_terms(batch, reward, cost, **kw)
    part, _ = estimate_upper_terms(masked, reward, cost, **kw)
    assert part.grad_F_lambda != pytest.approx(full.grad_F_lambda, rel=1e-3)
    # by hand: each question's centred log-likelihood over the pairs that answered it
    with torch.no_grad():
        parts = log_likelihood(masked, reward, cost, kw["gamma"])[1]
    n = masked.y_r.shape[0]
    weight = torch.zeros(n, dtype=torch.float64)
    z0 = violation_loglik(parts["j_c0"], masked.z0, masked.m_z0)
    z1 = violation_loglik(parts["j_c1"], masked.z1, masked.m_z1)
    for f_q, mask in ((parts["f_r"], masked.m_r), (parts["f_c"], masked.m_c),
                      (z0, masked.m_z0), (z1, masked.m_z1)):
        mean = (f_q * mask).sum() / mask.sum()
        weight += mask * (f_q - mean) * n / mask.sum()
    score = -(masked.adv_c0.sum(-1) + masked.adv_c1.sum(-1)) / kw["alpha"]
    assert part.grad_F_lambda == pytest.approx(-float((weight * score).mean()), rel=1e-12)
