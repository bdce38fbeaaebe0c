"""lambda* is differentiated for the constraint the dual step drives: the "clips-worst" J_c_hat
(the worst clip-length window of each recent episode), not the mean over the fresh clips."""

import dataclasses

import pytest
import torch

from cbrlhf_core.data.replay import ReplayBuffer
from cbrlhf_core.models.networks import StateActionModel
from cbrlhf_core.upper.estimators import constraint_value, estimate_upper_terms, flat_grad
from tests.core.test_diagnostics import batch_of

GAMMA, LENGTH = 0.9, 3


def _buffer() -> ReplayBuffer:
    """Three episode-runs (7, 2 and 5 steps: one shorter than a clip) of random steps."""
    gen = torch.Generator().manual_seed(0)
    buf = ReplayBuffer(64, obs_dim=2, act_dim=1, nq=1, nv=1)
    for ep, steps in ((0, 7), (1, 2), (2, 5)):
        for t in range(steps):
            buf.add(obs=torch.randn(2, generator=gen), act=torch.randn(1, generator=gen),
                    episode=ep, step=t)
    return buf


def _j_c_hat(buf: ReplayBuffer, model: StateActionModel) -> float:
    """The dual step's J_c_hat ("clips-worst", as Trainer._j_c_hat) after a relabel by model."""
    with torch.no_grad():
        buf.relabel(model, "c_hat")
    worst, _, steps = buf.recent_clip_costs(100, LENGTH, GAMMA)
    return float((worst * steps).sum() / steps.sum())


def test_the_worst_windows_give_the_dual_steps_j_c_and_its_gradient():
    torch.manual_seed(0)
    model = StateActionModel(2, 1, (8,), output="linear").double()
    buf = _buffer()
    for name in ("obs", "act", "c_hat"):
        buf.data[name] = buf.data[name].double()
    j = _j_c_hat(buf, model)
    windows = buf.worst_windows(100, LENGTH, GAMMA)
    assert windows.mask.sum(-1).tolist() == [3, 2, 3]  # the short run is a window of its own
    assert windows.weight.tolist() == [7, 2, 5]
    value = constraint_value(windows, model, GAMMA)
    assert float(value.detach()) == pytest.approx(j, rel=1e-12)
    params = list(model.parameters())
    grad = flat_grad(value, params)
    # central differences of the dual step's J_c_hat itself (worst window re-chosen each time)
    flat = torch.nn.utils.parameters_to_vector(params).detach()
    h, numeric = 1e-6, torch.zeros_like(flat)
    for i in range(flat.numel()):
        for sign in (1, -1):
            shifted = flat.clone()
            shifted[i] += sign * h
            torch.nn.utils.vector_to_parameters(shifted, params)
            numeric[i] += sign * _j_c_hat(buf, model) / (2 * h)
    torch.nn.utils.vector_to_parameters(flat, params)
    assert torch.allclose(grad, numeric, rtol=1e-6, atol=1e-8)


def test_the_cross_term_in_psi_is_minus_the_gradient_of_the_constraint_lambda_solves():
    torch.manual_seed(1)
    reward = StateActionModel(1, 1, (4,), output="linear").double()
    cost = StateActionModel(1, 1, (4,), output="linear").double()
    fresh = batch_of([0.5, 2.0, -1.0], [1.0, -2.0, 0.3], y_r=[1, 0, 0], y_c=[1, 1, 0],
                     z0=[1, 1, -1], z1=[-1, 1, 1])
    fresh = PairBatchDouble(fresh)
    gen = torch.Generator().manual_seed(2)
    fresh = dataclasses.replace(
        fresh, adv_c0=torch.randn(3, 2, generator=gen, dtype=torch.float64),
        adv_c1=torch.randn(3, 2, generator=gen, dtype=torch.float64),
        var_qc0=torch.rand(3, 2, generator=gen, dtype=torch.float64),
        var_qc1=torch.rand(3, 2, generator=gen, dtype=torch.float64))
    buf = ReplayBuffer(64, obs_dim=1, act_dim=1, nq=1, nv=1)
    for ep, costs in ((0, [0.1, 2.0, -0.5, 0.3]), (1, [-1.0, 0.2, 0.4])):
        for t, x in enumerate(costs):
            buf.add(obs=[x], act=[0.0], episode=ep, step=t)
    for name in ("obs", "act", "c_hat"):
        buf.data[name] = buf.data[name].double()
    with torch.no_grad():
        buf.relabel(cost, "c_hat")
    windows = buf.worst_windows(100, 2, GAMMA)
    kw = dict(alpha=0.2, lam=1.5, gamma=GAMMA, j_c=0.0, score_estimator="lambda-only")
    mean_terms, _ = estimate_upper_terms(fresh, reward, cost, **kw)
    worst_terms, _ = estimate_upper_terms(fresh, reward, cost, constraint=windows, **kw)
    params_c = list(cost.parameters())
    obs = torch.cat([fresh.obs0, fresh.obs1])
    g = GAMMA ** torch.arange(2, dtype=torch.float64)
    mean_j = (cost(obs, torch.zeros_like(obs)) * g).sum(-1).mean()
    expected = (-flat_grad(constraint_value(windows, cost, GAMMA), params_c)
                + flat_grad(mean_j, params_c))
    difference = worst_terms.d2G_dpsi_dlambda - mean_terms.d2G_dpsi_dlambda
    assert expected.norm() > 1e-3  # the two constraints differ here
    assert torch.allclose(difference, expected, rtol=1e-10, atol=1e-12)
    # only the psi cross term changes: the policy-side terms are the fresh clips'
    assert torch.equal(worst_terms.d2G_dphi_dlambda, mean_terms.d2G_dphi_dlambda)
    assert worst_terms.d2G_dlambda2 == mean_terms.d2G_dlambda2


def PairBatchDouble(batch):
    """The batch in float64, for finite-difference-grade comparisons."""
    return dataclasses.replace(batch, **{
        f.name: getattr(batch, f.name).double() for f in dataclasses.fields(batch)
        if isinstance(getattr(batch, f.name), torch.Tensor)})


def test_an_empty_buffer_has_no_windows():
    assert ReplayBuffer(8, 1, 1, 1, 1).worst_windows(100, 3, GAMMA) is None
