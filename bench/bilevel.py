"""What the bi-level terms add: CB-RLHF against its ablation `upper.bilevel=false` (Safe RLHF's
losses on CB-RLHF's current-policy queries), Safe RLHF, and PARL with and without its terms,
at the `medium` preset on HalfCheetah and Swimmer; the bound on the path through lambda*
measured on tuning seeds; the counterfactual rollout estimator on the Ray workers.

    python bench/bilevel.py [--jobs 2]             # every phase in turn (make bench-bilevel)
    python bench/bilevel.py --bound [--jobs 2]     # tuning seeds 100-102: chooses the bound
    python bench/bilevel.py --ablation [--jobs 2]  # the ablation, seeds 0-4
    python bench/bilevel.py --rollout              # the rollout estimator on Ray, HalfCheetah
    python bench/bilevel.py --report-only

The bound is chosen by a rule fixed before its runs (BOUND_MARGIN): the ablation and the
rollout runs wait until that choice is the default. Every run is a resumable `cbrlhf train`
(bench/runs.py) into bench/results/bilevel/<row>/<env>-<algorithm>-s<seed>; the rollout runs
are `cbrlhf run` on a local Ray with the rollout workers doing the counterfactual rollouts.
The report,
docs/results/bilevel-ablation.md, is made from the run directories alone, with the
statistics of services/results.py, and its last line is `bilevel_terms_matter_envs=<n>/2`:
an env counts when CB-RLHF and its ablation have separated 95 % intervals on the GT cost
return or on the return.
"""

from __future__ import annotations

import argparse
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import lower_level  # bench/lower_level.py
import machine  # bench/machine.py, beside this script
import numpy as np
import runs  # bench/runs.py

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from cbrlhf.results import (  # noqa: E402
    SPREAD,
    mean_std,
    seeds_to_separate,
    separated,
    t_interval,
)
from cbrlhf.sweep import run_seconds  # noqa: E402

PRESET = "medium"
ENVS = ("HalfCheetah", "Swimmer")
SEEDS = (0, 1, 2, 3, 4)
TUNING_SEEDS = (100, 101, 102)
# (workers, seed): the three seeds on two workers; the scaling from seed 0 on one worker too,
# for its first SCALING_ITERATIONS only (the time of an iteration is what it measures; the
# learning of seed 0 is the two-worker run's)
ROLLOUT_RUNS = ((2, 0), (2, 1), (2, 2), (1, 0))
SCALING_ITERATIONS = 3
CLUSTER_WORKERS = 32  # what the scaling is extrapolated to
OUT = ROOT / "bench/results/bilevel"
REPORT = ROOT / "docs/results/bilevel-ablation.md"
COMMON = ["eval.final_episodes=100"]  # as Table 1 at the medium budget evaluates
# row -> (algorithm, its overrides)
ROWS: dict[str, tuple[str, list[str]]] = {
    "cb-rlhf": ("cb-rlhf", []),
    "cb-rlhf-bilevel-off": ("cb-rlhf", ["upper.bilevel=false"]),
    "safe-rlhf": ("safe-rlhf", []),
    "parl-bilevel-off": ("parl", ["upper.bilevel=false"]),
    # PARL's terms are those through phi: the learned successor critic gives them for the last
    # layer (its default, lambda-only, has no lambda and so no term at all)
    "parl-bilevel-on": ("parl", ["upper.score_estimator=successor"]),
}
# the bound on the path through lambda*, per step as a share of ||grad F|| (medium: 100 steps
# an iteration, so indirect_ratio_max = 100 x the share)
BOUNDS: dict[str, list[str]] = {
    "bound-0": ["upper.lambda_path=false"],
    "bound-1pct": ["upper.indirect_ratio_max=1"],
    "bound-10pct": ["upper.indirect_ratio_max=10"],
    "bound-100pct": ["upper.indirect_ratio_max=100"],
    "bound-unbounded": ["upper.indirect_ratio_max=inf"],
}
ROLLOUT = ["upper.score_estimator=rollout"]
# The bound's choice, fixed before its runs: of the bounds run on every task and tuning seed,
# those within BOUND_MARGIN of the lowest mean deterministic violation rate, and of these the
# highest mean reward share (GT reward over Table 1's sac-lag mean, as the lower level's
# choice, so that HalfCheetah's thousands do not drown Swimmer's tens)
BOUND_MARGIN = 0.05


