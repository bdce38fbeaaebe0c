"""The rollout score estimator's cost per outer iteration, at HalfCheetah sizes.

    python bench/rollout_cost.py [--points-timed 4]

One thread: counterfactual rollouts (`LocalRollout.score_differences`, what each Ray rollout
worker runs) for a few visited states of a `medium`-preset actor, with the reward and the cost
model's last layers, at the preset's `upper.rollout_count` and `upper.rollout_horizon`. Per
outer iteration the estimator needs 2 x pairs_per_iter x rollout_points such points; the time
divides by the number of rollout workers. The last line is
`rollout_upper_seconds=<seconds per outer iteration on one worker>`.
"""

from __future__ import annotations

import argparse
import time

import torch

from cbrlhf_core.config import preset
from cbrlhf_core.models.networks import StateActionModel
from cbrlhf_core.rollout import LocalRollout
from cbrlhf_core.upper.rollout_scores import ScorePoints


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--points-timed", type=int, default=4)
    parser.add_argument("--env", default="HalfCheetah")
    args = parser.parse_args()
    torch.set_num_threads(1)
    cfg = preset("medium")
    cfg.env = args.env
    up = cfg.upper
    local = LocalRollout(cfg)
    clip = local(local.actor.state_dict(), 0, [0])[0]
    n = min(args.points_timed, len(clip))
    points = ScorePoints(clip.qpos[:n], clip.qvel[:n], clip.actions[:n],
                         torch.arange(n).numpy())
    obs_dim, act_dim = clip.obs.shape[-1], clip.actions.shape[-1]
    models = [StateActionModel(obs_dim, act_dim, cfg.reward_model.hidden),
              StateActionModel(obs_dim, act_dim, cfg.cost_model.hidden)]
    settings = {"gamma": cfg.sac.gamma, "horizon": up.rollout_horizon,
                "rollouts": up.rollout_count}
    local.score_differences(local.actor.state_dict(), models, points.part(slice(0, 1)),
                            **settings)  # warm-up: makes the branch simulators
    t = time.perf_counter()
    local.score_differences(local.actor.state_dict(), models, points, **settings)
    per_point = (time.perf_counter() - t) / n
    per_iter = per_point * 2 * cfg.feedback.pairs_per_iter * up.rollout_points
    steps = 2 * up.rollout_count * up.rollout_horizon
    print(f"{args.env}: {per_point:.2f} s per point ({steps} simulator steps, "
          f"{steps / per_point:.0f} steps/s with the actor and both models); "
          f"{2 * cfg.feedback.pairs_per_iter * up.rollout_points} points per outer iteration "
          f"({cfg.feedback.pairs_per_iter} pairs x 2 clips x {up.rollout_points} steps): "
          f"{per_iter:.0f} s on one worker")
    print(f"rollout_upper_seconds={per_iter:.1f}")
    local.close()


if __name__ == "__main__":
    main()
