"""Clips of the current policy: MuJoCo states recorded, deterministic in (weights, seed)."""

import numpy as np
import torch

from cbrlhf_core.config import preset
from cbrlhf_core.lower.sac import Actor
from cbrlhf_core.rollout import LocalRollout, actor_policy, grow_lanes, rollout_clips_with_lead_ins


def test_clips_record_states_and_are_deterministic():
    cfg = preset("test")
    cfg.env = "Hopper"
    cfg.feedback.clip_length = 15

    def actor():
        torch.manual_seed(0)
        return Actor(11, 3, (16, 16), -np.ones(3), np.ones(3))

    weights = actor().state_dict()
    rollout = LocalRollout(cfg, actor)
    a, b = rollout(weights, 7, [11, 12])
    again = rollout(weights, 7, [11])[0]
    rollout.close()
    assert len(a) <= 15 and a.qpos.shape == (len(a) + 1, 6) and a.qvel.shape == (len(a) + 1, 6)
    assert a.policy_version == 7 and a.seed == 11 and a.env == "Hopper"
    np.testing.assert_array_equal(a.actions, again.actions)
    np.testing.assert_array_equal(a.qpos, again.qpos)
    assert a.rewards.shape == a.costs.shape == (len(a),)
    assert not np.array_equal(a.actions[:5], b.actions[:5])  # another seed, another clip
    # the cost of the paper for Hopper reads the actions: it matches the recorded ones
    expected = np.maximum(0.0, np.abs(a.actions) - 0.75).sum(-1)
    np.testing.assert_allclose(a.costs, expected, rtol=1e-6)


def test_clips_start_anywhere_in_the_episode_by_default():
    cfg = preset("test")  # Swimmer never terminates: every start is kept
    cfg.feedback.clip_start_max = -1
    cfg.feedback.clip_length = 10
    assert cfg.feedback.start_max(cfg.episode_steps) == cfg.episode_steps - 10
    rollout = LocalRollout(cfg)
    starts = [c.start_step for c in rollout(rollout.actor.state_dict(), 0, range(40))]
    rollout.close()
    assert 0 <= min(starts) and max(starts) <= cfg.episode_steps - 10
    # spread over the episode, not bunched at its start (uniform: mean ~45, P(max < 60) tiny)
    assert max(starts) > 60 and 20 < np.mean(starts) < 70


def test_a_clip_does_not_depend_on_the_clips_rolled_out_beside_it():
    """Clips run in lockstep, one policy call for all simulators: a clip must be the same
    alone, beside others, or on a pool of another size (Ray workers split the seeds)."""
    cfg = preset("test")
    cfg.env = "HalfCheetah"
    cfg.feedback.clip_length = 20
    many = LocalRollout(cfg)
    weights = many.actor.state_dict()
    seeds = list(range(100, 109))
    together = many(weights, 3, seeds)
    one = LocalRollout(cfg)
    one._lanes = [one.env]  # a single simulator: the clips one after another
    alone = [one(weights, 3, [s])[0] for s in reversed(seeds)][::-1]
    many.close()
    one.close()
    assert len({c.start_step for c in together}) > 1  # different lead-ins finish at other times
    for a, b in zip(together, alone):
        assert a.seed == b.seed and a.start_step == b.start_step
        np.testing.assert_array_equal(a.actions, b.actions)
        np.testing.assert_array_equal(a.qpos, b.qpos)


def test_a_clip_with_its_lead_in_recorded_ends_in_the_same_clip():
    """bench/lead_in_check.py sums scores over a clip's lead-in: the re-simulated trajectory
    must end in exactly the clip the trainer labels."""
    cfg = preset("test")
    cfg.env = "HalfCheetah"  # never terminates: no lead-in restarts
    cfg.feedback.clip_length = 12
    rollout = LocalRollout(cfg)
    weights = rollout.actor.state_dict()
    seeds = [5, 6, 7, 8]
    clips = rollout(weights, 2, seeds)
    whole = rollout_clips_with_lead_ins(
        grow_lanes([], len(seeds), cfg), actor_policy(rollout.actor), seeds, clip_length=12,
        start_max=cfg.feedback.start_max(cfg.episode_steps), policy_version=2,
        env_name=cfg.env, act_dim=rollout.env.action_space.shape[0])
    rollout.close()
    assert {skip for _, skip in whole} != {0}  # some lead-ins to record
    for clip, (tau, skip) in zip(clips, whole):
        assert skip == clip.start_step and len(tau) == skip + 12
        np.testing.assert_array_equal(tau.actions[skip:], clip.actions)
        np.testing.assert_array_equal(tau.obs[skip:], clip.obs)
        np.testing.assert_array_equal(tau.qpos[skip:], clip.qpos)
        np.testing.assert_array_equal(tau.costs[skip:], clip.costs)
