"""The synthetic oracle: the paper's labelling rule plus the B-Pref simulated-teacher family.

Paper (section 7): y_r prefers the higher ground-truth reward return, y_c the lower ground-truth
cost return, and z = 1 iff a clip's ground-truth cumulative cost is > 0. The B-Pref teachers
(Lee et al. 2021) add, to all three questions: Bradley-Terry "stochastic" answers (beta), a
"mistake" probability, a "myopic" discount towards the end of the clip, "skip" when both clips
are below a threshold, and "equal" when returns are within a margin. The default convention is
B-Pref's code (`TeacherConfig.convention`); the equivalents for y_c and z are in
docs/algorithm.md section 2.
"""

from __future__ import annotations

import math
import zlib
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from cbrlhf_core.config import TeacherConfig
from cbrlhf_core.data.trajectory import Trajectory, TrajectoryPair
from cbrlhf_core.feedback.base import EQUAL, Label


@dataclass(frozen=True)
class BatchReturns:
    """What B-Pref's relative thresholds are fractions of: the mean plain (undiscounted)
    reward and cost return of a clip in the query batch."""

    reward: float
    cost: float


def batch_returns(pairs: Sequence[TrajectoryPair]) -> BatchReturns:
    clips = [tau for p in pairs for tau in (p.tau0, p.tau1)]
    if not clips:
        return BatchReturns(0.0, 0.0)
    return BatchReturns(float(np.mean([t.rewards.sum() for t in clips])),
                        float(np.mean([t.costs.sum() for t in clips])))


def _sigmoid(x: float) -> float:
    """1 / (1 + exp(-x)) through tanh, which cannot overflow: exp does past |x| ~ 710."""
    return 0.5 * (1.0 + math.tanh(0.5 * x))


