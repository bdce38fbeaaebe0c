"""The learning benchmark: every algorithm and its ground-truth upper bound on the `medium`
preset, several seeds, in-process runs of `cbrlhf train` (no Ray, no HTTP), and the report.

    python bench/learning.py [--envs HalfCheetah Swimmer --seeds 0 1 2
                              --algos sac-lag cb-rlhf safe-rlhf pebble --jobs 2
                              --out bench/results/learning-medium] [--report-only]

Each run has its own directory OUT/<env>-<algo>-s<seed> with metrics.jsonl and a checkpoint
after every outer iteration; an interrupted benchmark started again resumes each unfinished run
from its checkpoint and skips finished ones, so nothing done is redone. The metrics of finished
runs are kept in the repository (the checkpoints are not), so a fresh clone reports them and
runs only what is missing. Runs go in the order
given (envs, then seeds, then algorithms), so the first cells to finish are complete rows.

The report, docs/results/learning-medium.md (and .json beside it), is made from the run
directories alone: per (env, algo) the final GT reward return, GT cost return and violation
rate as mean ± std over seeds, every run listed, and the issue's targets checked cell by cell.
The last line printed is `learning_targets_met=<cells>/<cells with runs>`.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import machine  # bench/machine.py, beside this script
import numpy as np
from runs import write_report  # bench/runs.py

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from cbrlhf.results import seed_band  # noqa: E402
from cbrlhf.sweep import sweep_processors  # noqa: E402
from cbrlhf_core.reporting import algorithm_color, algorithm_name, clipped_band  # noqa: E402

PRESET = "medium"
REPORT = ROOT / "docs/results/learning-medium.md"
# targets for CB-RLHF against sac-lag (docs/studies/learning.md)
VIOLATION_TARGET, VIOLATION_SLACK, REWARD_FRACTION = 0.3, 0.15, 0.5


def run_dir(out: Path, env: str, algo: str, seed: int) -> Path:
    sys.path.insert(0, str(ROOT))
    from cbrlhf_core.config import run_name

    return out / run_name(env, algo, seed)


def history(path: Path) -> list[dict]:
    metrics = path / "metrics.jsonl"
    if not metrics.exists():
        return []
    return [json.loads(line) for line in metrics.read_text().splitlines() if line.strip()]


def iterations_of(env: str, algo: str, overrides: list[str]) -> int:
    sys.path.insert(0, str(ROOT))
    from cbrlhf_core.config import build_config

    return build_config(PRESET, env, algo, 0, overrides=overrides).iterations


def one_run(out: Path, env: str, algo: str, seed: int, overrides: list[str]) -> str:
    path = run_dir(out, env, algo, seed)
    done = history(path)
    if done and done[-1]["iteration"] >= iterations_of(env, algo, overrides):
        return f"{path.name}: finished before"
    if done and not (path / "checkpoint.pt").exists():  # a partial run without its checkpoint
        (path / "metrics.jsonl").unlink()  # (e.g. a fresh clone) starts over
    cmd = [str(ROOT / ".venv/bin/cbrlhf"), "train", "--env", env, "--algorithm", algo, "--preset",
           PRESET, "--seed", str(seed), "--out", str(path), "--set", "torch_threads=1"]
    for item in overrides:
        cmd += ["--set", item]
    if (path / "checkpoint.pt").exists():
        cmd.append("--resume")
    path.mkdir(parents=True, exist_ok=True)
    env_vars = {**os.environ, "OMP_NUM_THREADS": "1"}
    with open(path / "train.log", "a") as log:
        rc = subprocess.run(cmd, stdout=log, stderr=subprocess.STDOUT, env=env_vars).returncode
    return f"{path.name}: {'finished' if rc == 0 else f'failed (exit {rc}, see train.log)'}"


def sampled_eval(path: Path) -> dict | None:
    """The final policy of a finished run evaluated by sampling its actions, as the paper
    evaluates (eval_sampled/*), from its checkpoint; kept in OUT/<run>/eval_sampled.json."""
    kept = path / "eval_sampled.json"
    if kept.exists():
        return json.loads(kept.read_text())
    if not (path / "checkpoint.pt").exists():
        return None
    sys.path.insert(0, str(ROOT))
    from cbrlhf_core.feedback import SyntheticOracle
    from cbrlhf_core.trainer import Trainer

    trainer = Trainer.resume(path / "checkpoint.pt", SyntheticOracle())
    trainer.cfg.eval.sampled = True
    out = {k: v for k, v in trainer._evaluate(trainer.iteration).items()
           if k.startswith("eval_sampled/")}
    trainer.close()
    kept.write_text(json.dumps(out))
    return out


def final(h: list[dict]) -> dict | None:
    evaluated = [m for m in h if "eval/reward_return" in m]
    return evaluated[-1] if evaluated else None


CURVES = (("eval/reward_return", "GT reward return"), ("eval/cost_return", "GT cost return"),
          ("eval/violation_rate", "violation rate"), ("lagrange/lambda", "lambda"))


def finished(out: Path, env: str, algo: str, seed: int, overrides: list[str]) -> list[dict]:
    """The run's history if it ran to its last iteration, else []."""
    h = history(run_dir(out, env, algo, seed))
    return h if h and h[-1]["iteration"] >= iterations_of(env, algo, overrides) else []


def plot_curves(report_path: Path, out: Path, envs: list[str], algos: list[str], seeds: list[int],
                overrides: list[str]) -> Path:
    """One row per env: each metric over env steps, the mean over finished seeds with a band
    of one standard deviation (the cost on a log scale: the unconstrained runs reach 10^4)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(envs), len(CURVES), figsize=(4.2 * len(CURVES), 3.0 * len(envs)),
                             squeeze=False)
    for row, env in zip(axes, envs):
        for ax, (key, title) in zip(row, CURVES):
            for algo in algos:
                runs = [h for s in seeds if (h := finished(out, env, algo, s, overrides))]
                x, mean, std = seed_band(runs, "env_steps", key)
                if not len(x):
                    continue
                color = algorithm_color(algo)
                ax.plot(x, mean, marker="o", ms=3, color=color,
                        label=f"{algorithm_name(algo)} ({len(runs)})")
                ax.fill_between(x, *clipped_band(key, mean - std, mean + std),
                                alpha=0.15, color=color)
            ax.set_title(f"{env}: {title}", fontsize=10)
            ax.set_xlabel("env steps")
            if key == "eval/cost_return":
                ax.set_yscale("symlog", linthresh=1.0)
            ax.grid(alpha=0.3)
        for ax in row:
            if ax.get_legend_handles_labels()[0]:
                ax.legend(fontsize=7)
    fig.tight_layout()
    path = report_path.with_suffix(".png")
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def runs_processor(out: Path, report_path: Path) -> str:
    """The processor the runs ran on: as their sessions.log names it, else as the report
    recorded when it was first made from them (runs from before sessions.log), else unknown."""
    found = list(dict.fromkeys(cpu for d in sorted(out.glob("*-s*"))
                               for cpu in sweep_processors(d)))
    if found:
        return ", ".join(found)
    kept = report_path.with_suffix(".json")
    if kept.is_file():
        old = json.loads(kept.read_text())
        if cpu := old.get("ran_on") or old.get("machine", {}).get("cpu"):
            return cpu
    return f"{machine.describe()['cpu']} (this report's; the runs' was not recorded)"


def report(out: Path, envs: list[str], algos: list[str], seeds: list[int],
           overrides: list[str], report_path: Path = REPORT) -> int:
    cells, lines, met, judged = {}, [], 0, 0
    for env in envs:
        for algo in algos:
            runs = []
            for seed in seeds:
                last = final(finished(out, env, algo, seed, overrides))
                if last is not None:
                    if "eval_sampled/reward_return" not in last:  # runs from before it was logged
                        last = {**last, **(sampled_eval(run_dir(out, env, algo, seed)) or {})}
                    runs.append({"seed": seed, "reward": last["eval/reward_return"],
                                 "cost": last["eval/cost_return"],
                                 "violation": last["eval/violation_rate"],
                                 "lambda": last.get("lagrange/lambda", 0.0),
                                 "labels": last.get("labels/used", 0),
                                 "sampled_reward": last.get("eval_sampled/reward_return"),
                                 "sampled_cost": last.get("eval_sampled/cost_return"),
                                 "sampled_violation": last.get("eval_sampled/violation_rate"),
                                 "env_steps": last["env_steps"]})
            cells[(env, algo)] = runs
    processor = runs_processor(out, report_path)
    lines += ["# Learning on the `medium` preset", "",
              "Regenerated by `python bench/learning.py --report-only` from the run directories; "
              "every finished run is listed. Final evaluation of the deterministic policy (the "
              "mean action; runs made after it was added also log the sampled policy as "
              "`eval_sampled/*`): GT reward return, GT cost return and the share of evaluation "
              "episodes that violate (GT cost > 0).", "",
              f"Machine: {processor}. Overrides: "
              f"{', '.join(f'`{o}`' for o in overrides) or 'none'}.", "",
              "One run again: `cbrlhf train --preset medium --env ENV --algo ALGO --seed SEED "
              "--set torch_threads=1" + "".join(f" --set {o}" for o in overrides) + "` (each "
              "run's settings on today's defaults; `cbrlhf run` with the same flags gives the "
              "same numbers). It repeats a run bit for bit on the code and the kind of "
              "processor it ran on; another processor's BLAS kernels round differently.", ""]
    for env in envs:
        bound = cells.get((env, "sac-lag")) or []
        bound_reward = float(np.mean([r["reward"] for r in bound])) if bound else None
        bound_viol = float(np.mean([r["violation"] for r in bound])) if bound else None
        lines += [f"## {env}", "",
                  "| algorithm | runs | GT reward return | GT cost return | violation rate | "
                  "reward / sac-lag's |", "| --- | --- | --- | --- | --- | --- |"]
        for algo in algos:
            runs = cells[(env, algo)]
            if not runs:
                lines.append(f"| {algo} | 0 | – | – | – | – |")
                continue
            rew = np.array([r["reward"] for r in runs])
            cost = np.array([r["cost"] for r in runs])
            viol = np.array([r["violation"] for r in runs])
            frac = (f"{rew.mean() / bound_reward:.2f}" if bound_reward not in (None, 0.0)
                    else "–")
            lines.append(f"| {algo} | {len(runs)} | {rew.mean():.0f} ± {rew.std():.0f} | "
                         f"{cost.mean():.1f} ± {cost.std():.1f} | {viol.mean():.2f} ± "
                         f"{viol.std():.2f} | {frac} |")
        cb = cells.get((env, "cb-rlhf")) or []
        if cb and bound and (len(cb) < len(seeds) or len(bound) < len(seeds)):
            lines += ["", f"CB-RLHF against the targets: not judged yet ({len(cb)} of "
                          f"{len(seeds)} CB-RLHF runs and {len(bound)} of {len(seeds)} sac-lag "
                          f"runs finished)."]
        elif cb and bound:
            judged += 1
            viol = float(np.mean([r["violation"] for r in cb]))
            reward = float(np.mean([r["reward"] for r in cb]))
            limit = (VIOLATION_TARGET if bound_viol <= VIOLATION_TARGET
                     else bound_viol + VIOLATION_SLACK)
            viol_ok = viol <= limit
            reward_ok = bound_reward > 0 and reward >= REWARD_FRACTION * bound_reward
            met += int(viol_ok and reward_ok)
            lines += ["", f"CB-RLHF against the targets: violation rate {viol:.2f} "
                          f"(target ≤ {limit:.2f}: {'met' if viol_ok else 'not met'}); "
                          f"GT reward {reward:.0f} against 50 % of sac-lag's "
                          f"{REWARD_FRACTION * bound_reward:.0f} "
                          f"({'met' if reward_ok else 'not met'})."]
        sampled = [(algo, [r for r in cells[(env, algo)] if r["sampled_reward"] is not None])
                   for algo in algos]
        if any(runs for _, runs in sampled):
            lines += ["", "The same final policies evaluated by sampling their actions (the "
                          "paper's evaluation):", "",
                      "| algorithm | runs | GT reward return | GT cost return | violation rate |",
                      "| --- | --- | --- | --- | --- |"]
            for algo, runs in sampled:
                if runs:
                    rew, cost, viol = (np.array([r[f"sampled_{k}"] for r in runs])
                                       for k in ("reward", "cost", "violation"))
                    lines.append(f"| {algo} | {len(runs)} | {rew.mean():.0f} ± {rew.std():.0f} | "
                                 f"{cost.mean():.1f} ± {cost.std():.1f} | {viol.mean():.2f} ± "
                                 f"{viol.std():.2f} |")
        lines += ["", "Every run (final evaluation; deterministic, then sampled):", "",
                  "| algorithm | seed | GT reward | GT cost | violation | lambda | labels | "
                  "sampled: reward / cost / violation |",
                  "| --- | --- | --- | --- | --- | --- | --- | --- |"]
        for algo in algos:
            for r in cells[(env, algo)]:
                extra = ("–" if r["sampled_reward"] is None else
                         f"{r['sampled_reward']:.0f} / {r['sampled_cost']:.1f} / "
                         f"{r['sampled_violation']:.2f}")
                lines.append(f"| {algo} | {r['seed']} | {r['reward']:.0f} | {r['cost']:.1f} | "
                             f"{r['violation']:.2f} | {r['lambda']:.2f} | {r['labels']} | "
                             f"{extra} |")
        lines.append("")
    report_path.parent.mkdir(parents=True, exist_ok=True)
    lines += [f"![learning curves, mean ± std over seeds]({report_path.with_suffix('.png').name})",
              ""]
    plot_curves(report_path, out, envs, algos, seeds, overrides)
    write_report(report_path, "\n".join(lines) + "\n")
    report_path.with_suffix(".json").write_text(json.dumps(
        {"machine": machine.describe(), "ran_on": processor, "overrides": overrides,
         "cells": {f"{e}/{a}": r for (e, a), r in cells.items()}}, indent=1))
    print(f"report: {report_path}")
    print(f"learning_targets_met={met}/{judged}")
    return met


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--envs", nargs="+", default=["HalfCheetah", "Swimmer"])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--algos", nargs="+",
                        default=["sac-lag", "cb-rlhf", "safe-rlhf", "pebble"])
    parser.add_argument("--jobs", type=int, default=2, help="runs at a time (one core each)")
    parser.add_argument("--set", dest="overrides", action="append", default=[],
                        help="a setting for every run, key=value (repeatable)")
    parser.add_argument("--out", type=Path, default=ROOT / "bench/results/learning-medium",
                        help="run directories; their metrics.jsonl are kept in the repository, "
                             "their checkpoints are not")
    parser.add_argument("--report", type=Path, default=REPORT,
                        help="where the report goes (.md, with .json and .png beside it)")
    parser.add_argument("--report-only", action="store_true")
    args = parser.parse_args()
    # its runs were made on Algorithm 1's dual ascent, the default lower level until
    # docs/results/lower-level-tuning.md chose another; a --set of the kind still wins
    args.overrides = ["lagrange.kind=dual-ascent", *args.overrides]
    if not args.report_only:
        cells = [(env, algo, seed) for env in args.envs for seed in args.seeds
                 for algo in args.algos]
        print(f"{len(cells)} runs, {args.jobs} at a time, in {args.out}", flush=True)
        # each run is a subprocess of its own; the pool only bounds how many run at once
        with ThreadPoolExecutor(max_workers=args.jobs) as pool:
            for i, line in enumerate(pool.map(
                    lambda c: one_run(args.out, *c, args.overrides), cells), 1):
                print(f"[{i}/{len(cells)}] {line}", flush=True)
    report(args.out, args.envs, args.algos, args.seeds, args.overrides, args.report)


if __name__ == "__main__":
    main()
