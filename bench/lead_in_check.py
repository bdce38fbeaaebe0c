"""What leaving a clip's lead-in out of the score sum costs, on MuJoCo.

    python bench/lead_in_check.py CHECKPOINT [--pairs 2000 --seed 0]

A clip of the current policy starts after 0..clip_start_max unrecorded steps of the same
policy, and the trainer sums grad log pi over the clip's steps only. On the path through
lambda (the part every estimator keeps) that is the sum of A_c(s_h, a_h) over the clip, where
the score of the whole trajectory sums from the episode's first step. Here each clip is
re-simulated with its lead-in recorded (the same seed, skip and noise as the trainer's clip,
so the clip itself is identical), labelled by the synthetic oracle, and grad_F_lambda is
computed both ways on batches of `feedback.pairs_per_iter` pairs, as one outer iteration does:

- `clip`: the trainer's estimate (scores over the clip's steps);
- `full`: scores over the lead-in and the clip, the unbiased one.

Reported: each estimate's mean and standard deviation over the batches, the truncation bias
(the paired mean difference, with its standard error) and each estimate's mean squared error
per iteration against the full estimate's mean. Writes docs/studies/lead-in-check.json; the
last line is `lead_in_bias_over_sd=<|bias| / sd of the clip-only estimate per iteration>`.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    from cbrlhf_core.data.trajectory import Trajectory, TrajectoryPair
    from cbrlhf_core.feedback import SyntheticOracle
    from cbrlhf_core.losses import log_likelihood
    from cbrlhf_core.queries import pairs_to_batch
    from cbrlhf_core.rollout import actor_policy, grow_lanes, rollout_clips_with_lead_ins
    from cbrlhf_core.trainer import Trainer
    from cbrlhf_core.upper.estimators import reinforce_weights

    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("checkpoint", type=Path)
    parser.add_argument("--pairs", type=int, default=2000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=ROOT / "docs/studies/lead-in-check.json")
    args = parser.parse_args()

    torch.set_num_threads(1)  # one core, as the trainer runs
    torch.manual_seed(args.seed)
    trainer = Trainer.resume(args.checkpoint, SyntheticOracle())
    cfg, sac = trainer.cfg, trainer.sac
    if not sac.has_cost_critic or trainer.cost_model is None:
        parser.error(f"{args.checkpoint} has no cost critic and cost model: the path through "
                     "lambda exists only for cb-rlhf and safe-rlhf")
    fb = cfg.feedback
    per_iter = fb.pairs_per_iter
    if args.pairs < 4 * per_iter:
        parser.error(f"--pairs must be at least {4 * per_iter} (4 batches of "
                     f"feedback.pairs_per_iter)")
    L, start_max = fb.clip_length, fb.start_max(cfg.episode_steps)
    oracle = SyntheticOracle(fb.teacher, seed=cfg.seed)

    # the trainer's clip of each seed, with its lead-in recorded
    started = time.perf_counter()
    seeds = [10**9 + args.seed * 10**7 + i for i in range(2 * args.pairs)]
    rolled = rollout_clips_with_lead_ins(
        grow_lanes([], len(seeds), cfg), actor_policy(sac.actor), seeds, clip_length=L,
        start_max=start_max, policy_version=trainer.iteration, env_name=cfg.env,
        act_dim=trainer.env.action_space.shape[0])
    whole, skips = [tau for tau, _ in rolled], [skip for _, skip in rolled]
    short = sum(len(tau) < skip + L for tau, skip in rolled)
    if short:  # the trainer would restart such a clip from another reset: not this estimate
        parser.error(f"{short} episodes ended inside their lead-in or clip; this check is "
                     "for tasks without termination (HalfCheetah, Swimmer)")
    simulate_seconds = time.perf_counter() - started

    def clip_of(tau: Trajectory, k: int) -> Trajectory:
        return Trajectory(env=tau.env, obs=tau.obs[k:k + L], actions=tau.actions[k:k + L],
                          rewards=tau.rewards[k:k + L], costs=tau.costs[k:k + L],
                          qpos=tau.qpos[k:k + L + 1], qvel=tau.qvel[k:k + L + 1],
                          seed=tau.seed, policy_version=tau.policy_version, start_step=k)

    started = time.perf_counter()
    alpha, samples = float(sac.alpha), cfg.upper.action_samples
    dev = trainer.device
    lead_sum = np.zeros(len(whole))  # sum of A_c over each clip's lead-in
    clip_sum = np.zeros(len(whole))
    with torch.no_grad():
        for i, (tau, k) in enumerate(zip(whole, skips)):
            obs = torch.as_tensor(tau.obs, device=dev)
            act = torch.as_tensor(tau.actions, device=dev)
            adv, _ = sac.cost_advantage(obs, act, samples)
            adv = adv.double().cpu().numpy()
            lead_sum[i], clip_sum[i] = adv[:k].sum(), adv[k:k + L].sum()
    advantage_seconds = time.perf_counter() - started

    estimates: dict[str, list[float]] = {"clip": [], "full": []}
    for b in range(args.pairs // per_iter):
        idx = range(b * per_iter, (b + 1) * per_iter)
        pairs = [TrajectoryPair(clip_of(whole[2 * i], skips[2 * i]),
                                clip_of(whole[2 * i + 1], skips[2 * i + 1]), b, f"lead-{b}-{i}")
                 for i in idx]
        labels = oracle.label(pairs, b)
        if any(lab.empty for lab in labels):
            parser.error("the oracle skipped a pair: use a teacher that answers every question")
        batch = pairs_to_batch(pairs, labels, L, dev)
        with torch.no_grad():
            _, parts = log_likelihood(batch, trainer.reward_model, trainer.cost_model,
                                      cfg.sac.gamma)
        fd = reinforce_weights(batch, parts).double().cpu().numpy()
        c = np.array([clip_sum[2 * i] + clip_sum[2 * i + 1] for i in idx])
        lead = np.array([lead_sum[2 * i] + lead_sum[2 * i + 1] for i in idx])
        # grad_F_lambda = -(1/N) sum_i fd_i * score_lambda_i, score_lambda = -(sum A_c) / alpha
        estimates["clip"].append(float((fd * c).sum() / (per_iter * alpha)))
        estimates["full"].append(float((fd * (c + lead)).sum() / (per_iter * alpha)))

    clip, full = np.array(estimates["clip"]), np.array(estimates["full"])
    diff = clip - full
    n = len(clip)
    truth = full.mean()  # the unbiased estimate's mean over all batches
    result = {
        "checkpoint": str(args.checkpoint), "env": cfg.env, "iteration": trainer.iteration,
        "lambda": float(sac.lam), "alpha": alpha, "pairs": args.pairs, "pairs_per_iter": per_iter,
        "batches": n, "clip_length": L, "clip_start_max": start_max,
        "lead_in_mean_steps": float(np.mean(skips)),
        "simulate_seconds": simulate_seconds, "advantage_seconds": advantage_seconds,
        "a_c_sum_sd": {"lead_in": float(lead_sum.std()), "clip": float(clip_sum.std())},
        "estimates": {name: {"mean": float(v.mean()), "sd_per_iter": float(v.std(ddof=1)),
                             "se_of_mean": float(v.std(ddof=1) / np.sqrt(n))}
                      for name, v in (("clip", clip), ("full", full))},
        "bias": {"mean": float(diff.mean()), "se": float(diff.std(ddof=1) / np.sqrt(n))},
        # per-iteration MSE against the full estimate's mean (its own noise in that mean is
        # 1/batches of its variance, left in)
        "mse_per_iter": {"clip": float(((clip - truth) ** 2).mean()),
                         "full": float(((full - truth) ** 2).mean())},
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result, indent=2))
    sd = result["estimates"]["clip"]["sd_per_iter"]
    print(f"lead_in_bias_over_sd={abs(result['bias']['mean']) / max(sd, 1e-12):.3f}")


if __name__ == "__main__":
    main()
