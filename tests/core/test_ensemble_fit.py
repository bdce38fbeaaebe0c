"""PEBBLE's reward ensemble: each member fits its own minibatches (B-Pref), so the members
agree where labels are dense and differ where they are scarce -- what disagreement sampling
reads -- and PEBBLE's schedule (first query uniform, critics reset after pre-training)."""

from __future__ import annotations

import pytest
import torch

from cbrlhf_core.config import preset
from cbrlhf_core.feedback import SyntheticOracle
from cbrlhf_core.losses import PairBatch
from cbrlhf_core.models.networks import StateActionModel
from cbrlhf_core.queries import query_scores, rank_correlation
from cbrlhf_core.trainer import Trainer
from cbrlhf_core.upper.steps import BradleyTerryStep

T = 4  # steps per clip


def true_reward(obs):
    return obs[..., 0] - obs[..., 1]


def labelled_pairs(n: int, centre: float, gen: torch.Generator) -> PairBatch:
    """n pairs of clips with states near `centre`, labelled by the true reward."""
    obs0 = centre + 0.5 * torch.randn(n, T, 2, generator=gen)
    obs1 = centre + 0.5 * torch.randn(n, T, 2, generator=gen)
    act0, act1 = torch.zeros(n, T, 1), torch.zeros(n, T, 1)
    y = (true_reward(obs1).sum(-1) > true_reward(obs0).sum(-1)).float()
    ones, zeros = torch.ones(n), torch.zeros(n)
    return PairBatch(obs0, act0, obs1, act1, y, ones, zeros, zeros, zeros, zeros, zeros, zeros,
                     torch.ones(n, T), torch.ones(n, T))


def disagreement(model: StateActionModel, batch: PairBatch) -> float:
    with torch.no_grad():
        j0 = model.members(batch.obs0, batch.act0).sum(-1)
        j1 = model.members(batch.obs1, batch.act1).sum(-1)
    return float(torch.sigmoid(j1 - j0).std(0).mean())


def member_accuracy(model: StateActionModel, batch: PairBatch) -> torch.Tensor:
    with torch.no_grad():
        d = model.members(batch.obs1, batch.act1).sum(-1) - model.members(batch.obs0, batch.act0).sum(-1)
    return ((d > 0).float() == batch.y_r).float().mean(-1)  # per member


def fit(fit_mode: str, seed: int = 0) -> tuple[StateActionModel, PairBatch, PairBatch]:
    torch.manual_seed(seed)
    gen = torch.Generator().manual_seed(seed)
    model = StateActionModel(2, 1, (32, 32), ensemble=5, output="linear")
    dense, scarce = labelled_pairs(400, 0.0, gen), labelled_pairs(3, 4.0, gen)
    labels = dense.concat(scarce)
    step = BradleyTerryStep(model, None, gamma=1.0, reward_fit=fit_mode)
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    for _ in range(400):
        shape = (32,) if step.minibatches == 1 else (step.minibatches, 32)
        opt.zero_grad(set_to_none=True)
        step.gradients(labels.index(torch.randint(0, len(labels), shape, generator=gen)))
        opt.step()
    return model, labelled_pairs(200, 0.0, gen), labelled_pairs(200, 4.0, gen)


def test_members_agree_where_labels_are_dense_and_differ_where_scarce():
    # (the margins hold on seeds 0-4: scarce/dense 2.2-6.3, mean-fit/member-fit 3.1-15)
    model, dense_test, scarce_test = fit("members")
    assert bool((member_accuracy(model, dense_test) > 0.9).all())  # every member fits alone
    assert disagreement(model, scarce_test) > 2 * disagreement(model, dense_test)


def test_fitting_through_the_mean_keeps_the_members_apart_where_labels_are_dense():
    """The defect fixed: trained through their mean, the members get one signal and keep
    their initial spread where labels are plentiful, so disagreement does not say where
    labels are missing."""
    members, dense_test, _ = fit("members")
    mean, _, _ = fit("mean")
    assert disagreement(mean, dense_test) > 2 * disagreement(members, dense_test)


