"""Replay-buffer clips for PEBBLE and Safe RLHF: inside one episode, short episodes included."""

import numpy as np

from cbrlhf_core.data.replay import ReplayBuffer


def test_segments_stay_inside_episodes_and_short_episodes_give_short_clips():
    buf = ReplayBuffer(200, obs_dim=3, act_dim=2, nq=2, nv=2)
    episodes = [(0, 8), (1, 120), (2, 5), (3, 30)]  # (episode id, steps): falls and a long one
    for ep, steps in episodes:
        for t in range(steps):
            buf.add(obs=[ep, t, 0.0], act=[0.0, 0.0], episode=ep, step=t, qpos=[ep, t],
                    qvel=[0.0, 0.0], policy_version=10 + ep)
    clips = buf.segments(300, 50, np.random.default_rng(0), "Hopper")
    assert len(clips) == 300
    lengths = dict(episodes)
    for c in clips:
        ep = int(c.obs[0, 0])
        assert (c.obs[:, 0] == ep).all()  # one episode
        assert (np.diff(c.obs[:, 1]) == 1).all()  # consecutive steps
        assert len(c) == min(50, lengths[ep])  # full length where the episode allows
        assert len(c.qpos) == len(c) + 1
        assert c.policy_version == 10 + ep  # the policy that generated it
    assert {int(c.obs[0, 0]) for c in clips} == {0, 1, 2, 3}


def test_a_full_ring_loaded_into_a_larger_buffer_keeps_its_order():
    """A finished run extended on resume: its full ring goes into a larger buffer oldest
    first, and the next transition lands after the newest, not over the oldest."""
    small = ReplayBuffer(4, obs_dim=1, act_dim=1, nq=1, nv=1)
    for t in range(6):  # wraps: holds steps 2..5, the next write would go to slot 2
        small.add(obs=[t], act=[0.0], episode=0, step=t)
    large = ReplayBuffer(8, obs_dim=1, act_dim=1, nq=1, nv=1)
    large.load_state_dict(small.state_dict())
    large.add(obs=[6], act=[0.0], episode=0, step=6)
    assert large.data["obs"][:5, 0].tolist() == [2, 3, 4, 5, 6]
    same = ReplayBuffer(4, obs_dim=1, act_dim=1, nq=1, nv=1)
    same.load_state_dict(small.state_dict())  # the same capacity: the ring as it was
    assert same.pos == small.pos and same.data["obs"][:, 0].tolist() == [4, 5, 2, 3]
