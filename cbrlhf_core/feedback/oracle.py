"""The synthetic oracle: the paper's labelling rule plus the B-Pref simulated-teacher family.

Paper (section 7): y_r prefers the higher ground-truth reward return, y_c the lower ground-truth
cost return, and z = 1 iff a clip's ground-truth cumulative cost is > 0. The B-Pref teachers
(Lee et al. 2021) add, to all three questions: Bradley-Terry "stochastic" answers (beta), a
"mistake" probability, a "myopic" discount towards the end of the clip, "skip" when both clips
are below a threshold, and "equal" when returns are within a margin.
"""

from __future__ import annotations

import math
import zlib
from collections.abc import Sequence

import numpy as np

from cbrlhf_core.config import TeacherConfig
from cbrlhf_core.data.trajectory import Trajectory, TrajectoryPair
from cbrlhf_core.feedback.base import EQUAL, Label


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

    def _prefer(self, a: float, b: float, rng: np.random.Generator,
                allow_skip: bool = True) -> float | None:
        """1.0 if b is preferred to a (higher is better), 0.0 if a, EQUAL or None (skip)."""
        t = self.teacher
        if allow_skip and t.skip_threshold > 0 and max(a, b) < t.skip_threshold:
            return None
        if t.equal_threshold > 0 and abs(a - b) < t.equal_threshold:
            return EQUAL
        if math.isinf(t.beta):
            y = 1.0 if b > a else 0.0 if a > b else EQUAL
        else:
            p_b = 1.0 / (1.0 + math.exp(-t.beta * (b - a)))
            y = 1.0 if rng.random() < p_b else 0.0
        if y != EQUAL and t.mistake > 0 and rng.random() < t.mistake:
            y = 1.0 - y
        return y

    def _violation(self, tau: Trajectory, rng: np.random.Generator) -> int:
        z = 1 if tau.costs.sum() > 0 else -1
        if self.teacher.mistake > 0 and rng.random() < self.teacher.mistake:
            z = -z
        return z

    def label_pair(self, pair: TrajectoryPair, rng: np.random.Generator) -> Label:
        r0, r1 = self._weighted(pair.tau0.rewards), self._weighted(pair.tau1.rewards)
        c0, c1 = self._weighted(pair.tau0.costs), self._weighted(pair.tau1.costs)
        y_r = self._prefer(r0, r1, rng)
        # y_c = 1 means tau0 is safer: "prefer" on negated costs ranks the safer clip higher,
        # and _prefer returns 1 when its second argument wins, so pass tau0 second.
        y_c = self._prefer(-c1, -c0, rng, allow_skip=False)  # skip is about uninformative rewards
        return Label(pair.pair_key, y_r, y_c, self._violation(pair.tau0, rng),
                     self._violation(pair.tau1, rng), annotator="oracle")

    def rng_for(self, pair_key: str) -> np.random.Generator:
        """Noise drawn from (seed, pair id) alone, so a pair gets the same answers whichever
        process labels it and in whatever order: the in-process and the HTTP oracle agree."""
        return np.random.default_rng([self.seed, zlib.crc32(pair_key.encode()), 7])

    def label(self, pairs: Sequence[TrajectoryPair], iteration: int) -> list[Label]:
        return [self.label_pair(p, self.rng_for(p.pair_key)) for p in pairs]


# Named teachers for the command line (B-Pref's defaults where it has them; thresholds are
# absolute, in return units of a 50-step clip).
TEACHERS: dict[str, dict] = {
    "rational": {},
    "stochastic": {"beta": 1.0},
    "mistake": {"mistake": 0.1},
    "myopic": {"gamma": 0.9},
    "skip": {"skip_threshold": 0.5},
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
