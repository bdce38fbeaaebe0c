"""The lower level's ways of holding the constraint (cbrlhf_core/lower/dual.py, the inner loop's
early termination): their mechanics by hand, and today's dual ascent unchanged."""

import numpy as np
import pytest

from cbrlhf_core.config import (
    KIND_SETTINGS,
    ConfigError,
    LagrangeConfig,
    SACConfig,
    build_config,
    config_text,
    from_dict,
    preset,
    to_dict,
)
from cbrlhf_core.feedback import SyntheticOracle
from cbrlhf_core.lower.sac import LagrangianSAC
from cbrlhf_core.trainer import Trainer


def lambdas(cfg: LagrangeConfig, costs: list[float]) -> list[float]:
    sac = LagrangianSAC(3, 1, SACConfig(hidden=(8,)), cfg, np.array([-1.0]), np.array([1.0]))
    out = []
    for j_c in costs:
        sac.dual_update(j_c)
        out.append(sac.lam)
    return out


def test_dual_ascent_integrates_the_cost_with_its_margin():
    cfg = LagrangeConfig(lr=0.5, margin=0.25, lambda_max=2.0)
    # lambda <- clip(lambda + 0.5 (J + 0.25), 0, 2): a safe cost below the margin still lowers it
    assert lambdas(cfg, [1.0, 1.0, -0.75, -2.0, 10.0]) == pytest.approx(
        [0.625, 1.25, 1.0, 0.125, 2.0])


def test_pid_answers_a_step_in_the_cost_at_once_by_each_term():
    cfg = LagrangeConfig(kind="pid", pid_kp=1.0, pid_ki=0.1, pid_kd=2.0, pid_smoothing=0.0,
                         lambda_max=100.0)
    # safe, safe, then a step to J = 1 held: P = J, I += 0.1 J (kept >= 0), D = 2 x the rise
    got = lambdas(cfg, [-1.0, -1.0, 1.0, 1.0, 1.0, -1.0])
    assert got == pytest.approx([0.0, 0.0, 1.0 + 0.1 + 2.0 * 2.0, 1.0 + 0.2, 1.0 + 0.3,
                                 0.0])
    # dual ascent at the integral's rate moves by 0.1 a step: the PID's answer is 25x larger
    plain = lambdas(LagrangeConfig(lr=0.1), [-1.0, -1.0, 1.0])
    assert plain[-1] == pytest.approx(0.1) and got[2] > 25 * plain[-1]


def test_pid_smooths_what_its_proportional_and_derivative_terms_read():
    cfg = LagrangeConfig(kind="pid", pid_kp=1.0, pid_ki=0.0, pid_kd=1.0, pid_smoothing=0.5,
                         margin=0.5)
    # smoothed J: 0, 0.5, 0.75; error = smoothed + margin; D = the smoothed rise
    assert lambdas(cfg, [0.0, 1.0, 1.0]) == pytest.approx([0.5, 1.0 + 0.5, 1.25 + 0.25])


def test_pid_state_survives_a_checkpoint():
    cfg = LagrangeConfig(kind="pid", pid_kp=0.5, pid_ki=0.2, pid_kd=1.0)
    sac = LagrangianSAC(3, 1, SACConfig(hidden=(8,)), cfg, np.array([-1.0]), np.array([1.0]))
    for j in (0.3, 0.8):
        sac.dual_update(j)
    again = LagrangianSAC(3, 1, SACConfig(hidden=(8,)), cfg, np.array([-1.0]), np.array([1.0]))
    again.load_state_dict(sac.state_dict())
    sac.dual_update(0.5)
    again.dual_update(0.5)
    assert again.lam == sac.lam and again.dual.integral == sac.dual.integral


def test_bad_lower_level_settings_are_refused():
    for override, needle in ((dict(kind="pi"), "lagrange.kind must be one of"),
                             (dict(margin=-1.0), "lagrange.margin must be >= 0"),
                             (dict(pid_smoothing=1.0), "pid_smoothing"),
                             (dict(threshold_margin=1.0), "threshold_margin must be in")):
        cfg = preset("test")
        for k, v in override.items():
            setattr(cfg.lagrange, k, v)
        with pytest.raises(ConfigError, match=needle):
            cfg.validate()


def _lagrange(*overrides: str, preset_name: str = "test") -> LagrangeConfig:
    return build_config(preset_name, "Swimmer", "sac-lag", 0,
                        overrides=list(overrides)).lagrange


