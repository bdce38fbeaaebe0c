"""Which clip pairs are sent for labelling each outer iteration (algorithm.md section 6).
`AlgorithmSpec.queries` (or `feedback.queries`, to swap it) names one strategy, built in or
added with `register_query_strategy`:

- "current-policy": fresh clips of the current actor (CB-RLHF, PARL: the feedback the
  hypergradient differentiates through);
- "replay": clips drawn from the replay buffer (Safe RLHF);
- "replay-disagreement": PEBBLE's -- `feedback.candidates_factor` times as many replay
  candidates, keeping the pairs on which the reward ensemble disagrees most (or whose
  preference it is least sure of: `feedback.query_ranking`).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import torch
from torch import nn

from cbrlhf_core.config import ExperimentConfig
from cbrlhf_core.data.replay import ReplayBuffer
from cbrlhf_core.data.trajectory import Trajectory, TrajectoryPair
from cbrlhf_core.feedback.base import Label
from cbrlhf_core.losses import PairBatch

RolloutFn = Callable[[dict, int, Sequence[int]], list[Trajectory]]


def pairs_to_batch(pairs: Sequence[TrajectoryPair], labels: Sequence[Label], length: int,
                   device: torch.device) -> PairBatch:
    """Pad clips to `length` (a step mask marks real steps) and encode labels with masks.
    One row per label: a pair answered by several annotators counts once per answer."""
    by_id = {p.pair_key: p for p in pairs}
    kept = [(by_id[lab.pair_key], lab) for lab in labels if lab.pair_key in by_id and not lab.empty]
    n = len(kept)
    obs_dim = kept[0][0].tau0.obs.shape[-1] if kept else 1
    act_dim = kept[0][0].tau0.actions.shape[-1] if kept else 1

    state_dim = (kept[0][0].tau0.qpos.shape[-1] + kept[0][0].tau0.qvel.shape[-1]) if kept else 0

    def clips(side: int):
        obs = np.zeros((n, length, obs_dim), np.float32)
        act = np.zeros((n, length, act_dim), np.float32)
        step = np.zeros((n, length), np.float32)
        state = np.zeros((n, length, state_dim), np.float64)
        for i, (pair, _) in enumerate(kept):
            tau = pair.tau1 if side else pair.tau0
            t = min(len(tau), length)
            obs[i, :t], act[i, :t], step[i, :t] = tau.obs[:t], tau.actions[:t], 1.0
            if state_dim:
                state[i, :t] = np.concatenate([tau.qpos[:t], tau.qvel[:t]], axis=-1)
        return (torch.as_tensor(obs, device=device), torch.as_tensor(act, device=device),
                torch.as_tensor(step, device=device), torch.as_tensor(state, device=device))

    def answers(name: str):
        vals = [getattr(lab, name) for _, lab in kept]
        y = torch.tensor([0.0 if v is None else float(v) for v in vals], device=device)
        m = torch.tensor([0.0 if v is None else 1.0 for v in vals], device=device)
        return y, m

    obs0, act0, step0, state0 = clips(0)
    obs1, act1, step1, state1 = clips(1)
    (y_r, m_r), (y_c, m_c), (z0, m_z0), (z1, m_z1) = (answers(k) for k in ("y_r", "y_c", "z0", "z1"))
    return PairBatch(obs0, act0, obs1, act1, y_r, m_r, y_c, m_c, z0, m_z0, z1, m_z1, step0, step1,
                     state0=state0, state1=state1)


def _pair_up(clips: Sequence[Trajectory], k: int) -> list[TrajectoryPair]:
    return [TrajectoryPair(clips[2 * i], clips[2 * i + 1], k, f"{k}-{i}")
            for i in range(len(clips) // 2)]


class CurrentPolicyQueries:
    """2N fresh clips of the current actor, seeded by (seed, k) so a retried iteration asks
    for the same clips."""

    last_metrics: dict[str, float] = {}  # nothing to report about fresh clips

    def __init__(self, cfg: ExperimentConfig, rollout: RolloutFn, actor: nn.Module):
        self.cfg, self.rollout, self.actor = cfg, rollout, actor

    def __call__(self, k: int, n: int | None = None) -> list[TrajectoryPair]:
        """`n` pairs (default feedback.pairs_per_iter): the first n of the iteration's."""
        n = self.cfg.feedback.pairs_per_iter if n is None else n
        base = self.cfg.seed * 1_000_003 + k * 10_007
        return _pair_up(self.rollout(self.actor.state_dict(), k,
                                     [base + i for i in range(2 * n)]), k)


