"""The successor-gradient critic (cbrlhf_core/upper/successor.py): its features are the last
layer's gradient, its TD fixed point is M, and its score sums enter grad F for that layer only."""

from __future__ import annotations

import pytest
import torch

from cbrlhf_core.config import preset
from cbrlhf_core.data.replay import SACBatch
from cbrlhf_core.feedback import SyntheticOracle
from cbrlhf_core.losses import PairBatch
from cbrlhf_core.models.networks import StateActionModel
from cbrlhf_core.trainer import Trainer
from cbrlhf_core.upper.estimators import estimate_upper_terms, reinforce_weights
from cbrlhf_core.upper.successor import SuccessorCritic, last_layer_gradient, last_layer_params


def test_features_are_the_last_layers_gradient_in_parameter_order():
    for members, output in ((1, "tanh"), (3, "tanh"), (2, "linear")):
        torch.manual_seed(members)
        model = StateActionModel(3, 2, (8, 5), ensemble=members, output=output)
        obs, act = torch.randn(4, 3), torch.randn(4, 2)
        g = last_layer_gradient(model, obs, act)
        for i in range(4):
            grads = torch.autograd.grad(model(obs[i:i + 1], act[i:i + 1]).sum(),
                                        last_layer_params(model))
            assert torch.allclose(g[i], torch.cat([x.reshape(-1) for x in grads]), atol=1e-6)


class FixedActor(torch.nn.Module):
    """Always the same action: M then has a closed form on a self-loop."""

    def __init__(self, action: torch.Tensor):
        super().__init__()
        self.action = action

    def sample(self, obs):
        return self.action.expand(obs.shape[0], -1), torch.zeros(obs.shape[0])


@pytest.mark.parametrize("head,next_actions", [("full", 1), ("next", 1), ("next", 4), ("dueling", 1)])
def test_td_learns_the_successor_features_of_a_self_loop(head, next_actions):
    torch.manual_seed(0)
    model = StateActionModel(2, 1, (16,), output="linear")
    a_star = torch.tensor([[0.5]])
    gamma = 0.8
    critic = SuccessorCritic(model, FixedActor(a_star), gamma, (64, 64), 3e-3, 0.05,
                             torch.device("cpu"), head=head, next_actions=next_actions)
    states = torch.randn(64, 2)
    for _ in range(3000):
        i = torch.randint(0, 64, (64,))
        obs, act = states[i], torch.rand(64, 1) * 2 - 1
        critic.update(SACBatch(obs, act, torch.zeros(64), torch.zeros(64), obs, torch.zeros(64)))
    obs, act = states[:16], torch.rand(16, 1) * 2 - 1
    # s' = s and a' = a*: M(s, a) = g(s, a) + gamma / (1 - gamma) g(s, a*)
    exact = (last_layer_gradient(model, obs, act)
             + gamma / (1 - gamma) * last_layer_gradient(model, obs, a_star.expand(16, -1)))
    learned = critic.value(obs, act)
    err = (learned - exact).norm() / exact.norm()
    assert err < 0.1, float(err)
    # the centred sum over a clip: M(s, a) - M(s, a*) = g(s, a) - g(s, a*)
    sums = critic.score_sums(obs.view(4, 4, 2), act.view(4, 4, 1), torch.ones(4, 4), samples=2)
    centred = (last_layer_gradient(model, obs, act)
               - last_layer_gradient(model, obs, a_star.expand(16, -1))).view(4, 4, -1).sum(1)
    # the "next" head's first step is exact: only E M(s', a') is learned, the same for every a
    assert (sums - centred).norm() / centred.norm() < (0.2 if head == "full" else 0.02)


def test_score_sums_enter_grad_F_for_the_last_layer_only():
    torch.manual_seed(1)
    n, t = 6, 3
    model = StateActionModel(2, 1, (4,), output="linear")
    obs0, obs1 = torch.randn(n, t, 2), torch.randn(n, t, 2)
    act0, act1 = torch.randn(n, t, 1), torch.randn(n, t, 1)
    ones, zeros = torch.ones(n), torch.zeros(n)
    y = (torch.rand(n) > 0.5).float()
    dim = sum(p.numel() for p in last_layer_params(model))
    s0, s1 = torch.randn(n, dim), torch.randn(n, dim)
    batch = PairBatch(obs0, act0, obs1, act1, y, ones, zeros, zeros, zeros, zeros, zeros, zeros,
                      score_r0=s0, score_r1=s1)
    kw = dict(alpha=0.5, lam=0.0, gamma=0.99, j_c=0.0)
    plain, _ = estimate_upper_terms(batch, model, None, score_estimator="lambda-only", **kw)
    learned, _ = estimate_upper_terms(batch, model, None, score_estimator="successor", **kw)
    diff = learned.grad_F_phi - plain.grad_F_phi
    from cbrlhf_core.losses import log_likelihood

    _, parts = log_likelihood(batch, model, None, 0.99)
    fd = reinforce_weights(batch, parts)
    assert torch.allclose(diff[-dim:], -(fd @ (s0 + s1)) / (n * 0.5), atol=1e-6)
    assert torch.equal(diff[:-dim], torch.zeros_like(diff[:-dim]))


def test_cb_rlhf_and_parl_train_and_resume_with_the_successor_estimator(tmp_path):
    for algo in ("cb-rlhf", "parl"):
        cfg = preset("test")
        cfg.env, cfg.algorithm = "Swimmer", algo
        cfg.total_steps = 3 * cfg.steps_per_iter
        cfg.upper.score_estimator = "successor"
        out = tmp_path / algo
        full = Trainer(cfg, SyntheticOracle(seed=0), out_dir=out).run()
        assert set(Trainer(cfg, SyntheticOracle(seed=0)).successors) == (
            {"reward", "cost"} if algo == "cb-rlhf" else {"reward"})
        assert "upper/successor_td_reward" in full[-1]
        assert full[-1]["upper/norm_grad_F_phi"] > 0
        # stop after 2 iterations, resume: the third equals the uninterrupted run's
        cfg2 = preset("test")
        cfg2.env, cfg2.algorithm, cfg2.total_steps = "Swimmer", algo, 3 * cfg.steps_per_iter
        cfg2.upper.score_estimator = "successor"
        part = Trainer(cfg2, SyntheticOracle(seed=0), out_dir=tmp_path / f"{algo}-part")
        part.outer_iteration(1)
        part.outer_iteration(2)
        resumed = Trainer.resume(tmp_path / f"{algo}-part" / "checkpoint.pt", SyntheticOracle(seed=0))
        last = resumed.outer_iteration(3)
        keys = [k for k in full[-1] if not k.startswith("time/")]
        assert {k: last[k] for k in keys} == {k: full[-1][k] for k in keys}
