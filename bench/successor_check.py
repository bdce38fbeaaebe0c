"""Learned score terms against counterfactual rollouts, on MuJoCo.

    python bench/successor_check.py CHECKPOINT [--points 32 --rollouts 128 --horizon 300]
        [--estimators checkpointed,full,next,first-step --refit 10000]

CHECKPOINT: a run trained with `--set upper.score_estimator=successor` (e.g. HalfCheetah,
`medium` preset, seed 100, stopped half way). At `--points` (s, a) of its recent replay
buffer, the rollout estimate of M(s,a) - E_{a'} M(s,a') for each learned model's last layer
(`rollout_score_differences`: `--rollouts` pairs of common-random-number rollouts of
`--horizon` steps from the stored MuJoCo state) is compared with these estimators:
- `checkpointed`: the run's successor critic as the next iteration would use it (fitted to the
  model before the last upper update);
- `full`, `next`, `dueling`: a fresh successor critic of that head (upper.successor_head) fitted by
  `--refit` TD steps on the replay buffer to the current model;
- `first-step`: g(s,a) - E g(s,a') alone, the part of M - E M the model gives in closed form.
Reported per model and estimator: the cosine per point (mean ± standard error over the
points), the cosine of all points' vectors stacked, the relative error ||D_hat - D|| / ||D||
over all points with the rollouts' noise (from the two halves) taken out -- 1 is what
`lambda-only`, which drops these terms, scores -- and the noise ceiling: the cosine of two
independent halves of the rollouts. A perfect estimator's expected cosine with the full
rollout mean is sqrt(2c/(1+c)) for a half-split cosine c (Spearman-Brown), reported as
`perfect_*`. Writes docs/results/successor-check.json and .png; the last line is
`successor_rollout_cosine=<stacked cosine of the reward model, best estimator>`.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
ESTIMATORS = ("checkpointed", "full", "next", "dueling", "first-step")


def cosine(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a * b).sum() / (a.norm() * b.norm()).clamp(min=1e-12))


def perfect(c: float) -> float:
    """The expected cosine of the truth with the whole rollout mean, from a half-split cosine."""
    c = max(c, 0.0)
    return float(np.sqrt(2 * c / (1 + c)))


def main() -> None:
    from cbrlhf_core.feedback import SyntheticOracle
    from cbrlhf_core.rollout import make_experiment_env
    from cbrlhf_core.trainer import Trainer
    from cbrlhf_core.upper.rollout_scores import rollout_score_differences
    from cbrlhf_core.upper.successor import SuccessorCritic, last_layer_gradient

    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("checkpoint", type=Path)
    parser.add_argument("--points", type=int, default=32)
    parser.add_argument("--rollouts", type=int, default=128)
    parser.add_argument("--horizon", type=int, default=300)
    parser.add_argument("--action-samples", type=int, default=256)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--estimators", default=",".join(ESTIMATORS))
    parser.add_argument("--refit", type=int, default=10_000,
                        help="TD steps for the fresh critics (`full`, `next`, `dueling`)")
    parser.add_argument("--fit-seed", type=int, default=None,
                        help="seed of the fresh critics' initialisation and minibatches (default: "
                             "the checkpoint's stream); another seed measures the fit-to-fit spread")
    parser.add_argument("--next-actions", type=int, default=1,
                        help="the fresh critics' TD targets average over this many next actions")
    parser.add_argument("--rollout-cache", type=Path, default=None,
                        help="keep the rollouts here and reuse them on the next call with the "
                             "same checkpoint, seed, points, rollouts and horizon")
    parser.add_argument("--out", type=Path, default=ROOT / "docs/results/successor-check.json")
    args = parser.parse_args()
    if args.rollouts < 4 or args.rollouts % 2:
        parser.error("--rollouts must be an even number of at least 4 (halves give the ceiling)")
    estimators = args.estimators.split(",")
    if unknown := set(estimators) - set(ESTIMATORS):
        parser.error(f"unknown estimators {sorted(unknown)}; choose from {', '.join(ESTIMATORS)}")

    torch.set_num_threads(1)  # one core, as the trainer runs
    trainer = Trainer.resume(args.checkpoint, SyntheticOracle())
    if not trainer.successors:
        parser.error(f"{args.checkpoint} was not trained with upper.score_estimator=successor")
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    if args.fit_seed is not None:
        torch.manual_seed(args.fit_seed)
        trainer.buffer.generator.manual_seed(args.fit_seed)
    buf, up, gamma = trainer.buffer, trainer.cfg.upper, trainer.cfg.sac.gamma
    actor = trainer.sac.actor
    models = {name: c.model for name, c in trainer.successors.items()}
    critics: dict[str, dict] = {}
    started = time.perf_counter()
    for est in estimators:
        if est == "checkpointed":
            critics[est] = dict(trainer.successors)
        elif est in ("full", "next", "dueling"):
            critics[est] = {name: SuccessorCritic(m, actor, gamma, up.successor_hidden,
                                                  up.successor_lr, trainer.cfg.sac.tau,
                                                  trainer.device, head=est,
                                                  next_actions=args.next_actions)
                            for name, m in models.items()}
            for step in range(args.refit):
                batch = buf.sample(trainer.cfg.sac.batch_size)
                for critic in critics[est].values():
                    critic.update(batch)
                if (step + 1) % 2000 == 0:
                    print(f"{est}: {step + 1}/{args.refit} TD steps", flush=True)
    fit_seconds = time.perf_counter() - started

    recent = np.arange(max(0, buf.size - 5000), buf.size)
    points = rng.choice(recent, size=args.points, replace=False)
    envs = [make_experiment_env(trainer.cfg) for _ in range(args.rollouts)]
    for i, env in enumerate(envs):
        env.reset(seed=args.seed * 1000 + i)
    names = list(models)
    # the rollouts depend only on the checkpoint, the points and the rollout settings: a cache
    # lets other estimators be compared against the same ones without simulating again
    cache = args.rollout_cache
    cache_key = [str(args.checkpoint.resolve()), args.seed, args.points, args.rollouts,
                 args.horizon]
    cached: list = []
    if cache is not None and cache.is_file():
        saved = torch.load(cache)
        if saved["key"] == cache_key:
            cached = saved["diffs"]
    learned = {est: {n: [] for n in names} for est in estimators}
    rolled, first, second, se = ({n: [] for n in names} for _ in range(4))
    half = args.rollouts // 2
    started = time.perf_counter()
    for k, idx in enumerate(points):
        obs, act = buf.data["obs"][idx:idx + 1], buf.data["act"][idx:idx + 1]
        qpos, qvel = buf.data["qpos"][idx].cpu().numpy(), buf.data["qvel"][idx].cpu().numpy()
        if k < len(cached):
            diffs = cached[k]
        else:
            diffs = rollout_score_differences(envs, actor, [models[n] for n in names], qpos,
                                              qvel, act, gamma=gamma, horizon=args.horizon,
                                              seed=args.seed * 7919 + k)
            cached.append([d.cpu() for d in diffs])
            if cache is not None:
                torch.save({"key": cache_key, "diffs": cached}, cache)
        with torch.no_grad():
            many = obs.expand(args.action_samples, -1)
            # seeded per point: the same E_{a'} samples whichever estimators were fitted first
            a_pi, _ = actor.sample(many, generator=torch.Generator().manual_seed(
                args.seed * 104729 + k))
        for n, d in zip(names, diffs):
            d = d.cpu()
            rolled[n].append(d.mean(0))
            first[n].append(d[:half].mean(0))
            second[n].append(d[half:].mean(0))
            se[n].append(float(d.std(0).norm() / np.sqrt(args.rollouts)
                               / d.mean(0).norm().clamp(min=1e-12)))
            for est in estimators:
                with torch.no_grad():
                    if est == "first-step":
                        g = last_layer_gradient(models[n], obs, act)[0]
                        value = g - last_layer_gradient(models[n], many, a_pi).mean(0)
                    else:
                        critic = critics[est][n]
                        value = critic.centred(obs, act, a_pi.unsqueeze(1))[0]
                learned[est][n].append(value.cpu())
        print(f"point {k + 1}/{args.points}: " + ", ".join(
            f"{est}/{n} {cosine(learned[est][n][-1], rolled[n][-1]):.2f}"
            for est in estimators for n in names), flush=True)
    result: dict = {"checkpoint": str(args.checkpoint), "env": trainer.cfg.env,
                    "iteration": trainer.iteration, "points": args.points,
                    "rollouts": args.rollouts, "horizon": args.horizon, "refit": args.refit,
                    "fit_seed": args.fit_seed, "next_actions": args.next_actions,
                    "tail_weight": gamma**args.horizon, "fit_seconds": fit_seconds,
                    "rollout_seconds": time.perf_counter() - started, "models": {}}
    for n in names:
        halves = [cosine(a, b) for a, b in zip(first[n], second[n])]
        stacked_ceiling = cosine(torch.stack(first[n]), torch.stack(second[n]))
        entry = {"noise_ceiling_per_point_mean": float(np.mean(halves)),
                 "noise_ceiling_stacked": stacked_ceiling,
                 "perfect_per_point": float(np.mean([perfect(c) for c in halves])),
                 "perfect_stacked": perfect(stacked_ceiling),
                 "rollout_relative_se_mean": float(np.mean(se[n])),
                 "dim": int(rolled[n][0].numel()), "estimators": {}}
        X, X1, X2 = (torch.stack(v[n]) for v in (rolled, first, second))
        noise = float(((X1 - X2) ** 2).sum() / 4)  # E||X - D||^2 of the whole mean
        signal = float((X ** 2).sum()) - noise  # ||D||^2
        entry["signal_share"] = signal / float((X ** 2).sum())
        for est in estimators:
            per_point = [cosine(a, b) for a, b in zip(learned[est][n], rolled[n])]
            D_hat = torch.stack(learned[est][n])
            entry["estimators"][est] = {
                # ||D_hat - D|| / ||D|| with the rollouts' noise taken out; 1 = dropping them
                "relative_error": float(np.sqrt(max(
                    float(((D_hat - X) ** 2).sum()) - noise, 0.0) / signal)),
                "cosine_per_point_mean": float(np.mean(per_point)),
                "cosine_per_point_se": float(np.std(per_point, ddof=1) / np.sqrt(len(per_point))),
                "cosine_stacked": cosine(torch.stack(learned[est][n]), torch.stack(rolled[n])),
                "norm_ratio_to_rollout": float(torch.stack(learned[est][n]).norm()
                                               / torch.stack(rolled[n]).norm()),
                "per_point": per_point}
        result["models"][n] = entry
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1) + "\n")
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, axes = plt.subplots(1, len(names), figsize=(5 * len(names), 3.5), squeeze=False)
        for ax, n in zip(axes[0], names):
            m = result["models"][n]
            for est, e in m["estimators"].items():
                ax.plot(range(1, args.points + 1), sorted(e["per_point"]), "o-", ms=3,
                        label=f"{est}: stacked {e['cosine_stacked']:.2f}")
            ax.axhline(m["perfect_per_point"], color="grey", ls=":", lw=1,
                       label=f"perfect M, per point ({m['perfect_per_point']:.2f})")
            ax.axhline(0.8, color="k", lw=0.8)
            ax.set_xlabel("point (sorted)")
            ax.set_ylabel("cosine with the rollout estimate")
            ax.set_title(f"{result['env']} {n} model: M - E M vs {args.rollouts} rollouts",
                         fontsize=9)
            ax.legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(args.out.with_suffix(".png"), dpi=120)
    except ImportError:
        pass
    best = 0.0
    for n, m in result["models"].items():
        print(f"{n}: noise ceiling per point {m['noise_ceiling_per_point_mean']:.3f} "
              f"(stacked {m['noise_ceiling_stacked']:.3f}); a perfect M would score "
              f"{m['perfect_per_point']:.3f} per point, {m['perfect_stacked']:.3f} stacked")
        for est, e in m["estimators"].items():
            print(f"  {est}: per point {e['cosine_per_point_mean']:.3f} ± "
                  f"{e['cosine_per_point_se']:.3f}, stacked {e['cosine_stacked']:.3f}, "
                  f"norm ratio {e['norm_ratio_to_rollout']:.2f}, "
                  f"relative error {e['relative_error']:.3f} (dropping the terms: 1)")
            if n == "reward":
                best = max(best, e["cosine_stacked"])
    print(f"successor_rollout_cosine={best:.3f}")


if __name__ == "__main__":
    main()
