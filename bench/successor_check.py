"""The learned successor-gradient critic against counterfactual rollouts, on MuJoCo.

    python bench/successor_check.py CHECKPOINT [--points 24 --rollouts 64 --horizon 300]

CHECKPOINT: a run trained with `--set upper.score_estimator=successor` (e.g. HalfCheetah,
`medium` preset, seed 100, stopped half way). From `--points` (s, a) of its recent replay
buffer, it compares the learned M(s,a) - E_{a'} M(s,a') of each learned model's last layer
(cbrlhf_core.upper.successor) with the rollout estimate from the stored MuJoCo state
(`rollout_score_differences`, `--rollouts` pairs of common-random-number rollouts of
`--horizon` steps). Reported per model: the cosine per point (mean ± standard error over the
points), the cosine of all points' vectors stacked, and the noise ceiling -- the cosine of
two independent halves of the rollouts, which is what a perfect M could reach against this
many rollouts. Writes docs/results/successor-check.json and .png; the last line is
`successor_rollout_cosine=<stacked cosine of the reward model>`.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]


def cosine(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a * b).sum() / (a.norm() * b.norm()).clamp(min=1e-12))


def main() -> None:
    from cbrlhf_core.feedback import SyntheticOracle
    from cbrlhf_core.rollout import make_experiment_env
    from cbrlhf_core.trainer import Trainer
    from cbrlhf_core.upper.rollout_scores import rollout_score_differences

    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("checkpoint", type=Path)
    parser.add_argument("--points", type=int, default=24)
    parser.add_argument("--rollouts", type=int, default=64)
    parser.add_argument("--horizon", type=int, default=300)
    parser.add_argument("--action-samples", type=int, default=256)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--refit", type=int, default=0,
                        help="TD steps on the replay buffer before comparing: the checkpoint's "
                             "critic was fitted to the model before the last upper update, "
                             "so 0 measures it as the next iteration finds it, N>0 what it "
                             "can represent for the current model")
    parser.add_argument("--out", type=Path, default=ROOT / "docs/results/successor-check.json")
    args = parser.parse_args()
    if args.rollouts < 4 or args.rollouts % 2:
        parser.error("--rollouts must be an even number of at least 4 (halves give the ceiling)")

    trainer = Trainer.resume(args.checkpoint, SyntheticOracle())
    if not trainer.successors:
        parser.error(f"{args.checkpoint} was not trained with upper.score_estimator=successor")
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    buf = trainer.buffer
    recent = np.arange(max(0, buf.size - 5000), buf.size)
    points = rng.choice(recent, size=args.points, replace=False)
    envs = [make_experiment_env(trainer.cfg) for _ in range(args.rollouts)]
    for i, env in enumerate(envs):
        env.reset(seed=args.seed * 1000 + i)
    gamma = trainer.cfg.sac.gamma
    for _ in range(args.refit):
        batch = buf.sample(trainer.cfg.sac.batch_size)
        for critic in trainer.successors.values():
            critic.update(batch)
    result: dict = {"checkpoint": str(args.checkpoint), "env": trainer.cfg.env,
                    "iteration": trainer.iteration, "points": args.points,
                    "rollouts": args.rollouts, "horizon": args.horizon, "refit": args.refit,
                    "tail_weight": gamma**args.horizon, "models": {}}
    started = time.perf_counter()
    for name, critic in trainer.successors.items():
        model = critic.model
        learned, rolled, halves, se, first, second = [], [], [], [], [], []
        for k, idx in enumerate(points):
            obs = buf.data["obs"][idx:idx + 1]
            act = buf.data["act"][idx:idx + 1]
            qpos = buf.data["qpos"][idx].cpu().numpy()
            qvel = buf.data["qvel"][idx].cpu().numpy()
            with torch.no_grad():
                m_sa = critic.value(obs, act)
                a_pi, _ = trainer.sac.actor.sample(obs.expand(args.action_samples, -1))
                m_pi = critic.value(obs.expand(args.action_samples, -1), a_pi).mean(0)
            learned.append((m_sa[0] - m_pi).cpu())
            d = rollout_score_differences(envs, trainer.sac.actor, [model], qpos, qvel, act,
                                          gamma=gamma, horizon=args.horizon,
                                          seed=args.seed * 7919 + k)[0].cpu()
            rolled.append(d.mean(0))
            half = args.rollouts // 2
            halves.append(cosine(d[:half].mean(0), d[half:].mean(0)))
            first.append(d[:half].mean(0))
            second.append(d[half:].mean(0))
            se.append(float(d.std(0).norm() / np.sqrt(args.rollouts) / d.mean(0).norm().clamp(min=1e-12)))
            print(f"{name} point {k + 1}/{args.points}: cosine {cosine(learned[-1], rolled[-1]):.3f} "
                  f"(halves {halves[-1]:.3f})", flush=True)
        per_point = [cosine(a, b) for a, b in zip(learned, rolled)]
        result["models"][name] = {
            "cosine_per_point_mean": float(np.mean(per_point)),
            "cosine_per_point_se": float(np.std(per_point, ddof=1) / np.sqrt(len(per_point))),
            "cosine_stacked": cosine(torch.stack(learned), torch.stack(rolled)),
            "noise_ceiling_per_point_mean": float(np.mean(halves)),
            "noise_ceiling_stacked": cosine(torch.stack(first), torch.stack(second)),
            "rollout_relative_se_mean": float(np.mean(se)),
            "norm_ratio_learned_to_rollout": float(torch.stack(learned).norm()
                                                   / torch.stack(rolled).norm()),
            "per_point": per_point,
            "dim": int(learned[0].numel()),
        }
    result["seconds"] = time.perf_counter() - started
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1) + "\n")
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(6, 3.5))
        for name, m in result["models"].items():
            ax.plot(range(1, args.points + 1), sorted(m["per_point"]), "o-", ms=3,
                    label=f"{name}: stacked {m['cosine_stacked']:.2f}")
            ax.axhline(m["noise_ceiling_per_point_mean"], ls=":", lw=1)
        ax.axhline(0.8, color="k", lw=0.8)
        ax.set_xlabel("point (sorted)")
        ax.set_ylabel("cosine, learned vs rollouts")
        ax.set_title(f"{result['env']}: learned M - E M against {args.rollouts} rollouts")
        ax.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(args.out.with_suffix(".png"), dpi=120)
    except ImportError:
        pass
    for name, m in result["models"].items():
        print(f"{name}: per point {m['cosine_per_point_mean']:.3f} ± {m['cosine_per_point_se']:.3f}, "
              f"stacked {m['cosine_stacked']:.3f}, noise ceiling {m['noise_ceiling_per_point_mean']:.3f} "
              f"(stacked {m['noise_ceiling_stacked']:.3f})")
    print(f"successor_rollout_cosine={result['models']['reward']['cosine_stacked']:.3f}")


if __name__ == "__main__":
    main()
