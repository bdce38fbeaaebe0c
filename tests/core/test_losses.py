"""Eq. 3 and eq. 4 against hand calculations, in the paper's label encoding."""

import math

import pytest
import torch
from torch import nn

from cbrlhf_core.losses import PairBatch, cost_loss, log_likelihood, reward_loss


class PerStepSum(nn.Module):
    """r(s, a) = s[0]: returns are set by hand through the observations."""

    def forward(self, obs, act):
        return obs[..., 0]


def ls(x):  # log sigmoid
    return -math.log1p(math.exp(-x))


def make_batch(j0, j1, y_r=None, y_c=None, z0=None, z1=None):
    n = len(j0)
    obs0 = torch.tensor(j0, dtype=torch.float64).view(n, 1, 1)
    obs1 = torch.tensor(j1, dtype=torch.float64).view(n, 1, 1)
    act = torch.zeros(n, 1, 1, dtype=torch.float64)

    def enc(vals):
        vals = vals or [None] * n
        y = torch.tensor([0.0 if v is None else v for v in vals], dtype=torch.float64)
        m = torch.tensor([0.0 if v is None else 1.0 for v in vals], dtype=torch.float64)
        return y, m

    (yr, mr), (yc, mc), (a0, m0), (a1, m1) = enc(y_r), enc(y_c), enc(z0), enc(z1)
    return PairBatch(obs0, act, obs1, act, yr, mr, yc, mc, a0, m0, a1, m1)


def test_reward_loss_eq3_by_hand():
    # J_r(t0) = 2, J_r(t1) = 0.5; y_r = 0 (t0 better), y_r = 1 (t1 better), y_r = 0.5 (equal)
    b = make_batch([2.0, 2.0, 2.0], [0.5, 0.5, 0.5], y_r=[0, 1, 0.5])
    expected = -(ls(1.5) + ls(-1.5) + 0.5 * ls(1.5) + 0.5 * ls(-1.5)) / 3
    assert reward_loss(b, PerStepSum()).item() == pytest.approx(expected, rel=1e-12)


def test_reward_loss_skips_unanswered_pairs():
    b = make_batch([2.0, 7.0], [0.5, -3.0], y_r=[0, None])
    assert reward_loss(b, PerStepSum()).item() == pytest.approx(-ls(1.5), rel=1e-12)


def test_cost_loss_eq4_by_hand_with_the_yc_inversion():
    # J_c(t0) = -1 (safe), J_c(t1) = 2 (violating); y_c = 1 says t0 is SAFER
    b = make_batch([-1.0], [2.0], y_c=[1], z0=[-1], z1=[1])
    # (1 - y_c) log s(J0 - J1) + y_c log s(J1 - J0) + log s(z0 J0) + log s(z1 J1)
    expected = -(ls(3.0) + ls(1.0) + ls(2.0))
    assert cost_loss(b, PerStepSum()).item() == pytest.approx(expected, rel=1e-12)
    # the same clips with the opposite answer cost more: the encoding is not symmetric
    flipped = make_batch([-1.0], [2.0], y_c=[0], z0=[-1], z1=[1])
    assert cost_loss(flipped, PerStepSum()).item() > cost_loss(b, PerStepSum()).item()


def test_cost_loss_equal_and_skip():
    # each question is averaged over the pairs that answered it: y_c and z0 by pair 0 alone,
    # z1 by pair 1 alone
    b = make_batch([0.5, 1.0], [0.5, 4.0], y_c=[0.5, None], z0=[1, None], z1=[None, -1])
    expected = -((0.5 * ls(0.0) + 0.5 * ls(0.0)) + ls(0.5) + ls(-4.0))
    assert cost_loss(b, PerStepSum()).item() == pytest.approx(expected, rel=1e-12)


