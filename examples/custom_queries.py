"""A query strategy of your own: of twice as many fresh pairs as asked, label the ones whose
clips the learned cost tells apart most.

Importing this module registers the strategy "cost-gap"; `feedback.queries=cost-gap` picks it
(with `plugins=examples.custom_queries`, from the command line too):

    cbrlhf train --env Swimmer --set plugins=examples.custom_queries --set feedback.queries=cost-gap

Run as a script, it trains CB-RLHF with it:

    python examples/custom_queries.py --preset demo
"""

import torch

from cbrlhf_core.data.trajectory import TrajectoryPair
from cbrlhf_core.queries import CurrentPolicyQueries, QueryContext, register_query_strategy


class CostGapQueries:
    """Fresh clips of the current policy (what CB-RLHF's hypergradient assumes), twice as many
    pairs as asked; keep those whose learned cost differs most between the two clips."""

    def __init__(self, context: QueryContext, cost_model):
        self.context, self.cost_model = context, cost_model
        self.fresh = CurrentPolicyQueries(context.cfg, context.rollout, context.actor)
        self.last_metrics: dict[str, float] = {}  # logged with the iteration

    def _cost(self, clip) -> float:
        obs = torch.as_tensor(clip.obs, dtype=torch.float32, device=self.context.device)
        act = torch.as_tensor(clip.actions, dtype=torch.float32, device=self.context.device)
        with torch.no_grad():
            return float(self.cost_model(obs, act).sum())

    def __call__(self, k: int, n: int | None = None) -> list[TrajectoryPair]:
        n = self.context.cfg.feedback.pairs_per_iter if n is None else n
        candidates = self.fresh(k, 2 * n)
        gap = [abs(self._cost(p.tau0) - self._cost(p.tau1)) for p in candidates]
        keep = sorted(range(len(candidates)), key=lambda i: -gap[i])[:n]
        self.last_metrics = {"queries/cost_gap": sum(gap[i] for i in keep) / max(1, len(keep))}
        # each pair keeps a key unique within the iteration
        return [TrajectoryPair(candidates[i].tau0, candidates[i].tau1, k, f"{k}-{j}")
                for j, i in enumerate(keep)]


def _build(context: QueryContext) -> CostGapQueries:
    if context.cost_model is None:
        raise ValueError("cost-gap ranks pairs by the learned cost: use an algorithm that "
                         "learns one (cb-rlhf, safe-rlhf)")
    return CostGapQueries(context, context.cost_model)


register_query_strategy("cost-gap", _build)

if __name__ == "__main__":
    import argparse

    from cbrlhf_core.config import build_config
    from cbrlhf_core.feedback import SyntheticOracle
    from cbrlhf_core.trainer import Trainer

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="Swimmer")
    parser.add_argument("--preset", default="demo")
    args = parser.parse_args()
    cfg = build_config(args.preset, env=args.env, algo="cb-rlhf", seed=0,
                       overrides=["plugins=examples.custom_queries", "feedback.queries=cost-gap"])
    trainer = Trainer(cfg, SyntheticOracle(cfg.feedback.teacher, seed=cfg.seed))
    for m in trainer.run():
        print(f"iteration {m['iteration']}: labels {m['labels/used']}, "
              f"mean cost gap of the labelled pairs {m['queries/cost_gap']:.3f}")
    trainer.close()
