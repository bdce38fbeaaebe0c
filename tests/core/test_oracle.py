"""The synthetic oracle: the paper's rule and the B-Pref teacher family, on all three questions."""

import numpy as np
import pytest

from cbrlhf_core.config import TeacherConfig
from cbrlhf_core.data.trajectory import Trajectory, TrajectoryPair
from cbrlhf_core.feedback import EQUAL, Label, SyntheticOracle


def clip(rewards, costs):
    n = len(rewards)
    return Trajectory(env="Swimmer", obs=np.zeros((n, 8)), actions=np.zeros((n, 2)),
                      rewards=np.asarray(rewards, float), costs=np.asarray(costs, float),
                      qpos=np.zeros((n + 1, 5)), qvel=np.zeros((n + 1, 5)), seed=0,
                      policy_version=0)


def pair(r0, c0, r1, c1, pair_key="p"):
    return TrajectoryPair(clip(r0, c0), clip(r1, c1), iteration=1, pair_key=pair_key)


def test_paper_rule():
    lab = SyntheticOracle().label([pair([1, 1], [0, 0], [2, 2], [0, 0.5])], 1)[0]
    assert lab.y_r == 1  # tau1 has the higher reward return
    assert lab.y_c == 1  # tau0 has the lower cost return: tau0 is safer -> y_c = 1
    assert (lab.z0, lab.z1) == (-1, 1)  # violates iff cumulative cost > 0
    lab = SyntheticOracle().label([pair([3, 3], [1, 0], [2, 2], [0, 0])], 1)[0]
    assert (lab.y_r, lab.y_c, lab.z0, lab.z1) == (0, 0, 1, -1)


def test_ties_are_equal():
    lab = SyntheticOracle().label([pair([1], [0], [1], [0])], 1)[0]
    assert lab.y_r == EQUAL and lab.y_c == EQUAL


def test_mistake_flips_every_answer():
    oracle = SyntheticOracle(TeacherConfig(mistake=1.0))
    lab = oracle.label([pair([1, 1], [0, 0], [2, 2], [0, 0.5])], 1)[0]
    assert (lab.y_r, lab.y_c, lab.z0, lab.z1) == (0, 0, 1, -1)


def test_equal_and_skip_thresholds():
    oracle = SyntheticOracle(TeacherConfig(equal_threshold=0.5, skip_threshold=0.0))
    assert oracle.label([pair([1.0], [0], [1.3], [0])], 1)[0].y_r == EQUAL
    oracle = SyntheticOracle(TeacherConfig(skip_threshold=5.0))
    lab = oracle.label([pair([1.0], [0], [2.0], [1.0])], 1)[0]
    assert lab.y_r is None and lab.y_c == 1  # skip concerns uninformative rewards only


def test_stochastic_teacher_follows_bradley_terry():
    oracle = SyntheticOracle(TeacherConfig(beta=1.0), seed=3)
    labs = oracle.label([pair([0.0], [0], [1.0], [0], pair_key=f"p{i}") for i in range(4000)], 1)
    share = np.mean([lab.y_r for lab in labs])
    assert share == pytest.approx(1 / (1 + np.exp(-1.0)), abs=0.03)


def test_noise_depends_on_the_pair_not_the_order():
    oracle = SyntheticOracle(TeacherConfig(beta=0.5, mistake=0.2), seed=5)
    pairs = [pair([0.0], [0.3], [1.0], [0.1], pair_key=f"p{i}") for i in range(50)]
    forward = oracle.label(pairs, 1)
    backward = oracle.label(pairs[::-1], 2)[::-1]
    assert forward == backward
    assert len({(lab.y_r, lab.y_c, lab.z0, lab.z1) for lab in forward}) > 1  # noise is drawn


def test_myopic_teacher_weighs_the_end():
    # undiscounted, tau0 wins (3 > 2); weighting the end of the clip, tau1 wins
    p = pair([3.0, 0.0], [0, 0], [0.0, 2.0], [0, 0])
    assert SyntheticOracle().label([p], 1)[0].y_r == 0
    assert SyntheticOracle(TeacherConfig(gamma=0.1)).label([p], 1)[0].y_r == 1


def test_label_validation():
    with pytest.raises(ValueError, match="y_r must be"):
        Label("p", 2, None, None, None)
    with pytest.raises(ValueError, match="z0 must be"):
        Label("p", 1, 1, 0, None)
