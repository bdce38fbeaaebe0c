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


def test_ties_are_equal_under_the_absolute_convention():
    lab = SyntheticOracle(TeacherConfig(convention="absolute")).label(
        [pair([1], [0], [1], [0])], 1)[0]
    assert lab.y_r == EQUAL and lab.y_c == EQUAL


def test_mistake_flips_every_answer():
    oracle = SyntheticOracle(TeacherConfig(mistake=1.0))
    lab = oracle.label([pair([1, 1], [0, 0], [2, 2], [0, 0.5])], 1)[0]
    assert (lab.y_r, lab.y_c, lab.z0, lab.z1) == (0, 0, 1, -1)


def test_absolute_equal_and_skip_thresholds():
    oracle = SyntheticOracle(TeacherConfig(equal_threshold=0.5, skip_threshold=0.0,
                                           convention="absolute"))
    assert oracle.label([pair([1.0], [0], [1.3], [0])], 1)[0].y_r == EQUAL
    oracle = SyntheticOracle(TeacherConfig(skip_threshold=5.0, convention="absolute"))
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


# ---- B-Pref's convention (rll-research/BPref reward_model.py get_label), worked by hand ----
# batch of two pairs, plain clip returns 4, 2 | 1, 1: the mean clip return is 2.0
def bpref_batch():
    return [pair([2.0, 2.0], [0, 0], [1.0, 1.0], [0, 0], "a"),
            pair([0.5, 0.5], [0, 0], [0.5, 0.5], [0, 0], "b")]


def test_bpref_skip_is_relative_and_withdraws_the_whole_query():
    # eps_skip 0.6 of the mean 2.0: skip when both returns are <= 1.2; pair b (1, 1) is skipped
    labs = SyntheticOracle(TeacherConfig(skip_threshold=0.6)).label(bpref_batch(), 1)
    assert labs[0].y_r == 0 and labs[0].z0 == -1  # a: 4 > 2, answered
    assert labs[1].empty  # b: no y_r, no y_c, no z: B-Pref drops the query
    # the same eps on a batch whose mean return is 4x larger skips pair a too
    scaled = [pair([8.0, 8.0], [0, 0], [4.0, 4.0], [0, 0], "a"),
              pair([2.0, 2.0], [0, 0], [2.0, 2.0], [0, 0], "b")]  # mean 4.0: skip <= 2.4
    labs = SyntheticOracle(TeacherConfig(skip_threshold=0.6)).label(scaled, 1)
    assert not labs[0].empty and labs[1].empty


def test_bpref_skip_boundary_and_negative_margin():
    # B-Pref keeps a query only when max return > threshold: equal to it is skipped
    batch = [pair([1.0], [0], [1.0], [0], "a"), pair([3.0], [0], [3.0], [0], "b")]  # mean 2
    labs = SyntheticOracle(TeacherConfig(skip_threshold=0.5)).label(batch, 1)  # skip <= 1.0
    assert labs[0].empty and not labs[1].empty
    # a negative mean return makes the threshold negative: B-Pref's `thres > 0` disables it
    neg = [pair([-1.0], [0], [-2.0], [0], "a"), pair([-3.0], [0], [-3.0], [0], "b")]
    assert not any(lab.empty for lab in SyntheticOracle(TeacherConfig(skip_threshold=0.5))
                   .label(neg, 1))


def test_bpref_rational_tie_goes_to_the_first_clip_but_cost_ties_are_equal():
    lab = SyntheticOracle().label([pair([1.0], [0.0], [1.0], [0.0])], 1)[0]
    assert lab.y_r == 0  # B-Pref: 1 * (r0 < r1) = 0 on a tie
    assert lab.y_c == EQUAL  # both safe: neither is costlier (docs/algorithm.md section 7)


def test_bpref_equal_margin_is_relative_and_reads_plain_returns():
    # mean clip return 2.0, eps_equal 0.3: equal when |R0 - R1| < 0.6 on the PLAIN returns
    labs = SyntheticOracle(TeacherConfig(equal_threshold=0.3)).label(bpref_batch(), 1)
    assert labs[0].y_r == 0  # |4 - 2| = 2 >= 0.6
    assert labs[1].y_r == EQUAL  # |1 - 1| = 0
    # myopic (gamma 0.1) reverses a's preference but the margin reads plain returns: for
    # [2.5, 0] vs [0, 2.2] the plain gap 0.3 < 0.6 is "equal" although the myopic gap is 1.95
    p = [pair([2.5, 0.0], [0, 0], [0.0, 2.2], [0, 0], "a"), pair([1.0, 1.0], [0, 0],
                                                                [1.0, 0.3], [0, 0], "b")]
    lab = SyntheticOracle(TeacherConfig(equal_threshold=0.3, gamma=0.1)).label(p, 1)[0]
    assert lab.y_r == EQUAL
    assert SyntheticOracle(TeacherConfig(gamma=0.1)).label(p, 1)[0].y_r == 1  # myopic winner


def test_bpref_equal_margin_for_costs_is_relative_to_the_mean_cost():
    # cost returns 1.0, 1.2 | 0, 3.0: mean 1.3; eps 0.3 -> equal when |C0 - C1| < 0.39
    batch = [pair([0.0], [1.0], [0.0], [1.2], "a"), pair([0.0], [0.0], [0.0], [3.0], "b")]
    labs = SyntheticOracle(TeacherConfig(equal_threshold=0.3)).label(batch, 1)
    assert labs[0].y_c == EQUAL and labs[1].y_c == 1  # b: tau0 (cost 0) is safer
    assert (labs[1].z0, labs[1].z1) == (-1, 1)


def test_bpref_mistake_flips_but_not_equal_answers():
    batch = bpref_batch()
    labs = SyntheticOracle(TeacherConfig(mistake=1.0, equal_threshold=0.3)).label(batch, 1)
    assert labs[0].y_r == 1  # flipped from 0
    assert labs[1].y_r == EQUAL  # B-Pref sets equal after the mistakes: never flipped


def test_bpref_thresholds_need_the_batch():
    oracle = SyntheticOracle(TeacherConfig(skip_threshold=0.1))
    with pytest.raises(ValueError, match="relative to the query batch"):
        oracle.label_pair(pair([1.0], [0], [2.0], [0]), np.random.default_rng(0))


def test_named_teachers_have_bprefs_values():
    from cbrlhf_core.feedback.oracle import teacher_from_names
    t = teacher_from_names(["skip", "equal", "mistake", "myopic", "stochastic"])
    assert (t.skip_threshold, t.equal_threshold, t.mistake, t.gamma, t.beta) == (
        0.1, 0.1, 0.1, 0.9, 1.0)
    assert t.convention == "b-pref"
