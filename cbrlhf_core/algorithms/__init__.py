"""The four algorithms as configurations of one trainer (algorithm.md section 6).

| algorithm | learns cost (y_c, z) | Lagrangian lambda | feedback on current policy + hypergradient |
| PEBBLE    | no                   | no                | no: replay queries by ensemble disagreement,
|           |                      |                   |     state-entropy pre-training |
| Safe RLHF | yes                  | yes               | no: plain Bradley-Terry fits of r and c |
| PARL      | no                   | no                | yes (reward only) |
| CB-RLHF   | yes                  | yes               | yes, with Proposition 1 and eq. 9-10 |

Two upper bounds run in the same trainer without labels, on the simulator's reward and cost:
`sac` (ground-truth reward, no constraint) and `sac-lag` (ground-truth reward and cost, the same
Lagrangian dual steps as the learned-cost algorithms). They are the yardstick for "fraction of
the upper bound" in every results table.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class AlgorithmSpec:
    """What distinguishes one algorithm: the trainer's loop is the same for all."""

    name: str
    learns_cost: bool
    """Fits c_psi to y_c and z labels."""
    lagrangian: bool
    """The lower level has the constraint: dual steps on lambda."""
    queries: str
    """Which pairs are labelled: "current-policy", "replay", "replay-disagreement" or "none"
    (cbrlhf_core.queries)."""
    upper_step: str
    """The upper level's gradient: "bradley-terry", "hypergradient" or "none"
    (cbrlhf_core.upper.steps)."""
    score_estimator: str = "lambda-only"
    """Estimator of the f-weighted score terms (cbrlhf_core.upper.estimators)."""
    default_ensemble: int = 1
    unsupervised_pretrain: bool = False
    ground_truth: bool = False
    """Reward (and, with `lagrangian`, cost) from the simulator: no models, no labels."""

    @property
    def uses_labels(self) -> bool:
        return not self.ground_truth


ALGORITHMS: dict[str, AlgorithmSpec] = {
    "cb-rlhf": AlgorithmSpec("cb-rlhf", learns_cost=True, lagrangian=True,
                             queries="current-policy", upper_step="hypergradient"),
    "safe-rlhf": AlgorithmSpec("safe-rlhf", learns_cost=True, lagrangian=True,
                               queries="replay", upper_step="bradley-terry"),
    # PARL's hypergradient is the policy-dependence of F through phi. For a neural reward
    # "successor" (a learned critic) and "rollout" (counterfactual rollouts) give it for the
    # last layer, "mc" for all layers but biased. At the medium budget PARL learned the same
    # with "successor" as without, and on HalfCheetah that critic's error on its terms is
    # 0.90-1.08 of their norm, no better than leaving them out
    # (docs/studies/hypergradient-estimators.md). So PARL drops them by default and keeps its other
    # trait, labels on the current policy; --set upper.score_estimator=successor (or rollout)
    # makes it bi-level.
    "parl": AlgorithmSpec("parl", learns_cost=False, lagrangian=False,
                          queries="current-policy", upper_step="hypergradient"),
    "pebble": AlgorithmSpec("pebble", learns_cost=False, lagrangian=False,
                            queries="replay-disagreement", upper_step="bradley-terry",
                            default_ensemble=3, unsupervised_pretrain=True),
    "sac": AlgorithmSpec("sac", learns_cost=False, lagrangian=False, queries="none",
                         upper_step="none", ground_truth=True),
    "sac-lag": AlgorithmSpec("sac-lag", learns_cost=False, lagrangian=True, queries="none",
                             upper_step="none", ground_truth=True),
}


LAMBDA_PATH_SETTINGS = frozenset({"upper.lambda_path", "upper.indirect_ratio_max"})
"""The path through lambda*: only a bi-level upper step on a learned cost has one
(cbrlhf_core.upper.steps.HypergradientStep)."""


def unread_settings(cfg) -> frozenset[str]:
    """The dotted names of settings that cannot change a run of `cfg`, so that they do not
    decide whether a stored run is the run `cfg` asks for (checkpoint.differing_settings):
    a new default of the lambda path's bound leaves the runs of the other algorithms valid.
    Only what is known to be unread is listed; an algorithm not registered reads everything."""
    spec = ALGORITHMS.get(cfg.algorithm)
    if spec is None:
        return frozenset()
    if spec.upper_step == "hypergradient" and spec.learns_cost and cfg.upper.bilevel:
        # without the path there is no bound on it
        return frozenset() if cfg.upper.lambda_path else frozenset({"upper.indirect_ratio_max"})
    return LAMBDA_PATH_SETTINGS


def register_algorithm(spec: AlgorithmSpec) -> None:
    """Add an algorithm, chosen by `algorithm=<spec.name>`: a combination of the trainer's
    strategies (which pairs are labelled, the upper step, whether the lower level is
    constrained). Register it in a module named in the config's `plugins`."""
    if not isinstance(spec, AlgorithmSpec):
        raise ValueError(f"register_algorithm takes an AlgorithmSpec, got {type(spec).__name__}")
    if spec.name in BUILT_IN:
        raise ValueError(f"algorithm {spec.name!r} is built in and cannot be replaced")
    if spec.upper_step not in ("bradley-terry", "hypergradient", "none"):
        raise ValueError(f"register_algorithm({spec.name!r}): upper_step must be "
                         f"'bradley-terry', 'hypergradient' or 'none', got {spec.upper_step!r}")
    ALGORITHMS[spec.name] = spec


BUILT_IN = tuple(ALGORITHMS)
