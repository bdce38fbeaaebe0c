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
- `lstd`: M ~ g W with W from least-squares TD on the replay buffer (`LinearSuccessor`);
- `first-step`: g(s,a) - E g(s,a') alone, the part of M - E M the model gives in closed form.
Reported per model and estimator: the cosine per point (mean ± standard error over the
points), the cosine of all points' vectors stacked, the relative error ||D_hat - D|| / ||D||
over all points with the rollouts' noise (from the two halves) taken out -- 1 is what
`lambda-only`, which drops these terms, scores -- and the noise ceiling: the cosine of two
independent halves of the rollouts. A perfect estimator's expected cosine with the full
rollout mean is sqrt(2c/(1+c)) for a half-split cosine c (Spearman-Brown), reported as
`perfect_*`. Writes docs/studies/successor-check/successor-check.json and .png; the last line is
`successor_rollout_cosine=<stacked cosine of the reward model, best estimator>`.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from cbrlhf_core.upper.successor import last_layer_gradient, last_layer_params

ROOT = Path(__file__).resolve().parents[1]
ESTIMATORS = ("checkpointed", "full", "next", "dueling", "lstd", "first-step")
LSTD_FEATURES = ("gradient", "gradient+hidden", "gradient+critic")


def cosine(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a * b).sum() / (a.norm() * b.norm()).clamp(min=1e-12))


def perfect(c: float) -> float:
    """The expected cosine of the truth with the whole rollout mean, from a half-split cosine."""
    c = max(c, 0.0)
    return float(np.sqrt(2 * c / (1 + c)))


class LinearSuccessor:
    """M(s, a) ~ phi(s, a) W, W by least-squares TD (LSTD-Q) on replay transitions, with the
    model's own last-layer gradient g as features (`features="gradient"`), or g beside the
    last hidden layer's features unscaled by the output's slope (`"gradient+hidden"`). With g
    among the features the first step (W = I) is representable, and the future is the best
    linear map of the features that TD's fixed point allows. A closed form: no step count,
    learning rate or initialisation to fit."""

    def __init__(self, model, actor, gamma: float,
                 obs: torch.Tensor, act: torch.Tensor, next_obs: torch.Tensor,
                 done: torch.Tensor, *,
                 features: str = "gradient", critic=None, next_actions: int = 8,
                 ridge: float = 1e-6,
                 chunk: int = 4096):
        if features not in LSTD_FEATURES:
            raise ValueError(f"features must be one of {LSTD_FEATURES}, got {features!r}")
        self.model, self.actor, self.features, self.critic = model, actor, features, critic
        dim = sum(p.numel() for p in last_layer_params(model))
        width = self._phi(obs[:1], act[:1]).shape[-1]
        a_mat = torch.zeros(width, width, dtype=torch.float64)
        b_mat = torch.zeros(width, dim, dtype=torch.float64)
        with torch.no_grad():
            for start in range(0, obs.shape[0], chunk):
                sl = slice(start, start + chunk)
                n = obs[sl].shape[0]
                phi = self._phi(obs[sl], act[sl]).double()
                g = last_layer_gradient(model, obs[sl], act[sl]).double()
                nxt = next_obs[sl].repeat(next_actions, 1)
                a2, _ = actor.sample(nxt)
                phi2 = self._phi(nxt, a2).double().view(next_actions, n, -1).mean(0)
                phi2 = phi2 * (1 - done[sl].double()).unsqueeze(-1)
                a_mat += phi.t() @ (phi - gamma * phi2)
                b_mat += phi.t() @ g
        # a ridge relative to the features' scale: dead ReLU units make A singular
        scale = float(torch.diagonal(a_mat).abs().mean())
        a_mat += ridge * scale * torch.eye(width, dtype=torch.float64)
        self.weight = torch.linalg.solve(a_mat, b_mat).float()

    def _phi(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        g = last_layer_gradient(self.model, obs, act)
        if self.features == "gradient":
            return g
        if self.features == "gradient+hidden":
            x = self.model.net.hidden(self.model.inputs(obs, act))  # (members, B, hidden)
        else:  # the SAC critics' last hidden features: they encode Q's dependence on the action
            x = self.critic.hidden(torch.cat([obs, act], dim=-1))
        x = x.permute(1, 0, 2).reshape(obs.shape[0], -1)
        return torch.cat([g, x, torch.ones_like(x[:, :1])], dim=-1)

    @torch.no_grad()
    def centred(self, obs: torch.Tensor, act: torch.Tensor, pi_actions: torch.Tensor) -> torch.Tensor:
        """M(s, a) - mean_k M(s, pi_actions[k]) per row: obs, act (B, .), pi_actions (K, B, .)."""
        k, n = pi_actions.shape[:2]
        phi_pi = self._phi(obs.repeat(k, 1), pi_actions.reshape(k * n, -1))
        diff = self._phi(obs, act) - phi_pi.view(k, n, -1).mean(0)
        return diff @ self.weight


def main() -> None:
    from cbrlhf_core.feedback import SyntheticOracle
    from cbrlhf_core.rollout import make_experiment_env
    from cbrlhf_core.trainer import Trainer
    from cbrlhf_core.upper.rollout_scores import rollout_score_differences
    from cbrlhf_core.upper.successor import SuccessorCritic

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
    parser.add_argument("--lstd-window", type=int, default=0,
                        help="`lstd` solves on the last N replay steps (0: the whole buffer)")
    parser.add_argument("--lstd-ridge", type=float, default=1e-6,
                        help="`lstd`'s ridge, relative to the features' mean square")
    parser.add_argument("--lstd-features", default="gradient",
                        choices=LSTD_FEATURES)
    parser.add_argument("--rollout-cache", type=Path, default=None,
                        help="keep the rollouts here and reuse them on the next call with the "
                             "same checkpoint, seed, points, rollouts and horizon")
    parser.add_argument("--out", type=Path,
                        default=ROOT / "docs/studies/successor-check/successor-check.json")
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
        elif est == "lstd":
            window = slice(max(0, buf.size - args.lstd_window) if args.lstd_window else 0,
                           buf.size)
            d = {k: buf.data[k][window] for k in ("obs", "act", "next_obs", "done")}
            critics[est] = {name: LinearSuccessor(m, actor, gamma, d["obs"], d["act"],
                                                  d["next_obs"], d["done"],
                                                  next_actions=max(args.next_actions, 8),
                                                  ridge=args.lstd_ridge,
                                                  features=args.lstd_features,
                                                  critic=trainer.sac.critic)
                            for name, m in models.items()}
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
    if "lstd" in estimators:
        result["lstd"] = {"features": args.lstd_features, "ridge": args.lstd_ridge,
                          "window": args.lstd_window}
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
