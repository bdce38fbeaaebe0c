"""The statistics of finished runs, one rule for every report: the sweep's table.md, the Table 1
report, the lower-level and bi-level benchmarks and their plots.

- A run counts once it has logged its last outer iteration; its final evaluation is that
  iteration's (every run evaluates at its last iteration). Curves over training match the
  seeds by iteration (or env step), never by position: at each x, the mean and spread over
  the seeds that logged the value there (seed_band).
- The spread over seeds is the sample std (ddof 1).
- A cell's interval is the 95 % Student-t interval of its mean over seeds: at n = 5 the
  percentile bootstrap undercovers (it cannot be wider than the seeds' range), and t holds
  for a mean of roughly normal per-seed results. A cell whose seeds all agree has a
  zero-width interval.
- Across tasks, rliable's stratified bootstrap (Agarwal et al. 2021) gives the intervals of
  the mean and the interquartile mean (IQM) of normalised scores and of the probability of
  improvement; its performance profiles give the share of runs above each normalised score.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

CONFIDENCE = 0.95
BOOTSTRAP_REPS = 20_000
SPREAD = "sample std (ddof 1)"


def mean_std(values: Sequence[float]) -> tuple[float, float]:
    """The mean and the sample std (n - 1) over seeds; one seed has std 0."""
    a = np.asarray(values, float)
    return float(a.mean()), float(a.std(ddof=1)) if len(a) > 1 else 0.0


def t_interval(values: Sequence[float], confidence: float = CONFIDENCE) -> tuple[float, float]:
    """The Student-t confidence interval of the mean over seeds; one value, or values that
    all agree, give a zero-width interval; none give (nan, nan)."""
    from scipy import stats

    a = np.asarray(values, float)
    if len(a) == 0:
        return math.nan, math.nan
    if np.ptp(a) == 0:  # one seed, or seeds that all agree
        return float(a[0]), float(a[0])
    mean = float(a.mean())
    half = float(stats.t.ppf(0.5 + confidence / 2, len(a) - 1) * a.std(ddof=1) / math.sqrt(len(a)))
    return mean - half, mean + half


def seeds_to_separate(a: tuple[float, float], b: tuple[float, float],
                      confidence: float = CONFIDENCE, most: int = 1000) -> int | None:
    """How far two rows are from separating: the fewest seeds a row at which their t-intervals
    of the mean (t_interval) would not overlap, were each row's (mean, sample std) what it is
    now. None where not within `most` seeds (equal means never separate)."""
    from scipy import stats

    gap, spread = abs(a[0] - b[0]), a[1] + b[1]
    n = np.arange(2, most + 1)
    apart = stats.t.ppf(0.5 + confidence / 2, n - 1) * spread / np.sqrt(n) < gap
    return int(n[apart.argmax()]) if apart.any() else None


def separated(a: tuple[float, float], b: tuple[float, float]) -> bool:
    """Whether two intervals do not overlap."""
    return a[1] < b[0] or b[1] < a[0]


def normalised(score: np.ndarray, low, high) -> np.ndarray:
    """Scores as a share of the way from `low` (e.g. a random policy, or 0) to `high` (the
    ground-truth bound's mean); `low` and `high` are numbers or one per task (the last axis
    of `score`)."""
    span = np.asarray(high, float) - np.asarray(low, float)
    if np.any(span == 0):
        raise ValueError("normalising by a bound equal to the baseline")
    return (np.asarray(score, float) - low) / span


def aggregate_intervals(scores: dict[str, np.ndarray], reps: int = BOOTSTRAP_REPS,
                        seed: int = 0) -> dict[str, dict[str, tuple[float, float, float]]]:
    """Per algorithm, the mean and the IQM over runs and tasks of `scores[algo]` (runs x
    tasks, normalised), each as (point, low, high) with rliable's stratified bootstrap."""
    from rliable import library as rly
    from rliable import metrics

    np.random.seed(seed)  # rliable draws from numpy's global generator

    def both(x):
        return np.array([metrics.aggregate_mean(x), metrics.aggregate_iqm(x)])

    points, cis = rly.get_interval_estimates(scores, both, reps=reps)
    return {algo: {name: (float(points[algo][i]), float(cis[algo][0][i]), float(cis[algo][1][i]))
                   for i, name in enumerate(("mean", "iqm"))} for algo in scores}


def probability_of_improvement(x: np.ndarray, y: np.ndarray, reps: int = BOOTSTRAP_REPS,
                               seed: int = 0) -> tuple[float, float, float]:
    """P(X > Y) of a run of X against one of Y on the same task, averaged over tasks (the
    Mann-Whitney statistic; ties count half), with its stratified-bootstrap interval. `x`,
    `y`: runs x tasks, higher better."""
    from rliable import library as rly
    from rliable import metrics

    np.random.seed(seed)
    points, cis = rly.get_interval_estimates({"pair": (x, y)}, metrics.probability_of_improvement,
                                             reps=reps)
    return float(points["pair"]), float(cis["pair"][0][0]), float(cis["pair"][1][0])


def performance_profile(scores: dict[str, np.ndarray], thresholds: np.ndarray,
                        reps: int = 2_000, seed: int = 0):
    """Per algorithm, the share of runs (over tasks and seeds) whose normalised score exceeds
    each threshold, with its stratified-bootstrap band: (profiles, bands) as rliable's
    create_performance_profile gives them."""
    from rliable import library as rly

    np.random.seed(seed)
    return rly.create_performance_profile(scores, thresholds, reps=reps)


def seed_band(histories: list[list[dict]], x_key: str, y_key: str
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """x, and the mean and std of y over the runs that logged it at that x. Runs are matched
    by x, not by position: an accuracy is missing where no new label decides it, so one run's
    series can skip iterations that another's has."""
    series = [{m[x_key]: m[y_key] for m in h if y_key in m and x_key in m} for h in histories]
    series = [s for s in series if s]
    if not series:
        return np.array([]), np.array([]), np.array([])
    x = np.array(sorted(set().union(*series)), float)
    y = np.array([[s.get(v, np.nan) for v in x] for s in series], float)
    # the sample std (ddof 1) as every report's; 0 where one run has the value
    counts = np.sum(~np.isnan(y), 0)
    sq = np.nansum((y - np.nanmean(y, 0)) ** 2, 0)
    std = np.sqrt(np.divide(sq, counts - 1, out=np.zeros_like(sq), where=counts > 1))
    return x, np.nanmean(y, 0), std