def run_path(row: str, env: str, algorithm: str, seed: int) -> Path:
    return OUT / row / f"{env}-{algorithm}-s{seed}"


def rollout_overrides(workers: int) -> list[str]:
    """A rollout run's settings: the one-worker run is cut to SCALING_ITERATIONS."""
    if workers > 1:
        return ROLLOUT
    sys.path.insert(0, str(ROOT))
    from cbrlhf_core.config import build_config

    per_iter = build_config(PRESET, "HalfCheetah", "cb-rlhf", 0).steps_per_iter
    return [*ROLLOUT, f"total_steps={SCALING_ITERATIONS * per_iter}"]


def rollout_run(seed: int, workers: int) -> str:
    """CB-RLHF with the rollout estimator through `cbrlhf run`: the rollout workers simulate."""
    path = run_path(f"rollout-{workers}w", "HalfCheetah", "cb-rlhf", seed)
    return f"({workers} workers) " + runs.train(
        path, PRESET, "HalfCheetah", "cb-rlhf", seed, COMMON + rollout_overrides(workers),
        command="run", extra=("--oracle", "--no-clips", "--workers", str(workers)))


def cell(row: str, env: str, seeds, overrides: list[str]) -> list[list[dict]]:
    algorithm, own = ROWS.get(row, ("cb-rlhf", []))
    return [h for s in seeds
            if (h := runs.finished(run_path(row, env, algorithm, s), PRESET, env, algorithm,
                                   COMMON + own + overrides))]


def summary(histories: list[list[dict]]) -> dict:
    finals = [h[-1] for h in histories]
    out = {}
    for name, key in (("return", "eval/return"), ("cost", "eval/cost_return"),
                      ("violation", "eval/violation_rate"), ("reward", "eval/reward_return")):
        values = [m[key] for m in finals]
        out[name] = (*mean_std(values), *t_interval(values))
    # the upper step's terms, over every iteration of every seed
    steps = [m for h in histories for m in h if "upper/norm_grad_F_phi" in m]
    if steps:
        direct = np.mean([m["upper/norm_grad_F_phi"] for m in steps])
        path = [m.get("upper/norm_grad_lambda_phi", 0.0) * abs(m.get("upper/grad_F_lambda", 0.0))
                for m in steps]
        out["direct"], out["path"] = float(direct), float(np.mean(path))
        out["bound_binds"] = float(np.mean([m.get("upper/indirect_clipped", 0.0) for m in steps]))
    out["upper_s"] = float(np.median([m["time/upper_s"] for h in histories for m in h]))
    out["seeds"] = len(finals)
    return out


def bound_settings(row: str) -> tuple[bool, float]:
    """(upper.lambda_path, upper.indirect_ratio_max) of a row of BOUNDS."""
    sys.path.insert(0, str(ROOT))
    from cbrlhf_core.config import build_config

    upper = build_config(PRESET, ENVS[0], "cb-rlhf", 0, overrides=BOUNDS[row]).upper
    return upper.lambda_path, upper.indirect_ratio_max


