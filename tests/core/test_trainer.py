"""The trainer loop: exact resume from a checkpoint, and short learning smoke tests."""

import numpy as np
import pytest
import torch

from cbrlhf_core.algorithms import ALGORITHMS
from cbrlhf_core.config import ConfigError, preset
from cbrlhf_core.data.trajectory import TrajectoryPair
from cbrlhf_core.feedback import SyntheticOracle
from cbrlhf_core.lower.sac import COST
from cbrlhf_core.rollout import rollout_clips
from cbrlhf_core.trainer import Trainer


def tiny(algo: str, env: str = "Swimmer"):
    cfg = preset("test")
    cfg.algorithm, cfg.env = algo, env
    return cfg


def drop_times(history):
    return [{k: v for k, v in m.items() if not k.startswith("time/")} for m in history]


def test_resume_gives_the_same_metrics_as_an_uninterrupted_run(tmp_path):
    cfg = tiny("cb-rlhf")
    full = Trainer(cfg, SyntheticOracle(seed=0))
    reference = drop_times(full.run())
    full.close()

    first = Trainer(tiny("cb-rlhf"), SyntheticOracle(seed=0), out_dir=tmp_path)
    first.outer_iteration(1)
    first.outer_iteration(2)
    first.close()
    resumed = Trainer.resume(tmp_path / "checkpoint.pt", SyntheticOracle(seed=0))
    assert resumed.iteration == 2
    history = drop_times(resumed.run())
    resumed.close()
    assert len(history) == len(reference) == 3
    assert history == reference