def test_training_fits_the_normalisation_the_score_weights_differentiate():
    """With answers missing, the direct term (BradleyTerryStep, and the hypergradient's direct
    part) is the gradient of answered_mean, the loss that reward_loss + cost_loss give, and the
    score weights are N x its derivative by each pair's log-likelihood (less each question's
    mean): one objective for both parts of grad F."""
    from cbrlhf_core.losses import answered_mean, cost_loglik, questions, reward_loglik
    from cbrlhf_core.upper.estimators import reinforce_weights
    from cbrlhf_core.upper.steps import BradleyTerryStep

    class Scaled(nn.Module):  # one parameter, so the gradients can be compared as numbers
        ensemble = 1

        def __init__(self):
            super().__init__()
            self.w = nn.Parameter(torch.tensor(0.7, dtype=torch.float64))

        def forward(self, obs, act):
            return self.w * obs[..., 0]

    b = make_batch([2.0, -1.0, 0.5, 3.0], [0.5, 1.0, -2.0, 1.0], y_r=[1, None, 0, None],
                   y_c=[None, 1, 0.5, None], z0=[1, None, -1, -1], z1=[None, 1, None, None])
    reward, cost = Scaled(), Scaled()
    BradleyTerryStep(reward, cost, gamma=1.0).gradients(b)
    expected_r = torch.autograd.grad(reward_loss(b, reward), reward.w)[0]
    expected_c = torch.autograd.grad(cost_loss(b, cost), cost.w)[0]
    assert reward.w.grad.item() == pytest.approx(expected_r.item(), rel=1e-12)
    assert cost.w.grad.item() == pytest.approx(expected_c.item(), rel=1e-12)
    # a mean over all rows would weigh the 2 answered y_r as 2 of 4
    assert reward.w.grad.item() != pytest.approx(expected_r.item() / 2, rel=1e-3)

    parts = {**reward_loglik(b, reward, 1.0), **cost_loglik(b, cost, 1.0)}
    leaves = [f.detach().requires_grad_() for f, _ in questions(b, parts)]
    pieces = {"f_r": leaves[0], "f_c": leaves[1], "j_c0": parts["j_c0"], "j_c1": parts["j_c1"]}
    # answered_mean, with the z questions' log-likelihoods taken as leaves of their own
    total = sum(f.sum() / m.sum() for f, (_, m) in zip(leaves, questions(b, pieces)))
    assert total.item() == pytest.approx(answered_mean(b, parts).item(), rel=1e-12)
    d = torch.autograd.grad(total, leaves)
    weights = reinforce_weights(b, parts)
    n = len(b)
    # f_q is masked (m_q x the pair's log-likelihood): by the pair's own, m_q x d_q
    expect = sum(n * m_q * d_q * (f_q - (f_q * m_q).sum() / m_q.sum())
                 for d_q, f_q, (_, m_q) in zip(d, leaves, questions(b, parts)))
    assert torch.allclose(weights, expect.detach(), rtol=1e-12)


def test_log_likelihood_sums_eq3_and_eq4_with_discount():
    obs0 = torch.tensor([[[1.0], [2.0]]], dtype=torch.float64)
    obs1 = torch.tensor([[[0.0], [1.0]]], dtype=torch.float64)
    act = torch.zeros(1, 2, 1, dtype=torch.float64)
    one = torch.ones(1, dtype=torch.float64)
    b = PairBatch(obs0, act, obs1, act, one * 0, one, one, one, one, one, -one, one)
    f, parts = log_likelihood(b, PerStepSum(), PerStepSum(), gamma=0.5)
    j0, j1 = 1.0 + 0.5 * 2.0, 0.0 + 0.5 * 1.0
    expected = ls(j0 - j1) + ls(j1 - j0) + ls(j0) + ls(-j1)
    assert f.item() == pytest.approx(expected, rel=1e-12)
    assert parts["j_r0"].item() == pytest.approx(j0)


def test_reinforce_weights_leave_unanswered_questions_out():
    """A question nobody answered is not a perfect fit (f = 0): it adds nothing to the score
    weight, and each question is centred on the pairs that answered it."""
    from cbrlhf_core.upper.estimators import reinforce_weights

    n = 4
    f_r = torch.tensor([-1.0, -2.0, 0.0, -3.0])  # pair 2 skipped y_r: its f_r is 0
    m_r = torch.tensor([1.0, 1.0, 0.0, 1.0])
    ones, zeros = torch.ones(n), torch.zeros(n)
    batch = PairBatch(torch.zeros(n, 1, 1), torch.zeros(n, 1, 1), torch.zeros(n, 1, 1),
                      torch.zeros(n, 1, 1), zeros, m_r, zeros, zeros, zeros, zeros, zeros, zeros)
    w = reinforce_weights(batch, {"f_r": f_r})
    # answered mean -2; weights (f - (-2)) * 4/3 on the answered pairs, 0 on the skipped one
    assert torch.allclose(w, torch.tensor([1.0, 0.0, 0.0, -1.0]) * 4 / 3)
    # every question answered: plain f - mean(f)
    batch.m_r = ones
    w = reinforce_weights(batch, {"f_r": f_r})
    assert torch.allclose(w, f_r - f_r.mean())
    # with a cost model: y_c, z0 and z1 are questions of their own, each with its mask
    j_c0, j_c1 = torch.tensor([1.0, -1.0, 2.0, 0.5]), torch.tensor([0.0, 1.0, -2.0, 1.0])
    batch.z0, batch.m_z0 = torch.tensor([1.0, -1.0, 1.0, 1.0]), torch.tensor([1.0, 1.0, 0.0, 0.0])
    batch.z1, batch.m_z1 = torch.tensor([-1.0, 1.0, -1.0, 1.0]), zeros
    parts = {"f_r": f_r, "f_c": zeros, "j_c0": j_c0, "j_c1": j_c1}
    batch.m_c = zeros
    w = reinforce_weights(batch, parts)
    f_z0 = torch.nn.functional.logsigmoid(batch.z0 * j_c0)
    expect = (f_r - f_r.mean()) + batch.m_z0 * (f_z0 - f_z0[:2].mean()) * 2
    assert torch.allclose(w, expect)