def bound_choice() -> tuple[str | None, dict[str, tuple[float, float]]]:
    """The bound the tuning seeds choose (BOUND_MARGIN's rule; None until every bound has
    run on every task and seed), and each finished bound's (mean violation, mean reward
    share) over tasks and seeds."""
    means = {}
    for row in BOUNDS:
        cells = {env: cell(row, env, TUNING_SEEDS, BOUNDS[row]) for env in ENVS}
        if all(len(hs) == len(TUNING_SEEDS) for hs in cells.values()):
            finals = [(env, h[-1]) for env, hs in cells.items() for h in hs]
            means[row] = (
                float(np.mean([m["eval/violation_rate"] for _, m in finals])),
                float(np.mean([m["eval/reward_return"] / lower_level.TABLE1_REWARD[env]
                               for env, m in finals])))
    if len(means) < len(BOUNDS):
        return None, means
    lowest = min(v for v, _ in means.values())
    near = [row for row, (v, _) in means.items() if v <= lowest + BOUND_MARGIN + 1e-9]
    return max(near, key=lambda row: means[row][1]), means


def ablation_unready() -> str | None:
    """Why the ablation and the rollout runs cannot start yet, or None: the lower level's
    learned-cost choice first, then the bound's on the tuning seeds, made the default."""
    if why := lower_level.learned_cost_unready():
        return why
    chosen, _ = bound_choice()
    if chosen is None:
        return "the bound is chosen on the tuning seeds first: python bench/bilevel.py --bound"
    sys.path.insert(0, str(ROOT))
    from cbrlhf_core.config import UpperConfig

    path, bound = bound_settings(chosen)
    default = UpperConfig()
    # without the path there is no bound to set
    if path != default.lambda_path or (path and bound != default.indirect_ratio_max):
        return (f"the tuning seeds chose {chosen} (upper.lambda_path={path}, "
                f"upper.indirect_ratio_max={bound}); make it the default first")
    return None


def fmt(v: tuple, seeds: int) -> str:
    """mean ± spread [interval]; one seed has neither, and shows none."""
    if seeds < 2:
        return f"{v[0]:.2f}"
    return f"{v[0]:.2f} ± {v[1]:.2f} [{v[2]:.2f}, {v[3]:.2f}]"


def terms(c: dict) -> str:
    """A summary's direct term, lambda path and bound-binds cells; '-' where the upper step is
    a Bradley-Terry fit, which has none."""
    return " | ".join(f"{c[k]:{f}}" if k in c else "-"
                      for k, f in (("direct", ".3g"), ("path", ".3g"), ("bound_binds", ".2f")))


def table(rows: list[str], seeds, title: str, overrides=None) -> tuple[list[str], dict]:
    lines = [f"### {title}", "", "| env | row | seeds | return | GT reward | GT cost return | "
             "violation rate | norm of the direct term (phi) | norm of the lambda path (phi) | "
             "bound binds | upper step (s, median) |", "| --- |" + " --- |" * 10]
    cells = {}
    for env in ENVS:
        for row in rows:
            extra = (overrides or {}).get(row, [])
            hs = cell(row, env, seeds, extra)
            if not hs:
                lines.append(f"| {env} | {row} | 0 |" + " - |" * 8)
                continue
            c = cells[(env, row)] = summary(hs)
            n = c["seeds"]
            lines.append(f"| {env} | {row} | {n} | {fmt(c['return'], n)} | "
                         f"{fmt(c['reward'], n)} | {fmt(c['cost'], n)} | "
                         f"{fmt(c['violation'], n)} | {terms(c)} | {c['upper_s']:.1f} |")
    return lines, cells


READING = "\n## Reading\n"
"""The report's hand-written section: what the runs say, in plain words."""
HEADLINE = "bilevel_terms_matter_envs="
EVERY_RUN = "\n## Every run\n"