def test_a_kind_brings_its_settings_except_those_given_beside_it_in_any_order():
    # one setting gives Algorithm 1 as written, whatever the defaults are
    paper = _lagrange("lagrange.kind=early-termination", "lagrange.kind=dual-ascent")
    assert (paper.lr, paper.terminate_on_violation, paper.termination_penalty) == \
        (0.05, False, 0.0)
    # from the paper preset's dual ascent, the kind brings its own (not the defaults' luck)
    assert _lagrange(preset_name="paper").terminate_on_violation is False
    held = _lagrange("lagrange.kind=early-termination", preset_name="paper")
    assert (held.lr, held.terminate_on_violation, held.termination_penalty) == (0.15, True, 10.0)
    nested = _lagrange('lagrange={"kind": "early-termination"}', preset_name="paper")
    assert (nested.lr, nested.terminate_on_violation) == (0.15, True)
    # a setting given beside the kind wins, before it or after it
    for order in (("lagrange.lr=0.3", "lagrange.kind=early-termination"),
                  ("lagrange.kind=early-termination", "lagrange.lr=0.3")):
        mixed = _lagrange(*order, preset_name="paper")
        assert (mixed.lr, mixed.terminate_on_violation, mixed.termination_penalty) == \
            (0.3, True, 10.0)
    # a saved config keeps its values; one from before the strategies ran dual ascent
    saved = to_dict(build_config("test", "Swimmer", "sac-lag", 0,
                                 overrides=["lagrange.kind=early-termination",
                                            "lagrange.termination_penalty=3"]))
    again = from_dict(saved).lagrange
    assert (again.kind, again.termination_penalty, again.lr) == ("early-termination", 3.0, 0.15)
    for name in ("kind", "terminate_on_violation", "termination_penalty"):
        del saved["lagrange"][name]
    saved["lagrange"]["lr"] = 0.2
    old = from_dict(saved).lagrange
    assert (old.kind, old.terminate_on_violation, old.termination_penalty, old.lr) == \
        ("dual-ascent", False, 0.0, 0.2)
    assert "kind: dual-ascent" in config_text(from_dict(saved))
    # before learned_termination, termination also read a learned cost: such a config keeps
    # doing so; for the ground-truth bound, which learns none, the setting stays off
    for algorithm, learned in (("cb-rlhf", True), ("sac-lag", False)):
        older = to_dict(build_config("test", "Swimmer", algorithm, 0))
        del older["lagrange"]["learned_termination"]
        assert from_dict(older).lagrange.learned_termination is learned


def _trainer(algorithm: str, **lagrange) -> Trainer:
    cfg = preset("test")
    cfg.env, cfg.algorithm = "Swimmer", algorithm
    for k, v in lagrange.items():
        setattr(cfg.lagrange, k, v)
    return Trainer(cfg, SyntheticOracle(seed=0))


def test_early_termination_ends_an_episode_at_its_first_violating_step():
    trainer = _trainer("sac-lag", terminate_on_violation=True, termination_penalty=3.0)
    metrics = trainer.outer_iteration(1)
    d = {k: v[: trainer.buffer.size].numpy() for k, v in trainer.buffer.data.items()}
    trainer.close()
    violating = d["c_gt"] > 0
    assert violating.sum() > 3  # Swimmer's early policies exceed its speed limit often
    assert (d["done"][violating] == 1).all() and (d["penalty"][violating] == 3.0).all()
    assert (d["penalty"][~violating] == 0).all()
    # every violating step ends its episode: the next stored step starts a new one
    after = np.flatnonzero(violating[:-1]) + 1
    assert (d["step"][after] == 0).all() and (d["episode"][after] != d["episode"][after - 1]).all()
    assert metrics["lagrange/violation_terminations"] == violating.sum()