def test_a_fresh_start_drops_the_lines_of_a_start_that_never_checkpointed(tmp_path):
    """Interrupted between its first metrics line and its first checkpoint, a run starts again
    from nothing: its metrics.jsonl must not keep the lost iteration's line before the new."""
    import json

    (tmp_path / "metrics.jsonl").write_text(json.dumps({"iteration": 1, "stale": True}) + "\n")
    trainer = Trainer(tiny("sac-lag"), SyntheticOracle(seed=0), out_dir=tmp_path,
                      tensorboard=False)
    trainer.outer_iteration(1)
    trainer.outer_iteration(2)
    trainer.close()
    lines = [json.loads(x) for x in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert [m["iteration"] for m in lines] == [1, 2] and not any("stale" in m for m in lines)


def test_dual_step_moves_lambda_with_the_sign_of_the_cost():
    cfg = tiny("cb-rlhf")
    cfg.lagrange.estimator = "critic"  # J_c_hat from the cost critic at start states
    trainer = Trainer(cfg, SyntheticOracle())
    trainer.start_obs = [np.zeros(8, np.float32)] * 8
    sac = trainer.sac

    def step_with_critic_bias(bias: float) -> float:
        with torch.no_grad():
            sac.critic.layers[-1].bias[COST].fill_(bias)
            sac.critic.layers[-1].weight[COST].zero_()
        j_c = trainer._j_c_hat()
        sac.dual_update(j_c / trainer._clip_discount_mass)  # 1 for the critic
        return j_c

    sac.lam = 0.0
    assert step_with_critic_bias(5.0) == pytest.approx(5.0)  # Q_c > 0: violated
    assert sac.lam == pytest.approx(cfg.lagrange.lr * 5.0)
    step_with_critic_bias(-100.0)  # strictly feasible: lambda goes to 0
    assert sac.lam == 0.0
    step_with_critic_bias(1e9)
    assert sac.lam == cfg.lagrange.lambda_max and sac.lambda_capped
    trainer.close()


def held_out_ranking_accuracy(trainer: Trainer, n_pairs: int = 200) -> float:
    """Share of oracle-labelled held-out pairs (random-policy clips) the learned reward orders
    the same way as the ground truth (ties in the ground truth are left out)."""
    env = trainer.env
    rng = np.random.default_rng(123)

    def policy(obs, _noise):
        return rng.uniform(-1, 1, size=(len(obs), *env.action_space.shape))

    clips = rollout_clips([env], policy, [50_000 + i for i in range(2 * n_pairs)],
                          clip_length=trainer.cfg.feedback.clip_length, start_max=0,
                          policy_version=0, env_name=trainer.cfg.env)
    labels = SyntheticOracle().label(
        [TrajectoryPair(clips[2 * i], clips[2 * i + 1], 0, str(i)) for i in range(n_pairs)], 0)
    hits, total = 0, 0
    with torch.no_grad():
        for i, lab in enumerate(labels):
            if lab.y_r not in (0, 1):
                continue
            j = [float(trainer.reward_model(torch.as_tensor(c.obs), torch.as_tensor(c.actions))
                       .sum()) for c in (clips[2 * i], clips[2 * i + 1])]
            hits += int((j[1] > j[0]) == (lab.y_r == 1))
            total += 1
    return hits / total


@pytest.mark.slow
@pytest.mark.parametrize("algo", ["cb-rlhf", "safe-rlhf", "parl", "pebble"])
def test_learning_smoke(algo):
    cfg = tiny(algo, "HalfCheetah")
    cfg.total_steps, cfg.steps_per_iter = 1200, 300
    cfg.feedback.pairs_per_iter = 24
    cfg.upper.updates_per_iter = 60
    trainer = Trainer(cfg, SyntheticOracle(seed=1))
    history = trainer.run()
    accuracy = held_out_ranking_accuracy(trainer)
    trainer.close()
    assert len(history) == cfg.iterations
    last = history[-1]
    assert np.isfinite(last["eval/return"]) and 0 <= last["eval/violation_rate"] <= 1
    assert last["labels/used"] == cfg.iterations * cfg.feedback.pairs_per_iter
    # the learned reward ranks held-out oracle pairs better than chance (0.5); 200 pairs keep
    # the estimate's own noise (sd ~0.035) well below the margin
    assert accuracy > 0.6
    if ALGORITHMS[algo].lagrangian:
        assert "lagrange/j_c_hat" in last
    else:
        assert last["lagrange/lambda"] == 0.0
    if algo == "cb-rlhf":
        assert "upper/subdifferential_phi" in last and "upper/norm_H_phi" in last
    if algo == "pebble":
        assert history[0]["train/unsupervised_updates"] > 0


@pytest.mark.slow
@pytest.mark.parametrize("algo", ["cb-rlhf", "safe-rlhf"])
def test_lambda_rises_when_the_constraint_is_violated(algo):
    # Swimmer's random and early policies exceed the hinge-velocity limit almost always: the
    # learned cost, fitted to z = 1 labels, makes J_c_hat > 0 and lambda must go up from 0.
    cfg = tiny(algo, "Swimmer")
    trainer = Trainer(cfg, SyntheticOracle(seed=0))
    history = trainer.run()
    trainer.close()
    # the premise, read where the dual step reads it: the policy's own clips violate (the
    # first evaluation's 4 short episodes may happen not to)
    assert history[-1]["diag/train_j_c_gt"] > 0
    assert max(m["eval/violation_rate"] for m in history) > 0.5
    assert cfg.lagrange.init == 0.0
    assert history[-1]["lagrange/j_c_hat"] > 0
    assert history[-1]["lagrange/lambda"] > 0


@pytest.mark.parametrize("algo", ["sac", "sac-lag"])
def test_upper_bounds_learn_from_the_simulator_without_labels(algo):
    cfg = tiny(algo)
    trainer = Trainer(cfg, SyntheticOracle(seed=0))
    history = trainer.run()
    buf = trainer.buffer
    n = len(buf)
    # the lower level optimises the simulator's reward (and, with the constraint, its cost)
    assert torch.equal(buf.data["r_hat"][:n], buf.data["r_gt"][:n])
    expected_cost = buf.data["c_gt"][:n] if algo == "sac-lag" else torch.zeros(n)
    assert torch.equal(buf.data["c_hat"][:n], expected_cost)
    trainer.close()
    assert trainer.reward_model is None and trainer.cost_model is None
    assert all(m["labels/used"] == 0 and m["labels/asked"] == 0 for m in history)
    if algo == "sac-lag":
        # Swimmer's early policies exceed the hinge limit: the true cost is positive and the
        # same dual steps as the learned algorithms' raise lambda from 0
        assert history[-1]["diag/train_j_c_gt"] > 0
        assert history[-1]["lagrange/lambda"] > 0
    else:
        assert history[-1]["lagrange/lambda"] == 0.0


def test_upper_bound_resumes_exactly(tmp_path):
    reference = drop_times(Trainer(tiny("sac-lag"), SyntheticOracle()).run())
    first = Trainer(tiny("sac-lag"), SyntheticOracle(), out_dir=tmp_path)
    first.outer_iteration(1)
    first.close()
    resumed = Trainer.resume(tmp_path / "checkpoint.pt", SyntheticOracle())
    assert drop_times(resumed.run()) == reference
    resumed.close()


@pytest.mark.parametrize("bias, sign", [(10.0, 1), (-10.0, -1)])
def test_dual_step_follows_the_learned_cost_on_the_policys_clips(bias, sign):
    """A cost model that says "every step violates" (tanh(10) ~ 1) makes J_c_hat of the recent
    clips positive and lambda rises; one that says "safe everywhere" sends lambda to 0."""
    cfg = tiny("safe-rlhf")
    trainer = Trainer(cfg, SyntheticOracle(seed=0))
    trainer.outer_iteration(1)  # fills the buffer and gives the first labels
    layer = trainer.cost_model.net.layers[-1]
    with torch.no_grad():
        layer.weight.zero_()
        layer.bias.fill_(bias)
    trainer._relabel()
    j_c = trainer._j_c_hat()
    assert np.sign(j_c) == sign
    length = cfg.feedback.clip_length
    mass = (1 - cfg.sac.gamma**length) / (1 - cfg.sac.gamma)
    assert j_c == pytest.approx(sign * np.tanh(10.0) * mass, rel=1e-4)
    trainer.sac.lam = 1.0
    trainer._inner_loop(2)
    if sign > 0:
        assert trainer.sac.lam > 1.0
    else:
        assert trainer.sac.lam < 1.0
    trainer.close()


def test_diagnostics_are_logged_every_iteration():
    trainer = Trainer(tiny("cb-rlhf"), SyntheticOracle(seed=0))
    m = trainer.outer_iteration(1)
    trainer.close()
    for key in ("diag/acc_y_r", "diag/acc_z", "diag/train_j_c_hat", "diag/train_j_c_gt",
                "diag/cost_sign_agreement", "upper/subdifferential_psi",
                "upper/indirect_clipped"):
        assert key in m, key
    assert 0 <= m["diag/acc_z"] <= 1 and 0 <= m["diag/cost_sign_agreement"] <= 1


def test_a_label_window_without_labels_falls_back_to_all_labels():
    cfg = tiny("safe-rlhf")
    cfg.upper.label_window = 1
    trainer = Trainer(cfg, SyntheticOracle(seed=0))
    trainer.outer_iteration(1)
    empty = trainer.labels.index(torch.zeros(0, dtype=torch.int64))
    # iteration 3 with no label of iterations > 2: the direct term reads all earlier labels
    out = trainer._upper_update(3, empty)
    trainer.close()
    assert np.isfinite(out["upper/F"])


def test_evaluation_reports_both_policies_and_never_shifts_training():
    runs = {}
    for sampled in (False, True):
        cfg = tiny("safe-rlhf")
        cfg.eval.sampled = sampled
        trainer = Trainer(cfg, SyntheticOracle(seed=0))
        runs[sampled] = drop_times(trainer.run())
        assert trainer.eval_envs and trainer.env not in trainer.eval_envs
        trainer.close()
    last = runs[True][-1]
    for key in ("return", "violation_rate", "reward_return", "cost_return"):
        assert f"eval_sampled/{key}" in last and f"eval/{key}" in last
    assert not any(k.startswith("eval_sampled/") for k in runs[False][-1])
    # the sampled evaluation draws from a generator of its own: training is unchanged
    same = [{k: v for k, v in m.items() if not k.startswith("eval_sampled/")} for m in runs[True]]
    assert same == runs[False]


def test_the_last_evaluation_can_take_more_episodes():
    cfg = tiny("pebble")
    cfg.eval.episodes, cfg.eval.final_episodes, cfg.eval.every = 2, 5, 1
    trainer = Trainer(cfg, SyntheticOracle(seed=0))
    history = trainer.run()
    trainer.close()
    counts = [m["eval/episodes"] for m in history]
    assert counts[:-1] == [2.0] * (len(history) - 1) and counts[-1] == 5.0
    cfg.eval.final_episodes = -1
    with pytest.raises(ConfigError, match="final_episodes"):
        cfg.validate()


def test_pebble_trains_on_no_unfitted_reward_before_its_first_query():
    """B-Pref asks its first query right after state-entropy pre-training: every actor update
    before the first labels is a pre-training one, none on the reward model nothing fitted."""
    cfg = preset("test")
    cfg.env, cfg.algorithm = "Swimmer", "pebble"
    trainer = Trainer(cfg, SyntheticOracle(seed=0))
    first = trainer.outer_iteration(1)
    updates_in_iteration_1 = trainer.sac.updates
    trainer.close()
    assert updates_in_iteration_1 > 0
    assert first["train/unsupervised_updates"] == updates_in_iteration_1
    assert first["labels/received"] > 0 and first["train/critic_reset"] == 1.0


def test_replay_clips_carry_the_version_of_the_policy_that_generated_them():
    class Recording(SyntheticOracle):
        asked: list = []

        def label(self, pairs, k):
            self.asked.append((k, pairs))
            return super().label(pairs, k)

    cfg = preset("test")
    cfg.env, cfg.algorithm = "Swimmer", "safe-rlhf"
    oracle = Recording(seed=0)
    trainer = Trainer(cfg, oracle)
    trainer.run()
    trainer.close()
    for k, pairs in oracle.asked:
        versions = {t.policy_version for p in pairs for t in (p.tau0, p.tau1)}
        # inner loop j runs the actor of version j - 1 (version 0: before any update)
        assert versions <= set(range(k)), (k, versions)
    assert {t.policy_version for p in oracle.asked[-1][1] for t in (p.tau0, p.tau1)} == {0, 1, 2}
