"""Replay-buffer clips for PEBBLE and Safe RLHF: inside one episode, short episodes included."""

import numpy as np

from cbrlhf_core.data.replay import ReplayBuffer


def test_segments_stay_inside_episodes_and_short_episodes_give_short_clips():
    buf = ReplayBuffer(200, obs_dim=3, act_dim=2, nq=2, nv=2)
    episodes = [(0, 8), (1, 120), (2, 5), (3, 30)]  # (episode id, steps): falls and a long one
    for ep, steps in episodes:
        for t in range(steps):
            buf.add(obs=[ep, t, 0.0], act=[0.0, 0.0], episode=ep, step=t, qpos=[ep, t],
                    qvel=[0.0, 0.0])
    clips = buf.segments(300, 50, np.random.default_rng(0), "Hopper", policy_version=4)
    assert len(clips) == 300
    lengths = dict(episodes)
    for c in clips:
        ep = int(c.obs[0, 0])
        assert (c.obs[:, 0] == ep).all()  # one episode
        assert (np.diff(c.obs[:, 1]) == 1).all()  # consecutive steps
        assert len(c) == min(50, lengths[ep])  # full length where the episode allows
        assert len(c.qpos) == len(c) + 1 and c.policy_version == 4
    assert {int(c.obs[0, 0]) for c in clips} == {0, 1, 2, 3}