def _ranks(v: torch.Tensor) -> torch.Tensor:
    return torch.argsort(torch.argsort(v)).double()  # ties broken by position


def rank_correlation(x: torch.Tensor, y: torch.Tensor) -> float:
    """Spearman's rank correlation (nan for fewer than 3 values or a constant input)."""
    if len(x) < 3 or float(x.std()) == 0 or float(y.std()) == 0:
        return float("nan")
    return float(torch.corrcoef(torch.stack([_ranks(x), _ranks(y)]))[0, 1])


def partial_rank_correlation(x: torch.Tensor, y: torch.Tensor, z: torch.Tensor) -> float:
    """Spearman's correlation of x and y with z's (linear, in ranks) part taken out of both."""
    if len(x) < 4:
        return float("nan")
    rx, ry, rz = (r - r.mean() for r in map(_ranks, (x, y, z)))
    res = [r - (r @ rz) / (rz @ rz) * rz for r in (rx, ry)]
    denom = float(res[0].norm() * res[1].norm())
    return float(res[0] @ res[1]) / denom if denom > 0 else float("nan")


def ranking_diagnostics(score: torch.Tensor, p1: torch.Tensor, truth: torch.Tensor,
                        selected: list[int]) -> dict[str, float]:
    """How well a query ranking points at the reward model's errors on its candidates.
    error = |mean_j P_j(tau1 > tau0) - y*| against the rational answer y* from true returns.
    Both the members' spread and the error grow as the mean preference nears 0.5 (the sigmoid
    saturates at the ends), so the plain rank correlation is high for any ensemble; the
    partial one, given the margin |mean P - 0.5|, asks whether the spread says more."""
    mean_p = p1.mean(0)
    error = (mean_p - truth).abs()
    return {"diag/query_score_error_rank_corr": rank_correlation(score, error),
            "diag/query_score_error_rank_corr_given_margin": partial_rank_correlation(
                score, error, (mean_p - 0.5).abs()),
            "diag/query_score_mean": float(score.mean()),
            "diag/query_error_selected": float(error[selected].mean()),
            "diag/query_error_candidates": float(error.mean())}


def query_scores(p1: torch.Tensor, ranking: str) -> torch.Tensor:
    """PEBBLE's ranking of candidate pairs from each member's P(tau1 > tau0), (members, pairs):
    "disagreement" is the members' std of it, "entropy" their mean entropy of the preference
    (B-Pref's two samplers). Higher = asked first."""
    if ranking == "entropy":
        p = p1.clamp(1e-6, 1 - 1e-6)
        return -(p * p.log() + (1 - p) * (1 - p).log()).mean(0)
    if ranking == "disagreement":
        return p1.std(0)
    raise ValueError(f"query ranking must be 'disagreement' or 'entropy', got {ranking!r}")