def test_the_threshold_margin_trains_the_bound_on_a_tighter_threshold_and_evaluates_at_it():
    """threshold_margin=m: the bound's training cost (c_hat, what lambda, the cost critic and
    early termination read) is the hinge at (1 - m) x threshold, while c_gt and the evaluation
    keep the threshold; the hinge at (1 - m) t is sum max(0, |x| - (1 - m) t) >= the hinge at
    t, and exceeds it by at least m t on every step that violates at t."""

    margin = 0.3
    trainer = _trainer("sac-lag", threshold_margin=margin, terminate_on_violation=True)
    trainer.outer_iteration(1)
    n = trainer.buffer.size
    d = {k: v[:n].numpy() for k, v in trainer.buffer.data.items()}
    cfg = trainer.cfg
    tight, nominal = cfg.cost.spec(cfg.env, 1 - margin), cfg.cost.spec(cfg.env)
    assert tight.threshold == pytest.approx((1 - margin) * nominal.threshold)
    trainer.close()
    assert (d["c_hat"] >= d["c_gt"] - 1e-6).all()
    assert (d["c_hat"] > d["c_gt"]).any()  # some steps cost only at the tighter threshold
    violating = d["c_gt"] > 0
    assert (d["c_hat"][violating] >= d["c_gt"][violating] + margin * nominal.threshold - 1e-5).all()
    # early termination reads the training cost: episodes end where only the tight one is > 0
    only_tight = (d["c_hat"] > 0) & ~violating
    assert only_tight.any() and (d["done"][only_tight] == 1).all()
    plain = _trainer("sac-lag")
    plain.outer_iteration(1)
    m = plain.buffer.size
    same = {k: v[:m].numpy() for k, v in plain.buffer.data.items()}
    plain.close()
    np.testing.assert_array_equal(same["c_hat"], same["c_gt"])  # no margin: one cost


def test_sac_optimises_the_reward_less_the_termination_penalty_through_relabels():
    from cbrlhf_core.data.replay import ReplayBuffer

    buf = ReplayBuffer(8, obs_dim=1, act_dim=1, nq=1, nv=1)
    for t in range(8):
        buf.add(obs=[t], act=[0.0], r_hat=float(t), penalty=2.0 if t % 4 == 3 else 0.0)
    buf.relabel(lambda obs, act: 10 * obs[:, 0], "r_hat")  # a new reward model
    batch = buf.sample(256)
    t = batch.obs[:, 0]
    assert (batch.rew == 10 * t - 2.0 * (t % 4 == 3)).all()


def test_early_termination_reads_the_learned_cost_only_once_fitted_and_never_without_one():
    safe = _trainer("safe-rlhf", terminate_on_violation=True, termination_penalty=1.0,
                    learned_termination=True)
    first = safe.outer_iteration(1)  # no label yet: the cost model is unfitted
    assert first["lagrange/violation_terminations"] == 0
    second = safe.outer_iteration(2)  # fitted to Swimmer's mostly violating clips
    ended = (safe.buffer.data["penalty"][: safe.buffer.size] > 0).numpy()
    safe.close()
    steps = safe.cfg.steps_per_iter
    assert not ended[:steps].any() and second["lagrange/violation_terminations"] > 0
    assert ended[steps:].sum() == second["lagrange/violation_terminations"]
    unconstrained = _trainer("pebble", terminate_on_violation=True, learned_termination=True)
    assert unconstrained.outer_iteration(1).get("lagrange/violation_terminations", 0) == 0
    unconstrained.close()
    # by default the learned cost ends no episode: only the simulator's does (the bound's)
    learned = _trainer("safe-rlhf", terminate_on_violation=True, termination_penalty=1.0)
    learned.outer_iteration(1)
    assert learned.outer_iteration(2)["lagrange/violation_terminations"] == 0
    assert not (learned.buffer.data["penalty"][: learned.buffer.size] > 0).any()
    learned.close()


def test_dual_ascent_gives_the_numbers_of_the_step_it_replaced():
    """`lagrange.kind=dual-ascent` is Algorithm 1's step as it was written before the
    strategies: lambda + omega * J_c_hat, projected; the runs agree bit for bit."""

    class Written:  # the dual step before lower/dual.py
        def __init__(self, cfg):
            self.cfg = cfg

        def step(self, lam, j_c):
            return lam + self.cfg.lr * j_c

        def state_dict(self):
            return {}

    histories = []
    for replace in (False, True):
        trainer = _trainer("cb-rlhf", **KIND_SETTINGS["dual-ascent"], kind="dual-ascent")
        if replace:
            trainer.sac.dual = Written(trainer.cfg.lagrange)
        histories.append([{k: v for k, v in m.items() if not k.startswith("time/")}
                          for m in trainer.run()])
        trainer.close()
    assert histories[0] == histories[1]
    assert histories[0][-1]["lagrange/lambda"] > 0  # the dual step did act
