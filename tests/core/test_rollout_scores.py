"""The rollout score estimator (cbrlhf_core/upper/rollout_scores.py): the branches' difference
from a restored state, the unbiased choice of steps per clip, and a trainer that uses it."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from cbrlhf_core.config import ConfigError, preset
from cbrlhf_core.feedback import SyntheticOracle
from cbrlhf_core.losses import PairBatch
from cbrlhf_core.models.networks import StateActionModel
from cbrlhf_core.trainer import Trainer
from cbrlhf_core.upper.rollout_scores import clip_score_sums, rollout_score_differences, select_points
from cbrlhf_core.upper.successor import last_layer_gradient


def test_rollouts_from_a_stored_state_difference_the_two_branches():
    """With gamma 0 only the first step counts: d_r = g(s, a) - g(s, a'_r), a'_r ~ pi(s); the
    stored state is restored for every rollout, so the taken branch is the same for all."""
    from cbrlhf_core.lower.sac import Actor
    from cbrlhf_core.rollout import make_experiment_env

    cfg = preset("test")
    cfg.env = "Swimmer"
    envs = [make_experiment_env(cfg) for _ in range(4)]
    for env in envs:
        env.reset(seed=0)
    obs, _ = envs[0].reset(seed=3)
    for _ in range(5):
        obs, *_ = envs[0].step(envs[0].action_space.sample())
    qpos, qvel = envs[0].get_state()
    torch.manual_seed(0)
    low, high = envs[0].action_space.low, envs[0].action_space.high
    actor = Actor(len(obs), 2, (16,), low, high)
    model = StateActionModel(len(obs), 2, (8,))
    o = torch.as_tensor(obs, dtype=torch.float32).unsqueeze(0)
    a = torch.tensor([[0.3, -0.2]])
    d = rollout_score_differences(envs, actor, [model], qpos, qvel, a, gamma=0.0, horizon=3,
                                  seed=5)[0]
    gen = torch.Generator().manual_seed(5)
    others, _ = actor.sample(o.expand(4, -1), generator=gen)
    expect = last_layer_gradient(model, o, a) - last_layer_gradient(model, o.expand(4, -1), others)
    assert torch.allclose(d, expect, atol=1e-5)
    # with gamma > 0 the later steps count too, and the common noise keeps the branches paired
    d2 = rollout_score_differences(envs, actor, [model], qpos, qvel, a, gamma=0.9, horizon=3,
                                   seed=5)[0]
    assert not torch.allclose(d2, d)
    again = rollout_score_differences(envs, actor, [model], qpos, qvel, a, gamma=0.9, horizon=3,
                                      seed=5)[0]
    assert torch.allclose(d2, again)  # restored state and seeded noise: reproducible


def _batch_with_states(n: int, t: int, nq: int, valid: list[int]) -> PairBatch:
    """Pairs whose stored state encodes (clip, step): qpos = [clip, step], qvel = [0]."""
    state = torch.zeros(2 * n, t, nq + 1, dtype=torch.float64)
    step = torch.zeros(2 * n, t)
    for i in range(2 * n):
        state[i, :, 0] = i
        state[i, :, 1] = torch.arange(t)
        step[i, :valid[i]] = 1
    z = torch.zeros(n)
    return PairBatch(torch.zeros(n, t, 1), torch.zeros(n, t, 1), torch.zeros(n, t, 1),
                     torch.zeros(n, t, 1), z, z + 1, z, z, z, z, z, z, step[:n], step[n:],
                     state0=state[:n], state1=state[n:])


def test_sampled_steps_give_the_clips_full_score_sum_on_average():
    n, t, nq = 2, 6, 2
    valid = [6, 3, 1, 5]
    batch = _batch_with_states(n, t, nq, valid)
    value = np.random.default_rng(0).normal(size=(2 * n, t, 3))  # a stand-in for M - E M

    def sums(per_clip: int, seed: int) -> np.ndarray:
        chosen = select_points(batch, nq, per_clip, seed)
        clip, step = chosen.points.qpos[:, 0].astype(int), chosen.points.qpos[:, 1].astype(int)
        assert np.array_equal(clip, chosen.clip)
        assert all(step[clip == i].max() < valid[i] for i in range(2 * n))  # real steps only
        return clip_score_sums(chosen, value[clip, step])

    full = np.stack([value[i, :valid[i]].sum(0) for i in range(2 * n)])
    np.testing.assert_allclose(sums(t, seed=1), full)  # every step, weight 1
    average = np.mean([sums(2, seed) for seed in range(4000)], axis=0)
    assert np.abs(average - full).max() < 0.1 * np.abs(full).max()
    assert not np.allclose(sums(2, seed=1), full)  # a single draw is not the sum
    assert np.array_equal(select_points(batch, nq, 2, 7).points.seed,
                          select_points(batch, nq, 2, 7).points.seed)


def test_pairs_without_simulator_states_are_refused_by_name():
    batch = _batch_with_states(1, 3, 2, [3, 3])
    batch.state0 = batch.state0[..., :0]
    with pytest.raises(ValueError, match="MuJoCo states"):
        select_points(batch, 2, 2, 0)


def _rollout_config(algo: str):
    cfg = preset("test")
    cfg.env, cfg.algorithm = "Swimmer", algo
    cfg.total_steps = 3 * cfg.steps_per_iter
    cfg.feedback.pairs_per_iter = 6
    cfg.upper.score_estimator = "rollout"
    cfg.upper.rollout_points, cfg.upper.rollout_count, cfg.upper.rollout_horizon = 2, 2, 5
    return cfg


def test_cb_rlhf_and_parl_train_and_resume_with_the_rollout_estimator(tmp_path):
    for algo in ("cb-rlhf", "parl"):
        cfg = _rollout_config(algo)
        full = Trainer(cfg, SyntheticOracle(seed=0), out_dir=tmp_path / algo).run()
        assert full[-1]["upper/score_norm_reward"] > 0
        assert ("upper/score_norm_cost" in full[-1]) == (algo == "cb-rlhf")
        part = Trainer(_rollout_config(algo), SyntheticOracle(seed=0),
                       out_dir=tmp_path / f"{algo}-part")
        part.outer_iteration(1)
        part.outer_iteration(2)
        resumed = Trainer.resume(tmp_path / f"{algo}-part" / "checkpoint.pt",
                                 SyntheticOracle(seed=0))
        last = resumed.outer_iteration(3)
        keys = [k for k in full[-1] if not k.startswith("time/")]
        assert {k: last[k] for k in keys} == {k: full[-1][k] for k in keys}


def test_a_rollout_backend_that_cannot_simulate_is_refused():
    def clips_only(actor_state, policy_version, seeds):
        return []

    with pytest.raises(ConfigError, match="stored states"):
        Trainer(_rollout_config("cb-rlhf"), SyntheticOracle(seed=0), rollout=clips_only)
