"""The synthetic oracle: the paper's rule and the B-Pref teacher family, on all three questions."""

import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from cbrlhf_core.config import TeacherConfig
from cbrlhf_core.data.trajectory import Trajectory, TrajectoryPair
from cbrlhf_core.feedback import EQUAL, Label, SyntheticOracle
from cbrlhf_core.feedback.oracle import TEACHERS, BatchReturns, teacher_from_names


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
    t = teacher_from_names(["skip", "equal", "mistake", "myopic", "stochastic"])
    assert (t.skip_threshold, t.equal_threshold, t.mistake, t.gamma, t.beta) == (
        0.1, 0.1, 0.1, 0.9, 1.0)
    assert t.convention == "b-pref"


# ---- every teacher on extreme returns (properties) ----
# Returns from subnormal to 1e300 per step: a clip's sum stays finite, but gaps reach far past
# exp's overflow at ~710 (cost gaps of 800 occur in real runs).
step_values = st.one_of(
    st.floats(-1e300, 1e300, allow_nan=False, allow_infinity=False, allow_subnormal=False),
    st.sampled_from([0.0, 5e-324, -5e-324, 1e-300, -800.0, 800.0, 1e300, -1e300]))
teacher_names = st.lists(st.sampled_from(sorted(TEACHERS)), unique=True, max_size=4)
conventions = st.sampled_from(["b-pref", "absolute"])
betas = st.sampled_from([None, 1e-3, 1.0, 1e3])


@st.composite
def extreme_pairs(draw, max_pairs=3):
    """Pairs of equal-length clips, some with tau1 copying tau0's rewards or costs (exact ties)."""
    out = []
    for i in range(draw(st.integers(1, max_pairs))):
        n = draw(st.integers(1, 5))
        r0, c0 = (draw(st.lists(step_values, min_size=n, max_size=n)) for _ in range(2))
        r1 = r0 if draw(st.booleans()) else draw(st.lists(step_values, min_size=n, max_size=n))
        c1 = c0 if draw(st.booleans()) else draw(st.lists(step_values, min_size=n, max_size=n))
        out.append(pair(r0, c0, r1, c1, pair_key=f"p{i}"))
    return out


def teacher(names, convention, beta=None):
    return teacher_from_names(names, beta=beta, convention=convention)


@settings(max_examples=300, deadline=None)
@given(names=teacher_names, convention=conventions, beta=betas, seed=st.integers(0, 2**32 - 1),
       pairs=extreme_pairs())
def test_every_teacher_gives_valid_reproducible_answers_on_extreme_returns(
        names, convention, beta, seed, pairs):
    cfg = teacher(names, convention, beta)
    labels = SyntheticOracle(cfg, seed=seed).label(pairs, 1)
    assert labels == SyntheticOracle(cfg, seed=seed).label(pairs, 1)  # the seed fixes the noise
    for lab, p in zip(labels, pairs):
        assert lab.y_r in (0, EQUAL, 1, None) and lab.y_c in (0, EQUAL, 1, None)
        assert lab.z0 in (1, -1, None) and lab.z1 in (1, -1, None)
        if lab.empty:  # only b-pref's skip teacher withdraws a whole query
            assert "skip" in names and convention == "b-pref"
        elif "mistake" not in names:
            assert (lab.z0, lab.z1) == tuple(1 if t.costs.sum() > 0 else -1 for t in (p.tau0, p.tau1))


@settings(max_examples=400, deadline=None)
@given(names=teacher_names, convention=conventions, beta=betas, seed=st.integers(0, 2**32 - 1),
       p=extreme_pairs(max_pairs=1), raise_r=st.floats(0, 1e300, allow_subnormal=False),
       raise_c=st.floats(0, 1e300, allow_subnormal=False),
       step=st.integers(0, 4), mean_reward=step_values, mean_cost=step_values)
