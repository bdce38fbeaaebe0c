"""PEBBLE before and after its ensemble fit, on HalfCheetah at the `medium` budget.

    python bench/pebble_ensemble.py [--seeds 0 1 2]

Reads the run directories that `bench/learning.py` leaves (no runs are started here):
- before: bench/results/learning-medium/HalfCheetah-pebble-s<seed> -- the ensemble trained
  through its mean, 4x candidates, no critic reset (the code of the learning benchmark);
- bench/results/pebble-ensemble/mean-fit -- the same settings on today's code
  (`reward_model.ensemble_fit=mean feedback.candidates_factor=4
  reset_critic_after_unsupervised=false`), which also logs the query diagnostics;
- bench/results/pebble-ensemble/members-fit -- the fix alone: each member on its own
  minibatches, otherwise as mean-fit;
- bench/results/pebble-ensemble/bpref -- today's defaults: the fix plus B-Pref's schedule
  (10x candidates, critics reset after pre-training, first query uniform).
Commands that make them: `python bench/learning.py --envs HalfCheetah --algos pebble --out
bench/results/pebble-ensemble/<variant> --set ...` with the settings above.

From each final checkpoint it also draws 500 fresh candidate pairs of the run's own replay
buffer and measures how the members' disagreement ranks the final reward model's errors
(cbrlhf_core.queries.ranking_diagnostics). Writes docs/results/pebble-ensemble.md.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
VARIANTS = {
    "before": ROOT / "bench/results/learning-medium",
    "mean-fit": ROOT / "bench/results/pebble-ensemble/mean-fit",
    "members-fit": ROOT / "bench/results/pebble-ensemble/members-fit",
    "bpref": ROOT / "bench/results/pebble-ensemble/bpref",
}
ITERATIONS = 12


def final(path: Path) -> dict | None:
    f = path / "metrics.jsonl"
    if not f.is_file():
        return None
    lines = [json.loads(x) for x in f.read_text().splitlines() if x.strip()]
    if not lines or lines[-1]["iteration"] < ITERATIONS:
        return None
    sampled = path / "eval_sampled.json"  # runs from before sampled evaluation was logged
    if "eval_sampled/reward_return" not in lines[-1] and sampled.is_file():
        return {**lines[-1], **json.loads(sampled.read_text())}
    return lines[-1]


def checkpoint_diagnostics(path: Path, seed: int) -> dict | None:
    """The query diagnostics of the final reward model on 500 fresh candidates."""
    ckpt = path / "checkpoint.pt"
    if not ckpt.is_file():
        return None
    from cbrlhf_core.feedback import SyntheticOracle
    from cbrlhf_core.feedback.base import Label
    from cbrlhf_core.queries import (
        _pair_up,
        pairs_to_batch,
        query_scores,
        ranking_diagnostics,
    )
    from cbrlhf_core.trainer import Trainer

    trainer = Trainer.resume(ckpt, SyntheticOracle())
    fb = trainer.cfg.feedback
    rng = np.random.default_rng(10_000 + seed)
    cands = _pair_up(trainer.buffer.segments(1000, fb.clip_length, rng, trainer.cfg.env), 99)
    batch = pairs_to_batch(cands, [Label(p.pair_key, None, None, None, -1) for p in cands],
                           fb.clip_length, trainer.device)
    model = trainer.reward_model
    with torch.no_grad():
        j0 = (model.members(batch.obs0, batch.act0) * batch.step0).sum(-1)
        j1 = (model.members(batch.obs1, batch.act1) * batch.step1).sum(-1)
        p1 = torch.sigmoid(j1 - j0)
    truth = torch.tensor([float(c.tau1.rewards.sum() > c.tau0.rewards.sum()) for c in cands])
    score = query_scores(p1, "disagreement")
    top = torch.argsort(score, descending=True)[:fb.pairs_per_iter].tolist()
    out = ranking_diagnostics(score, p1, truth, top)
    out["accuracy"] = float(((p1.mean(0) > 0.5).float() == truth).float().mean())
    out["member_spread"] = float(score.mean())
    trainer.close()
    return out


def mean_std(values: list[float]) -> str:
    if not values:
        return "–"
    return f"{np.mean(values):.0f} ± {np.std(values):.0f}" if abs(np.mean(values)) >= 10 else \
        f"{np.mean(values):.2f} ± {np.std(values):.2f}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--out", type=Path, default=ROOT / "docs/results/pebble-ensemble.md")
    args = parser.parse_args()
    rows, per_run = [], []
    summary: dict = {}
    for variant, base in VARIANTS.items():
        finals, diags = {}, {}
        for seed in args.seeds:
            run = base / f"HalfCheetah-pebble-s{seed}"
            m = final(run)
            if m is None:
                continue
            finals[seed] = m
            diags[seed] = checkpoint_diagnostics(run, seed)
            logged = [x.get("diag/query_score_error_rank_corr") for x in
                      (json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines())]
            logged = [v for v in logged if v is not None]
            d = diags[seed] or {}
            per_run.append(
                f"| {variant} | {seed} | {m['eval/reward_return']:.0f} | {m['eval/cost_return']:.0f} | "
                f"{m['eval/violation_rate']:.2f} | {m.get('eval_sampled/reward_return', float('nan')):.0f} / "
                f"{m.get('eval_sampled/violation_rate', float('nan')):.2f} | "
                + (f"{np.mean(logged):.3f}" if logged else "–") + " | "
                + (f"{d['diag/query_score_error_rank_corr']:.3f} | "
                   f"{d['diag/query_score_error_rank_corr_given_margin']:.3f} | "
                   f"{d['diag/query_error_selected']:.3f} / {d['diag/query_error_candidates']:.3f} | "
                   f"{d['accuracy']:.3f}" if d else "– | – | – | –") + " |")
        if not finals:
            rows.append(f"| {variant} | 0 | – | – | – | – | – |")
            continue
        def col(key, finals=finals):
            return [m[key] for m in finals.values() if key in m]

        def dcol(key, diags=diags):
            return [d[key] for d in diags.values() if d]

        summary[variant] = {"seeds": sorted(finals), "reward": col("eval/reward_return"),
                            "violation": col("eval/violation_rate"),
                            "partial": dcol("diag/query_score_error_rank_corr_given_margin")}
        rows.append(f"| {variant} | {len(finals)} | {mean_std(col('eval/reward_return'))} | "
                    f"{mean_std(col('eval/cost_return'))} | {mean_std(col('eval/violation_rate'))} | "
                    f"{mean_std(dcol('diag/query_score_error_rank_corr_given_margin'))} | "
                    f"{mean_std(dcol('accuracy'))} |")
    text = [
        "# PEBBLE's reward ensemble: fitted through its mean, or member by member",
        "",
        "HalfCheetah, `medium` preset (60k env steps, 12 outer iterations, 50 pairs each, 600 "
        "labels), rational teacher, seeds " + ", ".join(map(str, args.seeds)) + ". Made by "
        "`python bench/pebble_ensemble.py` from the runs it names (its docstring has the "
        "commands). Final evaluation of the deterministic policy over 10 episodes; PEBBLE "
        "learns no cost, so every variant violates.",
        "",
        "| variant | seeds | GT reward | GT cost | violation | partial rank corr. (final model) | "
        "held-out accuracy (final model) |",
        "| --- | --- | --- | --- | --- | --- | --- |",
        *rows,
        "",
        "Variants: **before** the learning benchmark's runs (ensemble through its mean, 4x "
        "candidates, no critic reset); **mean-fit** the same on today's code; **members-fit** "
        "each member on its own minibatches (the fix alone); **bpref** the fix plus B-Pref's "
        "schedule, today's default.",
        "",
        "Query diagnostics: on 500 fresh candidate pairs of each run's replay buffer, the final "
        "reward ensemble's disagreement (std of the members' P(tau1 > tau0)) against the "
        "ensemble mean's error |P - y*| (y* the rational answer). The plain rank correlation "
        "is near 1 for every variant: both grow as the mean preference nears 0.5. The partial "
        "one, given that margin, asks whether disagreement says more than the mean does; "
        "'selected / candidates' is the mean error of the 50 most disagreed pairs against all.",
        "",
        "What the figures say, and where they disagree with the paper (which reports a "
        "violation rate of 0.06 for PEBBLE on HalfCheetah): docs/studies/learning.md, \"PEBBLE's "
        "ensemble fit\".",
        "",
        "| variant | seed | GT reward | GT cost | violation | sampled: reward / violation | "
        "rank corr. logged during training (mean) | rank corr. (final) | partial | "
        "error selected / candidates | accuracy |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
        *per_run,
        "",
    ]
    args.out.write_text("\n".join(text))
    args.out.with_suffix(".json").write_text(json.dumps(summary, indent=1) + "\n")
    print("\n".join(rows))
    print(f"report: {args.out}")


if __name__ == "__main__":
    main()