def plot_cells(cells: dict, rows: list[str], path: Path) -> None:
    """The GT reward and the violation rate of each row per env: the mean over seeds with its
    95 % t-interval, one seed a point without one."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, len(ENVS), figsize=(4.5 * len(ENVS), 6.5), squeeze=False)
    for j, env in enumerate(ENVS):
        for ax, key, title in zip(axes[:, j], ("reward", "violation"),
                                  ("GT reward", "violation rate (deterministic)")):
            for i, row in enumerate(rows):
                if not (c := cells.get((env, row))):
                    continue
                mean, _, lo, hi = c[key]
                ax.errorbar([i], [mean], yerr=[[mean - lo], [hi - mean]], fmt="o", capsize=4,
                            color=plt.get_cmap("tab10").colors[i])
            ax.set_xticks(range(len(rows)), rows, rotation=30, ha="right", fontsize=8)
            ax.set_title(f"{env}: {title}", fontsize=10)
            ax.grid(alpha=0.3)
        axes[1][j].set_ylim(-0.05, 1.05)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def report() -> str:
    info = machine.describe()
    lines = ["# What the bi-level terms add", "",
             f"Made by `make bench-bilevel` (`python bench/bilevel.py --report-only` redraws it) "
             f"from the run directories in `bench/results/bilevel`. `{PRESET}` preset, final "
             "evaluation over 100 episodes (deterministic policy). Each cell: mean ± "
             f"{SPREAD} [95 % t-interval of the mean] over seeds (services/results.py). The "
             "return is the GT reward less the GT cost of an episode, as in Table 1. The "
             "norms are the upper step's last-step values averaged over iterations and seeds; "
             "the lambda path's is ||grad lambda*|| |dF/dlambda| before the bound; 'bound "
             "binds' is the share of steps the bound cut.", "",
             f"Machine: {info['cpu']}, {info['cpus']} CPUs, {info['date']}.", ""]
    body, cells = table(list(ROWS), SEEDS, f"The ablation, seeds {SEEDS[0]}-{SEEDS[-1]}")
    lines += body + [""]
    if cells:
        figure = REPORT.with_suffix(".png")
        plot_cells(cells, list(ROWS), figure)
        lines += [f"![the ablation's GT reward and violation rate]({figure.name})", ""]
    matter = 0
    for env in ENVS:
        a, b = cells.get((env, "cb-rlhf")), cells.get((env, "cb-rlhf-bilevel-off"))
        if not (a and b and a["seeds"] == b["seeds"] == len(SEEDS)):
            lines.append(f"- {env}: not every seed has finished")
            continue
        verdicts, far = [], []
        for name, better in (("GT cost return", "cost"), ("return", "return")):
            if separated(a[better][2:], b[better][2:]):
                lower = a[better][0] < b[better][0]
                good = lower if better == "cost" else not lower
                verdicts.append(f"{name}: separated, CB-RLHF {'better' if good else 'worse'}")
            else:
                n = seeds_to_separate(a[better][:2], b[better][:2])
                far.append(f"{f'about {n}' if n else 'more than 1,000'} seeds a row on {name}")
        matter += bool(verdicts)
        lines.append(f"- {env}: " + ("; ".join(verdicts) if verdicts else
                                     "no separated interval: the terms are not measurably "
                                     "different from their ablation")
                     + (" (at these means and spreads, the intervals would separate with "
                        f"{' and '.join(far)})" if far else ""))
    body, bound_cells = table(list(BOUNDS), TUNING_SEEDS,
                              "The bound on the path through lambda*, tuning seeds 100-102 "
                              "(CB-RLHF)", overrides=BOUNDS)
    lines += ["", *body, ""]
    if bound_cells:
        bound_figure = REPORT.with_name(REPORT.stem + "-bound.png")
        plot_cells(bound_cells, list(BOUNDS), bound_figure)
        lines += [f"![each bound's GT reward and violation rate]({bound_figure.name})", ""]
    chosen, means = bound_choice()
    lines += [f"The rule, fixed before these runs: of the bounds within "
              f"{BOUND_MARGIN} of the lowest mean deterministic violation rate over both tasks "
              "and the three seeds, the one with the highest mean GT reward as a share of "
              "Table 1's `sac-lag` mean." + "".join(
                  f" {row}: violation {v:.2f}, reward share {r:.2f}." for row, (v, r) in
                  means.items()), "",
              f"**The bound chosen: {chosen}.**" if chosen else
              f"**No bound chosen yet**: {len(means)} of {len(BOUNDS)} bounds have finished "
              "every task and seed.",
              "", "## The rollout estimator on the Ray workers", ""]
    lines += rollout_lines()
    last = f"{HEADLINE}{matter}/{len(ENVS)}"
    # the hand-written reading survives a regeneration, below the results and above the list of
    # every run and the headline, the page's last line
    kept = runs.kept_section(REPORT, READING).split(EVERY_RUN)[0].splitlines()
    kept = [line for line in kept if not line.startswith(HEADLINE)]
    while kept and not kept[-1].strip():
        kept.pop()
    runs.write_report(REPORT, "\n".join(lines + kept + ["", *every_run_lines(), "", last])
                      + "\n")
    return last


def every_run_lines() -> list[str]:
    """Each run of the report, finished or not: its final evaluation, its upper step's terms
    (summary over its own iterations) and its time; a reused run says where it was made."""
    lines = [EVERY_RUN.strip(), "",
             "The final evaluation of each run (deterministic policy), the norms of its upper "
             "step averaged over its iterations, the share of its steps the bound cut, and its "
             "time (the sum of its iterations'); a reused run names where it was made.", "",
             "| row | env | seed | return | GT reward | GT cost return | violation rate | "
             "direct term (phi) | lambda path (phi) | bound binds | time (s) | where it was made |",
             "| --- |" + " --- |" * 11]
    pending = []
    for phase in PHASES:
        for row, env, algorithm, seed, own in phase_runs(phase):
            path = run_path(row, env, algorithm, seed)
            if not (h := runs.finished(path, PRESET, env, algorithm, COMMON + own)):
                pending.append(f"{row}/{path.name}")
            else:
                lines.append(run_line(row, env, seed, path, h))
    if pending:
        lines += ["", f"Not finished yet ({len(pending)}): " + ", ".join(pending) + "."]
    return lines


def run_line(row: str, env: str, seed: int, path: Path, h: list[dict]) -> str:
    """One finished run's line of every_run_lines."""
    c, m = summary([h]), h[-1]
    source = path.resolve()
    made = ("this benchmark" if not path.is_symlink() else
            f"`{source.relative_to(OUT.parent) if source.is_relative_to(OUT.parent) else source}`")
    return (f"| {row} | {env} | {seed} | {m['eval/return']:.1f} | {m['eval/reward_return']:.1f} "
            f"| {m['eval/cost_return']:.2f} | {m['eval/violation_rate']:.2f} | "
            f"{terms(c)} | {run_seconds(h):.0f} | {made} |")