def test_each_member_gets_its_own_minibatch():
    model = StateActionModel(2, 1, (8,), ensemble=3)
    obs = torch.randn(3, 5, T, 2)
    out = model.each_member(obs, torch.zeros(3, 5, T, 1))
    for j in range(3):
        assert torch.allclose(out[j], model.members(obs[j], torch.zeros(5, T, 1))[j], atol=1e-6)
    with pytest.raises(ValueError, match="leading dimension of 3"):
        model.each_member(obs[:2], torch.zeros(2, 5, T, 1))


def test_query_scores_rank_as_bpref_does():
    # members' P(tau1 > tau0) for three pairs: split, agreed-unsure, agreed-sure
    p1 = torch.tensor([[0.1, 0.5, 0.95], [0.9, 0.5, 0.97], [0.5, 0.5, 0.96]])
    assert int(query_scores(p1, "disagreement").argmax()) == 0
    assert int(query_scores(p1, "entropy").argmax()) == 1
    with pytest.raises(ValueError, match="disagreement"):
        query_scores(p1, "variance")
    assert rank_correlation(torch.tensor([1.0, 2, 3, 4]), torch.tensor([2.0, 4, 6, 9])) == 1.0


def pebble_run(**overrides) -> tuple[Trainer, list[dict]]:
    cfg = preset("test")
    cfg.env, cfg.algorithm = "Swimmer", "pebble"
    cfg.total_steps = 3 * cfg.steps_per_iter
    for k, v in overrides.items():
        setattr(cfg, k, v)
    trainer = Trainer(cfg, SyntheticOracle(seed=0))
    return trainer, trainer.run()


def test_pebble_schedule_first_query_uniform_then_ranked_and_critics_reset_once():
    trainer, history = pebble_run()
    assert trainer.cfg.feedback.candidates_factor == 10
    first, later = history[0], history[1:]
    assert "diag/query_score_error_rank_corr" not in first  # uniform: nothing fitted yet
    assert all("diag/query_score_error_rank_corr" in m for m in later)
    assert first.get("train/critic_reset") == 1.0
    assert not any("train/critic_reset" in m for m in later)


def test_critic_reset_gives_fresh_critics_equal_targets_and_fresh_moments():
    trainer, _ = pebble_run(total_steps=preset("test").steps_per_iter,
                            reset_critic_after_unsupervised=False)
    sac = trainer.sac
    assert "train/critic_reset" not in trainer.history[0]  # switched off
    before = [p.clone() for p in sac.critic.parameters()]
    assert not all(torch.equal(a, b) for a, b in zip(before, sac.critic_target.parameters()))
    sac.reset_critics()
    after = list(sac.critic.parameters())
    assert all(not torch.equal(a, b) for a, b in zip(before, after))
    assert all(torch.equal(a, b) for a, b in zip(after, sac.critic_target.parameters()))
    assert all(float(m.abs().sum()) == 0 for m in sac.critic_opt.exp_avg)


def test_partial_rank_correlation_removes_what_the_margin_explains():
    from cbrlhf_core.queries import partial_rank_correlation

    g = torch.Generator().manual_seed(0)
    margin = torch.rand(500, generator=g)
    noise_x, noise_y = torch.randn(500, generator=g), torch.randn(500, generator=g)
    x, y = margin + 0.05 * noise_x, margin + 0.05 * noise_y  # related only through the margin
    assert rank_correlation(x, y) > 0.9
    assert abs(partial_rank_correlation(x, y, margin)) < 0.15
    shared = torch.randn(500, generator=g)  # a link of their own survives
    assert partial_rank_correlation(margin + 0.05 * shared, margin + 0.05 * shared + 0.01 * noise_y,
                                    margin) > 0.8