class ReplayQueries:
    """N pairs of replay clips; with `disagreement`, PEBBLE's: the N of `candidates_factor` x N
    candidate pairs that rank highest by `feedback.query_ranking` over the reward ensemble's
    members -- the std of their P(tau1 > tau0), or their mean entropy of it. Before the first
    label there is no fitted model to rank with, and the pairs are uniform (B-Pref's first
    query).

    With ranking, `last_metrics` reports how well the ranking points at the model's errors:
    the rank correlation, over the candidates, between the ranking score and the ensemble
    mean's error |P(tau1 > tau0) - y*| against the rational answer y* from the clips' true
    returns (a diagnostic: the selection never reads the truth)."""

    def __init__(self, cfg: ExperimentConfig, buffer: ReplayBuffer, rng: np.random.Generator,
                 reward_model: nn.Module | None, device: torch.device, disagreement: bool,
                 fitted: Callable[[], bool] = lambda: True):
        self.cfg, self.buffer, self.rng, self.device = cfg, buffer, rng, device
        self.reward_model, self.disagreement, self.fitted = reward_model, disagreement, fitted
        self.last_metrics: dict[str, float] = {}

    def __call__(self, k: int, n: int | None = None) -> list[TrajectoryPair]:
        fb = self.cfg.feedback
        n = fb.pairs_per_iter if n is None else n
        ranked = self.disagreement and self.fitted()
        factor = fb.candidates_factor if ranked else 1
        cands = _pair_up(self.buffer.segments(2 * n * factor, fb.clip_length, self.rng,
                                              self.cfg.env), k)
        self.last_metrics = {}
        if not ranked:
            return cands
        # clips may be shorter than clip_length (early falls): pad, and mask the padding (the
        # labels are placeholders: only the clips are read here)
        batch = pairs_to_batch(cands, [Label(p.pair_key, None, None, None, -1) for p in cands],
                               fb.clip_length, self.device)
        with torch.no_grad():
            j0 = (self.reward_model.members(batch.obs0, batch.act0) * batch.step0).sum(-1)
            j1 = (self.reward_model.members(batch.obs1, batch.act1) * batch.step1).sum(-1)
            p1 = torch.sigmoid(j1 - j0)  # (members, candidates)
            score = query_scores(p1, fb.query_ranking)
        truth = torch.tensor([float(c.tau1.rewards.sum() > c.tau0.rewards.sum()) for c in cands],
                             device=p1.device)
        top = torch.argsort(score, descending=True)[:n].tolist()
        self.last_metrics = ranking_diagnostics(score, p1, truth, top)
        return [TrajectoryPair(cands[i].tau0, cands[i].tau1, k, f"{k}-{j}")
                for j, i in enumerate(top)]


class QueryStrategy(Protocol):
    """Called with the outer iteration k and a pair count n (None: feedback.pairs_per_iter),
    returns the pairs to label; `last_metrics` is what it measured, logged with the
    iteration."""

    last_metrics: dict[str, float]

    def __call__(self, k: int, n: int | None = None) -> list[TrajectoryPair]: ...


@dataclass(frozen=True)
class QueryContext:
    """What a query strategy may read: the config, the rollout function and the current
    actor (fresh clips), the replay buffer, the trainer's generator, the reward and cost
    models (None where the algorithm has none) and whether a label has fitted them yet, and
    the torch device."""

    cfg: ExperimentConfig
    rollout: RolloutFn
    actor: nn.Module
    buffer: ReplayBuffer
    rng: np.random.Generator
    reward_model: nn.Module | None
    cost_model: nn.Module | None
    device: torch.device
    fitted: Callable[[], bool]


QueryFactory = Callable[[QueryContext], QueryStrategy]
_STRATEGIES: dict[str, QueryFactory] = {
    "current-policy": lambda c: CurrentPolicyQueries(c.cfg, c.rollout, c.actor),
    "replay": lambda c: ReplayQueries(c.cfg, c.buffer, c.rng, c.reward_model, c.device, False,
                                      c.fitted),
    "replay-disagreement": lambda c: ReplayQueries(c.cfg, c.buffer, c.rng, c.reward_model,
                                                   c.device, True, c.fitted),
}
BUILT_IN_STRATEGIES = tuple(_STRATEGIES)


def register_query_strategy(name: str, factory: QueryFactory) -> None:
    """Add a query strategy, chosen by `feedback.queries=<name>`: `factory(context)` builds
    it once per run (QueryContext says what it may read). Register it in a module named in
    the config's `plugins`. Note that CB-RLHF's hypergradient assumes labels of the current
    policy: another strategy makes it a different method."""
    if not isinstance(name, str) or not name or name in ("auto", "none"):
        raise ValueError(f"a query strategy needs a name other than 'auto' and 'none', got {name!r}")
    if name in BUILT_IN_STRATEGIES:
        raise ValueError(f"query strategy {name!r} is built in and cannot be replaced")
    if not callable(factory):
        raise ValueError(f"register_query_strategy({name!r}): the factory must be callable")
    _STRATEGIES[name] = factory


def query_strategies() -> tuple[str, ...]:
    return tuple(_STRATEGIES)


def make_query_strategy(name: str, context: QueryContext) -> QueryStrategy:
    if name not in _STRATEGIES:
        raise ValueError(f"unknown query strategy {name!r}; choose one of "
                         f"{', '.join(_STRATEGIES)}")
    return _STRATEGIES[name](context)