def rollout_history(workers: int, seed: int) -> list[dict]:
    return runs.finished(run_path(f"rollout-{workers}w", "HalfCheetah", "cb-rlhf", seed),
                         PRESET, "HalfCheetah", "cb-rlhf", COMMON + rollout_overrides(workers))


def extrapolated_upper_s(t1: float, t2: float, workers: int) -> tuple[float, float]:
    """Amdahl's law through the upper step's times on one and two workers, t(w) = serial +
    parallel / w: (serial, t(workers)). Two points fix both parts (serial = 2 t2 - t1); it is
    kept within [0, t1], so that t(1) = t1 still: a superlinear measurement spreads all of
    the step, a second worker that slows it spreads none."""
    serial = min(t1, max(0.0, 2 * t2 - t1))
    return serial, serial + (t1 - serial) / workers


def label_fit(histories: list[list[dict]]) -> dict[str, float] | None:
    """What the upper step did to the reward model, over runs: each run's largest norm of
    grad F_phi in an iteration (the label fit plus the terms through phi; lowest and highest
    over runs), the reward model's label loss L_r at the last iteration (lowest, highest), and
    its accuracy on the fresh labels of the last 3 iterations (before fitting them)."""
    largest = [max(norms) for h in histories
               if (norms := [m["upper/norm_grad_F_phi"] for m in h
                             if "upper/norm_grad_F_phi" in m])]
    if not largest:
        return None
    last = [h[-1]["upper/L_r"] for h in histories if "upper/L_r" in h[-1]]
    accuracy = [m["diag/acc_y_r"] for h in histories for m in h[-3:] if "diag/acc_y_r" in m]
    return {"norm_lo": min(largest), "norm_hi": max(largest),
            "loss_lo": min(last, default=np.nan), "loss_hi": max(last, default=np.nan),
            "accuracy": float(np.mean(accuracy)) if accuracy else np.nan}


