"""The ablation switches of the upper level: `upper.bilevel` and `upper.lambda_path`."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from cbrlhf_core.config import LagrangeConfig, SACConfig, UpperConfig, preset
from cbrlhf_core.feedback import SyntheticOracle
from cbrlhf_core.lower.sac import LagrangianSAC
from cbrlhf_core.queries import CurrentPolicyQueries
from cbrlhf_core.trainer import Trainer
from cbrlhf_core.upper.estimators import estimate_upper_terms
from cbrlhf_core.upper.steps import BradleyTerryStep, HypergradientStep
from tests.core.test_upper_terms import _neural_case


@pytest.mark.parametrize("algorithm", ["cb-rlhf", "parl"])
def test_bilevel_off_fits_by_bradley_terry_on_the_same_current_policy_queries(algorithm):
    steps = {}
    for bilevel in (True, False):
        cfg = preset("test")
        cfg.env, cfg.algorithm, cfg.upper.bilevel = "Swimmer", algorithm, bilevel
        trainer = Trainer(cfg, SyntheticOracle(seed=0))
        assert isinstance(trainer.queries, CurrentPolicyQueries)
        steps[bilevel] = trainer.upper_step
    assert isinstance(steps[True], HypergradientStep)
    assert isinstance(steps[False], BradleyTerryStep)


def _step(lambda_path: bool, batch, reward, cost, lam: float) -> HypergradientStep:
    sac = LagrangianSAC(batch.obs0.shape[-1], batch.act0.shape[-1], SACConfig(hidden=(8,)),
                        LagrangeConfig(init=lam), -np.ones(2), np.ones(2))
    sac.critic.double()
    sac.actor.double()
    cfg = UpperConfig(lambda_path=lambda_path, indirect_ratio_max=float("inf"))
    step = HypergradientStep(reward, cost, sac, cfg, 0.9, "lambda-only", lambda: 0.5)
    step.prepare(batch, eps=1e-8, iteration=1)
    return step


def test_lambda_path_off_takes_grad_F_alone_and_on_adds_the_path_through_lambda_star():
    batch, reward, cost, kw = _neural_case()
    mask = torch.ones(batch.obs0.shape[:2], dtype=torch.float64)
    fresh = dataclasses.replace(batch, adv_c0=None, adv_c1=None, var_qc0=None, var_qc1=None,
                                step0=mask, step1=mask.clone())
    grads = {}
    for on in (True, False):
        step = _step(on, fresh, reward, cost, lam=kw["lam"])
        for p in [*reward.parameters(), *cost.parameters()]:
            p.grad = None
        step.gradients(batch)
        grads[on] = torch.cat([p.grad.reshape(-1) for p in [*reward.parameters(),
                                                             *cost.parameters()]])
        terms, _ = estimate_upper_terms(step.fresh, reward, cost, alpha=step.sac.alpha,
                                        lam=step.sac.lam, gamma=0.9, j_c=step.j_c,
                                        score_estimator="lambda-only", direct=batch)
        grad_F = torch.cat([terms.grad_F_phi, terms.grad_F_psi])
        if not on:
            torch.testing.assert_close(grads[on], grad_F, rtol=0, atol=0)
        else:
            assert (grads[on] - grad_F).norm() > 1e-3 * grad_F.norm()
    assert "upper/kappa_phi" not in step.last  # no Proposition 1 branch without the path


def test_the_lambda_paths_settings_change_cb_rlhfs_run_and_no_other():
    """What lets a run made at another bound stand for this one (algorithms.unread_settings):
    with the path removed or its bound changed, the histories of Safe RLHF, PARL, sac-lag and
    CB-RLHF's ablation are the same to the bit, and so is CB-RLHF's without the path at any
    bound; CB-RLHF's with the path is not."""
    def history(algorithm: str, **upper) -> list[dict]:
        cfg = preset("test")
        cfg.env, cfg.algorithm = "Swimmer", algorithm
        cfg.upper = dataclasses.replace(cfg.upper, **upper)
        return [{k: v for k, v in m.items() if not k.startswith("time/")}
                for m in Trainer(cfg, SyntheticOracle(seed=0)).run()]

    for algorithm, own in (("safe-rlhf", {}), ("parl", {}), ("sac-lag", {}),
                           ("cb-rlhf", {"bilevel": False})):
        assert history(algorithm, **own) == history(algorithm, **own, lambda_path=False,
                                                    indirect_ratio_max=10.0), algorithm
    assert history("cb-rlhf", lambda_path=False) == history("cb-rlhf", lambda_path=False,
                                                            indirect_ratio_max=10.0)
    assert history("cb-rlhf") != history("cb-rlhf", lambda_path=False)