class SyntheticOracle:
    def __init__(self, teacher: TeacherConfig | None = None, seed: int = 0):
        self.teacher = teacher or TeacherConfig()
        self.seed = seed

    def _weighted(self, values: np.ndarray) -> float:
        g = self.teacher.gamma
        if g == 1.0:
            return float(values.sum())
        w = g ** np.arange(len(values) - 1, -1, -1)  # myopic: the end of the clip weighs most
        return float((w * values).sum())

    def _prefer(self, a: float, b: float, a_seen: float, b_seen: float, equal_threshold: float,
                tie: float | None, rng: np.random.Generator) -> float:
        """1.0 if b is preferred to a (higher is better), 0.0 if a, or EQUAL. a, b are the
        (myopic) returns the preference reads; a_seen, b_seen what the equal margin reads.
        `tie` answers an exact tie a == b for every teacher; None leaves it to the teacher's
        own rule, as B-Pref's reward answers do (rational: the first clip; stochastic: 1/2)."""
        t = self.teacher
        if equal_threshold > 0 and abs(a_seen - b_seen) < equal_threshold:
            return EQUAL
        if tie is not None and a == b:
            return tie
        if math.isinf(t.beta):
            y = 1.0 if b > a else 0.0
        else:
            y = 1.0 if rng.random() < _sigmoid(t.beta * (b - a)) else 0.0
        if t.mistake > 0 and rng.random() < t.mistake:
            y = 1.0 - y
        return y

    def _violation(self, tau: Trajectory, rng: np.random.Generator) -> int:
        z = 1 if tau.costs.sum() > 0 else -1
        if self.teacher.mistake > 0 and rng.random() < self.teacher.mistake:
            z = -z
        return z

    def label_pair(self, pair: TrajectoryPair, rng: np.random.Generator,
                   batch: BatchReturns | None = None) -> Label:
        """The teacher's answers for one pair. `batch`: the query batch's mean clip returns,
        which the "b-pref" convention's thresholds are fractions of (needed only when a
        threshold is set)."""
        t = self.teacher
        bpref = t.convention == "b-pref"
        skip, equal_r, equal_c = t.skip_threshold, t.equal_threshold, t.equal_threshold
        if bpref and (skip > 0 or equal_r > 0):
            if batch is None:
                raise ValueError("the b-pref teachers' thresholds are relative to the query "
                                 "batch's mean return: pass `batch` (or use label())")
            skip, equal_r, equal_c = skip * batch.reward, equal_r * batch.reward, equal_c * batch.cost
        r0, r1 = self._weighted(pair.tau0.rewards), self._weighted(pair.tau1.rewards)
        c0, c1 = self._weighted(pair.tau0.costs), self._weighted(pair.tau1.costs)
        # B-Pref's thresholds read the plain returns; the myopic weights only the preference
        seen_r = ((float(pair.tau0.rewards.sum()), float(pair.tau1.rewards.sum())) if bpref
                  else (r0, r1))
        seen_c = ((float(pair.tau0.costs.sum()), float(pair.tau1.costs.sum())) if bpref
                  else (c0, c1))
        skipped = skip > 0 and (max(seen_r) <= skip if bpref else max(seen_r) < skip)
        if skipped and bpref:  # B-Pref withdraws the query: no answer to any question
            return Label(pair.pair_key, None, None, None, None, annotator="oracle")
        # B-Pref's teachers answer an exact reward tie by their own rule. Costs tie exactly
        # whenever both clips are safe (zero cost), so a hard y_c there would call one of two
        # safe clips the costlier: a cost tie is "equal" in both conventions.
        y_r = None if skipped else self._prefer(r0, r1, *seen_r, equal_r,
                                                None if bpref else EQUAL, rng)
        # y_c = 1 means tau0 is safer: "prefer" on negated costs ranks the safer clip higher,
        # and _prefer returns 1 when its second argument wins, so pass tau0 second.
        y_c = self._prefer(-c1, -c0, -seen_c[1], -seen_c[0], equal_c, EQUAL, rng)
        return Label(pair.pair_key, y_r, y_c, self._violation(pair.tau0, rng),
                     self._violation(pair.tau1, rng), annotator="oracle")

    def rng_for(self, pair_key: str) -> np.random.Generator:
        """Noise drawn from (seed, pair id) alone, so a pair gets the same answers whichever
        process labels it and in whatever order: the in-process and the HTTP oracle agree."""
        return np.random.default_rng([self.seed, zlib.crc32(pair_key.encode()), 7])

    def label(self, pairs: Sequence[TrajectoryPair], iteration: int) -> list[Label]:
        batch = batch_returns(pairs)
        return [self.label_pair(p, self.rng_for(p.pair_key), batch) for p in pairs]


# Named teachers for the command line, with B-Pref's values (the skip and equal thresholds are
# fractions of the batch's mean clip return under the default "b-pref" convention).
TEACHERS: dict[str, dict] = {
    "rational": {},
    "stochastic": {"beta": 1.0},
    "mistake": {"mistake": 0.1},
    "myopic": {"gamma": 0.9},
    "skip": {"skip_threshold": 0.1},
    "equal": {"equal_threshold": 0.1},
}


def teacher_from_names(names: Sequence[str], **overrides: float | None) -> TeacherConfig:
    """Combine named teachers (e.g. ["stochastic", "myopic"]), then explicit overrides."""
    fields: dict[str, float] = {}
    for name in names:
        if name not in TEACHERS:
            raise ValueError(f"unknown teacher {name!r}; choose from {', '.join(TEACHERS)}")
        fields.update(TEACHERS[name])
    fields.update({k: v for k, v in overrides.items() if v is not None})
    return TeacherConfig(**fields)


def trajectory_from_returns(rewards: Sequence[float], costs: Sequence[float],
                            policy_version: int = 0) -> Trajectory:
    """A trajectory holding only what the oracle reads: the per-step ground truth."""
    r, c = np.asarray(rewards, float), np.asarray(costs, float)
    n = len(r)
    return Trajectory(env="", obs=np.zeros((n, 0)), actions=np.zeros((n, 0)), rewards=r, costs=c,
                      qpos=np.zeros((n + 1, 0)), qvel=np.zeros((n + 1, 0)), seed=0,
                      policy_version=policy_version)
