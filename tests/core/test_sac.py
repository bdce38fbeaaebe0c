"""The hand-written SAC update against the autograd reference: same parameters after each step."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch

from cbrlhf_core.config import LagrangeConfig, SACConfig
from cbrlhf_core.data.replay import SACBatch
from cbrlhf_core.lower.sac import LagrangianSAC, cost_bound, cost_bound_grad
from tests.core.sac_reference import reference_update

OBS, ACT, N = 7, 3, 32


def _batch(gen: torch.Generator) -> SACBatch:
    def r(*shape):
        return torch.randn(*shape, generator=gen)
    return SACBatch(obs=r(N, OBS), act=torch.rand(N, ACT, generator=gen) * 2 - 1, rew=r(N),
                    cost=r(N).abs(), next_obs=r(N, OBS),
                    done=(torch.rand(N, generator=gen) < 0.2).float())


def _state(sac: LagrangianSAC) -> dict[str, torch.Tensor]:
    out = {f"actor.{k}": v for k, v in sac.actor.state_dict().items()}
    out |= {f"critic.{k}": v for k, v in sac.critic.state_dict().items()}
    out |= {f"target.{k}": v for k, v in sac.critic_target.state_dict().items()}
    out["log_alpha"] = sac.log_alpha.detach()
    for name in ("actor_opt", "critic_opt"):
        opt = getattr(sac, name)
        if isinstance(opt, torch.optim.Adam):
            squares = [st["exp_avg_sq"] for st in opt.state_dict()["state"].values()]
        else:
            squares = opt.exp_avg_sq
        out |= {f"{name}.{i}.exp_avg_sq": t for i, t in enumerate(squares)}
    return out


def _textbook_optimizers(sac: LagrangianSAC) -> None:
    """torch.optim.Adam in place of the fused one, for the reference."""
    cfg = sac.cfg
    sac.actor_opt = torch.optim.Adam(sac.actor.parameters(), lr=cfg.lr, betas=cfg.betas)
    sac.critic_opt = torch.optim.Adam(sac.critic.parameters(), lr=cfg.lr, betas=cfg.betas)
    sac.alpha_opt = torch.optim.Adam([sac.log_alpha], lr=cfg.lr, betas=cfg.betas)


@pytest.mark.parametrize("lam,learn_temperature,cost_critic,cost_critics,ucb",
                         [(0.0, True, True, 1, 0.0), (0.7, True, True, 1, 0.0),
                          (2.5, False, True, 1, 0.0), (0.0, True, False, 1, 0.0),
                          (1.5, True, True, 4, 0.5), (1.5, True, True, 3, 0.0)])
def test_update_matches_autograd_reference(lam, learn_temperature, cost_critic, cost_critics,
                                           ucb):
    torch.manual_seed(0)
    cfg = SACConfig(hidden=(32, 32), batch_size=N, target_update_every=2,
                    learn_temperature=learn_temperature)
    lagrange = LagrangeConfig(init=lam, cost_critics=cost_critics, cost_ucb=ucb)
    ours = LagrangianSAC(OBS, ACT, cfg, lagrange, -np.ones(ACT), 2 * np.ones(ACT),
                         cost_critic=cost_critic)
    assert ours.critic.members == (2 + cost_critics if cost_critic else 2)
    ref, initial = copy.deepcopy(ours), copy.deepcopy(ours)
    _textbook_optimizers(ref)
    gen = torch.Generator().manual_seed(1)
    for step in range(4):
        batch = _batch(gen)
        torch.manual_seed(100 + step)
        ours.update(batch)
        torch.manual_seed(100 + step)
        reference_update(ref, batch)
        for key in ours.metrics:
            assert float(ours.metrics[key]) == pytest.approx(float(ref.metrics[key]), rel=1e-5,
                                                             abs=1e-6), key
        a, b = _state(ours), _state(ref)
        assert a.keys() == b.keys()
        for key in a:
            torch.testing.assert_close(a[key], b[key], rtol=1e-4, atol=1e-6, msg=key)
    # the steps moved the parameters: the comparison is not between two untouched networks
    for net in ("actor", "critic", "critic_target"):
        moved = [not torch.allclose(p, q) for p, q in zip(getattr(ours, net).parameters(),
                                                            getattr(initial, net).parameters())]
        assert all(moved), net


def test_optimizer_state_round_trips():
    cfg = SACConfig(hidden=(16,), batch_size=N)
    sac = LagrangianSAC(OBS, ACT, cfg, LagrangeConfig(), -np.ones(ACT), np.ones(ACT))
    gen = torch.Generator().manual_seed(2)
    for _ in range(3):
        sac.update(_batch(gen))
    fresh = LagrangianSAC(OBS, ACT, cfg, LagrangeConfig(), -np.ones(ACT), np.ones(ACT))
    fresh.load_state_dict(sac.state_dict())
    batch = _batch(gen)
    torch.manual_seed(5)
    sac.update(batch)
    torch.manual_seed(5)
    fresh.update(batch)
    for p, q in zip(sac.actor.parameters(), fresh.actor.parameters()):
        torch.testing.assert_close(p, q, rtol=0, atol=0)


def test_without_a_cost_critic_reading_q_c_is_refused():
    sac = LagrangianSAC(OBS, ACT, SACConfig(hidden=(16,), batch_size=N), LagrangeConfig(),
                        -np.ones(ACT), np.ones(ACT), cost_critic=False)
    with pytest.raises(ValueError, match="no cost critic"):
        sac.cost_value(torch.zeros(3, OBS))


def test_the_cost_bound_is_the_ensembles_upper_confidence_bound():
    q = torch.tensor([[1.0, 2.0], [3.0, 2.0], [5.0, 2.0], [7.0, 2.0]])  # 4 critics, 2 rows
    bound = cost_bound(q, 0.5)
    # row 0: mean 4, population std sqrt(5); row 1: no spread
    assert bound.tolist() == pytest.approx([4 + 0.5 * 5 ** 0.5, 2.0])
    assert cost_bound(q, 0.0).tolist() == pytest.approx([4.0, 2.0])
    assert cost_bound(q[:1], 0.5).tolist() == pytest.approx([1.0, 2.0])  # one critic: itself
    leaf = q.clone().requires_grad_(True)
    cost_bound(leaf, 0.5).sum().backward()
    torch.testing.assert_close(cost_bound_grad(q, 0.5)[:, 0], leaf.grad[:, 0])
    # at zero spread the subgradient is the mean's (autograd's std gives nan there)
    assert cost_bound_grad(q, 0.5)[:, 1].tolist() == pytest.approx([0.25] * 4)

