"""A cost of your own: a speed limit on the forward velocity, as a hinge.

Importing this module registers the cost kind "speed-limit"; naming the module in the
config's `plugins` makes every process of a run import it (the Ray workers too), so the same
cost works from the command line:

    cbrlhf train --env Swimmer --algorithm sac-lag --set plugins=examples.custom_cost \\
        --set cost.kind=speed-limit

Run as a script, it trains the ground-truth bound on it and prints the cost it measured:

    python examples/custom_cost.py --preset demo
"""

from cbrlhf_core.envs import StepState, register_cost


def speed_over_limit(state: StepState, threshold: float) -> float:
    """How far the step's forward velocity (m/s) is above the limit: > 0 violates."""
    return max(0.0, state.x_velocity - threshold)


register_cost("speed-limit", speed_over_limit,
              describe=lambda task, limit: f"max(0, x_velocity - {limit:g}) (forward speed, m/s)",
              default_threshold=0.1)

if __name__ == "__main__":
    import argparse

    from cbrlhf_core.config import build_config
    from cbrlhf_core.feedback import SyntheticOracle
    from cbrlhf_core.trainer import Trainer

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="Swimmer")
    parser.add_argument("--preset", default="demo")
    parser.add_argument("--algorithm", default="sac-lag")
    args = parser.parse_args()
    cfg = build_config(args.preset, env=args.env, algo=args.algorithm, seed=0,
                       overrides=["plugins=examples.custom_cost", "cost.kind=speed-limit"])
    print("cost:", cfg.cost.spec(cfg.env).describe(cfg.env))
    trainer = Trainer(cfg, SyntheticOracle(cfg.feedback.teacher, seed=cfg.seed))
    for m in trainer.run():
        if "eval/cost_return" in m:
            print(f"iteration {m['iteration']}: GT cost return {m['eval/cost_return']:.2f}, "
                  f"violation rate {m['eval/violation_rate']:.2f}")
    trainer.close()
