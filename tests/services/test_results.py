"""The statistics every report uses (services/results.py), on cases with known answers."""

import math

import numpy as np
import pytest

from cbrlhf.results import (
    aggregate_intervals,
    mean_std,
    normalised,
    probability_of_improvement,
    seeds_to_separate,
    separated,
    t_interval,
)


def test_the_t_interval_is_the_textbook_one():
    # mean 3, sample std sqrt(2.5), t(0.975, 4) = 2.776445
    low, high = t_interval([1, 2, 3, 4, 5])
    half = 2.776445 * math.sqrt(2.5) / math.sqrt(5)
    assert (low, high) == pytest.approx((3 - half, 3 + half), rel=1e-6)
    assert t_interval([0.7, 0.7, 0.7]) == (0.7, 0.7)  # seeds that agree: no width
    assert t_interval([2.0]) == (2.0, 2.0)
    assert all(math.isnan(x) for x in t_interval([]))
    assert mean_std([1, 2, 3, 4, 5]) == pytest.approx((3.0, math.sqrt(2.5)))


def test_seeds_to_separate_is_where_the_two_t_intervals_stop_overlapping():
    # means 0 and 1, std 0.5 each: t(0.975, n - 1) / sqrt(n) < 1 first at n = 7
    # (t(0.975, 5) / sqrt(6) = 1.050, t(0.975, 6) / sqrt(7) = 0.925)
    assert seeds_to_separate((0.0, 0.5), (1.0, 0.5)) == 7
    assert seeds_to_separate((1.0, 0.5), (0.0, 0.5)) == 7  # either order
    assert seeds_to_separate((0.0, 1.0), (1.0, 1.0)) == 18  # twice the spread: more seeds
    assert seeds_to_separate((0.0, 0.5), (2.0, 0.5)) == 4  # twice the gap: fewer
    assert seeds_to_separate((1.0, 0.5), (1.0, 0.5)) is None  # equal means never separate
    # at that many seeds the t-intervals of samples with exactly these means and stds part
    n = seeds_to_separate((0.0, 0.5), (1.0, 0.5))
    unit = np.array([-1.0, 1.0] * (n // 2) + [0.0] * (n % 2))
    unit /= unit.std(ddof=1)
    assert separated(t_interval(0.5 * unit), t_interval(1.0 + 0.5 * unit))
    fewer = np.array([-1.0, 1.0] * ((n - 1) // 2) + [0.0] * ((n - 1) % 2))
    fewer /= fewer.std(ddof=1)
    assert not separated(t_interval(0.5 * fewer), t_interval(1.0 + 0.5 * fewer))


def test_separation_and_normalisation():
    assert separated((0, 1), (1.5, 2)) and separated((1.5, 2), (0, 1))
    assert not separated((0, 1), (0.9, 2))
    assert normalised(np.array([0.0, 50.0, 100.0]), 0.0, 200.0).tolist() == [0, 0.25, 0.5]
    with pytest.raises(ValueError):
        normalised(np.array([1.0]), 3.0, 3.0)


def test_probability_of_improvement_reads_which_runs_are_better():
    rng = np.random.default_rng(0)
    low = rng.random((5, 4))
    high = low + 10
    p, lo, hi = probability_of_improvement(high, low, reps=500)
    assert p == 1.0 and lo == 1.0 and hi == 1.0
    p, _, _ = probability_of_improvement(low, high, reps=500)
    assert p == 0.0
    p, lo, hi = probability_of_improvement(low, low.copy(), reps=500)
    assert p == pytest.approx(0.5) and lo <= 0.5 <= hi  # ties count half


def test_aggregate_intervals_give_the_mean_and_the_interquartile_mean():
    scores = {"a": np.arange(1.0, 9.0).reshape(4, 2)}  # 8 runs x tasks: 1..8
    out = aggregate_intervals(scores, reps=500)
    assert out["a"]["mean"][0] == pytest.approx(4.5)
    assert out["a"]["iqm"][0] == pytest.approx(4.5)  # the middle half: 3, 4, 5, 6
    skewed = {"b": np.array([[0.0, 0.0], [1.0, 1.0], [1.0, 1.0], [100.0, 100.0]])}
    b = aggregate_intervals(skewed, reps=500)["b"]
    assert b["iqm"][0] == pytest.approx(1.0) and b["mean"][0] > 20  # IQM ignores the outlier
    assert b["mean"][1] <= b["mean"][0] <= b["mean"][2]