def test_every_teacher_keeps_the_tie_rule_and_noiseless_ones_are_monotone(
        names, convention, beta, seed, p, raise_r, raise_c, step, mean_reward, mean_cost):
    """An exact cost tie is "equal" for every teacher; under the absolute convention so is an
    exact reward tie; under b-pref a noiseless teacher gives a reward tie to the first clip.
    Without noise, more reward for tau1 never makes it less preferred, and more cost for tau1
    never makes tau0 less safe (y_c up) nor tau1 less violating."""
    cfg = teacher(names, convention, beta)
    oracle = SyntheticOracle(cfg, seed=seed)
    batch = BatchReturns(mean_reward, mean_cost)  # fixed: the thresholds must not move
    before = p[0]
    lab0 = oracle.label_pair(before, oracle.rng_for(before.pair_key), batch)
    if not lab0.empty and np.array_equal(before.tau0.costs, before.tau1.costs):
        assert lab0.y_c == EQUAL, (lab0, before)
    if lab0.y_r is not None and np.array_equal(before.tau0.rewards, before.tau1.rewards):
        if convention == "absolute":
            assert lab0.y_r == EQUAL, (lab0, before)
        elif math.isinf(cfg.beta) and cfg.mistake == 0:
            assert lab0.y_r in (0, EQUAL), (lab0, before)

    noiseless = math.isinf(cfg.beta) and cfg.mistake == 0
    # under b-pref the equal margin reads the plain returns and the preference the myopic
    # ones, so together they need not be monotone in either (B-Pref's rule)
    if not noiseless or (convention == "b-pref" and {"myopic", "equal"} <= set(names)):
        return
    step = step % len(before.tau1.rewards)
    r1, c1 = before.tau1.rewards.copy(), before.tau1.costs.copy()
    r1[step] += raise_r
    c1[step] += raise_c
    after = TrajectoryPair(before.tau0, clip(r1, c1), iteration=1, pair_key=before.pair_key)
    lab1 = oracle.label_pair(after, oracle.rng_for(after.pair_key), batch)
    for q in ("y_r", "y_c", "z1"):
        a, b = getattr(lab0, q), getattr(lab1, q)
        if a is not None and b is not None:
            assert b >= a, (q, lab0, lab1)
    if not names:  # the paper's rule itself, on the plain returns
        R0, R1 = before.tau0.rewards.sum(), before.tau1.rewards.sum()
        C0, C1 = before.tau0.costs.sum(), before.tau1.costs.sum()
        tie = 0 if convention == "b-pref" else EQUAL
        assert lab0.y_r == (1 if R1 > R0 else 0 if R0 > R1 else tie)
        assert lab0.y_c == (1 if C1 > C0 else 0 if C0 > C1 else EQUAL)


@settings(max_examples=300, deadline=None)
@given(beta=st.sampled_from([1e-3, 1.0, 1e3]), base=st.floats(-1e300, 1e300, allow_subnormal=False),
       gap=st.floats(-1e300, 1e300, allow_subnormal=False), seed=st.integers(0, 2**32 - 1))
def test_stochastic_teacher_is_certain_far_beyond_its_noise(beta, base, gap, seed):
    """Past beta * gap = 40 the Bradley-Terry probability is 1 in floating point, on either
    side: the stochastic teacher answers as the rational one (and does not overflow)."""
    far = base + gap
    assume(beta * abs(far - base) >= 40)
    p = pair([base], [far], [far], [base])  # tau1 has the larger reward and the smaller cost
    lab = SyntheticOracle(TeacherConfig(beta=beta), seed=seed).label([p], 1)[0]
    assert (lab.y_r, lab.y_c) == ((1, 0) if far > base else (0, 1))


def test_stochastic_teacher_on_an_800_cost_gap():
    lab = SyntheticOracle(TeacherConfig(beta=1.0)).label([pair([0.0], [800.0], [0.0], [0.0])], 1)[0]
    assert lab.y_c == 0  # tau1 (cost 0) is safer beyond any doubt