def label_fit_lines(pairs: dict[int, tuple[list[dict], list[dict]]]) -> list[str]:
    """The rollout runs' label fit beside that of the ablation's CB-RLHF (`lambda-only`, the
    default estimator): `pairs` maps a seed to (rollout run, default run)."""
    rollout = label_fit([r for r, _ in pairs.values()])
    default = label_fit([d for _, d in pairs.values()])
    if rollout is None or default is None:
        return []

    def text(f: dict[str, float]) -> str:
        return (f"a run's largest ||grad F_phi|| {f['norm_lo']:.3g}-{f['norm_hi']:.3g}, "
                f"the reward model's label loss L_r at the last iteration "
                f"{f['loss_lo']:.2f}-{f['loss_hi']:.2f}, its accuracy on the last 3 "
                f"iterations' fresh labels {f['accuracy']:.2f}")

    return [f"- What the score terms did to the reward model (seeds "
            f"{', '.join(map(str, pairs))}): with `{ROLLOUT[0]}`, {text(rollout)}; with "
            f"`lambda-only` on the same seeds, {text(default)}. A label loss of ln 2 = 0.69 "
            "is a model that prefers neither clip of any pair; a norm far above the label "
            "fit's is the score terms taking over the step."]


def rollout_lines() -> list[str]:
    """The rollout runs: the learning on two workers over seeds, and the upper step's time per
    iteration on one and two workers (seed 0), extrapolated to a CLUSTER_WORKERS cluster."""
    lines = [f"CB-RLHF with `{ROLLOUT[0]}` through `cbrlhf run --oracle --workers <n>` on "
             "HalfCheetah: the rollout workers simulate the counterfactual rollouts.", ""]
    hs = {s: h for w, s in ROLLOUT_RUNS if w == 2 and (h := rollout_history(w, s))}
    if hs:
        c = summary(list(hs.values()))
        wall = np.median([run_seconds(h) for h in hs.values()])
        lines.append(f"- 2 workers: {c['seeds']} seeds, return {fmt(c['return'], c['seeds'])}, "
                     f"GT cost {fmt(c['cost'], c['seeds'])}, violation "
                     f"{fmt(c['violation'], c['seeds'])}; {wall / 3600:.2f} h "
                     "a run (median)")
        # the ablation's CB-RLHF: the default estimator, seed for seed
        pairs = {s: (h, d[0]) for s, h in hs.items()
                 if (d := cell("cb-rlhf", "HalfCheetah", [s], []))}
        if pairs:
            d = summary([o for _, o in pairs.values()])
            lower = sum(r[-1]["eval/return"] < o[-1]["eval/return"] for r, o in pairs.values())
            lines.append(f"- `lambda-only` on the same seeds (the ablation's CB-RLHF): return "
                         f"{fmt(d['return'], d['seeds'])}, GT cost {fmt(d['cost'], d['seeds'])}, "
                         f"violation {fmt(d['violation'], d['seeds'])}; the rollout runs' "
                         f"return is lower on {lower} of {len(pairs)} seeds")
            lines += label_fit_lines(pairs)
    else:
        lines.append("- 2 workers: no finished run")
    one, two = rollout_history(1, 0), rollout_history(2, 0)
    if one and two:
        # the same iterations of the same seed on one and on two workers
        t1, t2 = (float(np.median([m["time/upper_s"] for m in h[:SCALING_ITERATIONS]]))
                  for h in (one, two))
        serial, cluster = extrapolated_upper_s(t1, t2, CLUSTER_WORKERS)
        lines += [f"- The upper step, seed 0, median over its first {SCALING_ITERATIONS} "
                  f"iterations: {t1:.0f} s on 1 worker, {t2:.0f} s on 2 (speed-up "
                  f"{t1 / t2:.2f}). Through Amdahl's law, "
                  f"{serial:.0f} s of it does not spread over workers; on "
                  f"{CLUSTER_WORKERS} workers it would take {cluster:.0f} s an iteration. "
                  "This machine has 2 cores for the trainer and the workers together: the "
                  "2-worker time is an upper bound on what a second machine's worker would "
                  "give, and so is the cluster's time extrapolated from it."]
    else:
        lines.append("- The scaling (seed 0 on 1 and 2 workers): not both finished")
    return lines


