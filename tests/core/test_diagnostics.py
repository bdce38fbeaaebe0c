"""Diagnostics and the dual step's measure of J_c, on hand-made cases."""

import math

import numpy as np
import pytest
import torch
from torch import nn

from cbrlhf_core.data.replay import ReplayBuffer
from cbrlhf_core.diagnostics import cost_agreement, cost_on_violations, label_accuracy
from cbrlhf_core.losses import PairBatch, window_sums


class FirstFeature(nn.Module):
    """A per-step model whose value is the observation's first coordinate."""

    def forward(self, obs, act):
        return obs[..., 0]


def batch_of(values0, values1, y_r, y_c, z0, z1):
    """Pairs of 2-step clips whose per-step feature is the given value at both steps."""
    def clips(values):
        obs = torch.tensor(values, dtype=torch.float32).view(-1, 1, 1).expand(-1, 2, 1).clone()
        return obs, torch.zeros(len(values), 2, 1)

    o0, a0 = clips(values0)
    o1, a1 = clips(values1)
    t = lambda v: torch.tensor(v, dtype=torch.float32)  # noqa: E731
    ones = torch.ones(len(values0))
    return PairBatch(o0, a0, o1, a1, t(y_r), ones, t(y_c), ones.clone(), t(z0), ones.clone(),
                     t(z1), ones.clone())


def test_label_accuracy_reads_the_papers_encoding():
    model = FirstFeature()
    # pair 0: tau0 higher (y_r = 0 right); tau0 costlier so tau1 safer (y_c = 0 right);
    # pair 1: tau1 higher but y_r says tau0 (wrong); y_c = 1 says tau0 safer, and it is (right);
    # pair 2: an "equal" answer for y_r and y_c, which does not count
    batch = batch_of([2.0, -1.0, 0.5], [-3.0, 1.0, 0.5], y_r=[0, 0, 0.5], y_c=[0, 1, 0.5],
                     z0=[1, -1, 1], z1=[-1, 1, -1])
    acc = label_accuracy(batch, model, model, gamma=1.0)
    assert acc["diag/acc_y_r"] == pytest.approx(0.5)
    assert acc["diag/acc_y_c"] == pytest.approx(1.0)
    # J_c of the six clips: 4, -6 | -2, 2 | 1, 1 against z = 1, -1 | -1, 1 | 1, -1
    assert acc["diag/acc_z"] == pytest.approx(5 / 6)
    assert acc["diag/violating_share_z"] == pytest.approx(0.5)


def test_cost_agreement_counts_signs_and_correlates():
    learned = np.array([3.0, -2.0, 1.0, -1.0])
    gt = np.array([10.0, 0.0, 0.0, 0.0])
    out = cost_agreement(learned, gt)
    assert out["diag/cost_sign_agreement"] == pytest.approx(0.75)
    assert out["diag/cost_correlation"] == pytest.approx(np.corrcoef(learned, gt)[0, 1])
    assert "diag/cost_correlation" not in cost_agreement(learned, np.zeros(4))  # undefined


def test_cost_on_violations_splits_value_and_action_gradient_by_the_ground_truth():
    class Cost(nn.Module):  # c = scale * (a . w) + obs[0]: gradient in a is scale * w
        def forward(self, obs, act):
            scale = torch.where(obs[:, 1] > 0, 3.0, 0.5)
            return scale * (act @ torch.tensor([0.6, 0.8])) + obs[:, 0]

    obs = torch.tensor([[1.0, 1.0], [2.0, 1.0], [-1.0, -1.0], [0.0, -1.0]])
    act = torch.tensor([[1.0, 0.0], [0.0, 1.0], [0.0, 0.0], [1.0, 1.0]])
    gt = torch.tensor([0.5, 1.5, 0.0, 0.0])  # the first two violate
    out = cost_on_violations(Cost(), obs, act, gt)
    assert out["violating_share"] == pytest.approx(0.5)
    assert out["cost_violating"] == pytest.approx((3 * 0.6 + 1 + 3 * 0.8 + 2) / 2)
    assert out["cost_safe"] == pytest.approx((-1 + 0.5 * 1.4) / 2)
    assert out["grad_violating"] == pytest.approx(3.0)  # |scale * w|, |w| = 1
    assert out["grad_safe"] == pytest.approx(0.5)
    assert out["gt_cost_violating"] == pytest.approx(1.0)
    assert "cost_violating" not in cost_on_violations(Cost(), obs[2:], act[2:], gt[2:])


def test_window_sums_are_discounted_clip_returns():
    v = torch.tensor([1.0, 2.0, 3.0, 4.0])
    assert window_sums(v, 2, 0.5).tolist() == pytest.approx([2.0, 3.5, 5.0])
    assert window_sums(v, 10, 1.0).tolist() == pytest.approx([10.0])  # a short run: one window


def test_recent_clip_costs_stay_inside_episodes_and_take_the_worst_window():
    buf = ReplayBuffer(16, 1, 1, 1, 1)
    # episode 0: costs 0 0 5 0 | episode 1: costs -1 -1 -1 -1 -1 -1
    for ep, costs in ((0, [0, 0, 5, 0]), (1, [-1] * 6)):
        for t, c in enumerate(costs):
            buf.add(obs=[0.0], act=[0.0], c_hat=float(c), episode=ep, step=t)
    worst, mean, steps = buf.recent_clip_costs(100, length=2, gamma=1.0)
    assert worst.tolist() == pytest.approx([5.0, -2.0])
    assert mean.tolist() == pytest.approx([10 / 3, -2.0])
    assert steps.tolist() == [4, 6]
    # only the last 3 steps: a part of episode 1
    worst, _, steps = buf.recent_clip_costs(3, length=2, gamma=1.0)
    assert worst.tolist() == pytest.approx([-2.0]) and steps.tolist() == [3]
    assert math.isclose(float(buf.recent_clip_costs(0, 2, 1.0)[0].numel()), 0)


def test_upper_losses_are_logged_on_the_batch_their_name_says():
    from cbrlhf_core.losses import log_likelihood
    from cbrlhf_core.models.networks import StateActionModel
    from cbrlhf_core.upper.estimators import estimate_upper_terms

    torch.manual_seed(0)
    reward, cost = StateActionModel(1, 1, (8,)), StateActionModel(1, 1, (8,))
    direct = batch_of([2.0, -1.0], [-3.0, 1.0], y_r=[0, 1], y_c=[0, 1], z0=[1, -1], z1=[-1, 1])
    fresh = batch_of([0.5, 4.0, -2.0], [1.0, -4.0, 2.0], y_r=[1, 0, 0], y_c=[1, 1, 0],
                     z0=[1, 1, -1], z1=[-1, 1, 1])
    _, stats = estimate_upper_terms(fresh, reward, cost, alpha=0.2, lam=0.0, gamma=0.99, j_c=-1.0,
                                    score_estimator="lambda-only", direct=direct)
    for batch, suffix in ((direct, ""), (fresh, "_fresh")):
        with torch.no_grad():
            f, parts = log_likelihood(batch, reward, cost, 0.99)
        assert stats[f"F{suffix}"] == pytest.approx(float(-f.mean()))
        assert stats[f"L_r{suffix}"] == pytest.approx(float(-parts["f_r"].mean()))
        assert stats[f"L_c{suffix}"] == pytest.approx(float(-(parts["f_c"] + parts["f_z"]).mean()))