def main() -> None:
    try:
        _main()
    except runs.StaleRun as e:  # a message, not a traceback
        raise SystemExit(f"bilevel.py: error: {e}") from None


PHASES = ("bound", "ablation", "rollout")


def phase_runs(phase: str) -> list[tuple[str, str, str, int, list[str]]]:
    """The runs of one phase, in the order they run: (row, env, algorithm, seed, the row's
    own overrides)."""
    if phase == "rollout":
        return [(f"rollout-{w}w", "HalfCheetah", "cb-rlhf", s, rollout_overrides(w))
                for w, s in ROLLOUT_RUNS]
    if phase == "bound":
        return [(r, e, "cb-rlhf", s, BOUNDS[r]) for s in TUNING_SEEDS for r in BOUNDS
                for e in ENVS]
    return [(r, e, ROWS[r][0], s, ROWS[r][1]) for s in SEEDS for e in ENVS for r in ROWS]


def phase_jobs(phase: str) -> list:
    """The runs of one phase, each a call that trains (or resumes, skips or links) one."""
    if phase == "rollout":
        return [lambda s=s, w=w: rollout_run(s, w) for w, s in ROLLOUT_RUNS]
    return [lambda r=r, e=e, a=a, s=s, own=own: runs.train(
                run_path(r, e, a, s), PRESET, e, a, s, COMMON + own,
                reuse=lower_level.LEARNED_RUNS)
            for r, e, a, s, own in phase_runs(phase)]


def _main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0].replace("\n", " "))
    parser.add_argument("--bound", action="store_true", help="Only the bound, on tuning seeds.")
    parser.add_argument("--ablation", action="store_true", help="Only the ablation, seeds 0-4.")
    parser.add_argument("--rollout", action="store_true",
                        help="Only the rollout estimator on Ray.")
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--report-only", action="store_true")
    args = parser.parse_args()
    chosen = [p for p in PHASES if getattr(args, p)]
    if not args.report_only:
        if why := lower_level.learned_cost_unready():
            parser.error(f"the ablation runs on the lower level chosen on the tuning seeds: {why}")
        if chosen and chosen != ["bound"] and (why := ablation_unready()):
            parser.error(f"the ablation runs on the bound chosen on the tuning seeds: {why}")
        # without a flag, every phase in turn; the ablation and the rollout runs only once the
        # bound chosen is the default
        for phase in chosen or PHASES:
            if phase != "bound" and (why := ablation_unready()):
                print(f"the {phase} runs wait: {why}", flush=True)
                break
            with ThreadPoolExecutor(1 if phase == "rollout" else args.jobs) as pool:
                for line in pool.map(lambda job: job(), phase_jobs(phase)):
                    print(line, flush=True)
    print(report())


if __name__ == "__main__":
    main()
