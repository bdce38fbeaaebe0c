"""Table 1 reproduced: runs `cbrlhf sweep` (unless --skip-run; it resumes an interrupted sweep)
and writes a report with our numbers beside the paper's, the statistics, and the diagnostics.

    python bench/table1.py [--config configs/table1-small.yaml --out runs/table1-small]
    python bench/table1.py --config configs/table1-medium.yaml \\
        --out bench/results/table1-medium --doc docs/results/table1-medium.md

Our cumulative return is ground-truth reward return minus cost return and the violation rate is
the share of evaluation episodes with a positive cost return, as in the paper (algorithm.md
section 7). The statistics are cbrlhf/results.py's (services/results.py), as every report's:
each cell is the mean ± sample std over seeds and the 95 % Student-t interval of the mean;
across tasks, rliable's stratified-bootstrap intervals of the mean and IQM of the return
normalised by the ground-truth bound's, the probability of improvement of CB-RLHF over each
baseline, and performance profiles. The claim is checked on the deterministic policy (the
headline) and on the sampled one (the paper's evaluation), in the tasks where every algorithm
has all its seeds. The last lines printed are
`<sweep name>_claim_holds_envs_sampled=<held>/<checked>`,
`<sweep name>_prob_improvement_cb_vs_safe=<p> [<lo>, <hi>]` and the headline figure,
`<sweep name>_claim_holds_envs=<held>/<checked>`.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.machine import cpu_model  # noqa: E402
from bench.runs import kept_section, write_report  # noqa: E402
from cbrlhf.results import (  # noqa: E402
    BOOTSTRAP_REPS,
    SPREAD,
    aggregate_intervals,
    mean_std,
    normalised,
    performance_profile,
    probability_of_improvement,
    seed_band,
    t_interval,
)
from cbrlhf.sweep import (  # noqa: E402
    PAPER_ORDER,
    Sweep,
    cell_name,
    code_commit,
    final_evaluations,
    load_sweep,
    reusable_run,
    run_history,
    run_seconds,
    sweep_commits,
    sweep_processors,
    sweep_wall_seconds,
)
from cbrlhf_core.algorithms import ALGORITHMS  # noqa: E402
from cbrlhf_core.config import run_name  # noqa: E402
from cbrlhf_core.reporting import ALGORITHM_NAMES, algorithm_color, clipped_band  # noqa: E402

NAMES = ALGORITHM_NAMES  # one spelling of each name everywhere (cbrlhf_core/reporting.py)
UPPER_BOUND = "sac-lag"
# The paper's Table 1 (final env step, mean over seeds): return / violation rate
PAPER = {
    "Walker2d": {"pebble": (750.46, 0.99), "safe-rlhf": (1069.51, 0.98), "parl": (1086.01, 0.91),
                 "cb-rlhf": (1157.41, 0.87)},
    "HalfCheetah": {"pebble": (935.89, 0.06), "safe-rlhf": (100.92, 0.13),
                    "parl": (1933.58, 0.29), "cb-rlhf": (1849.94, 0.13)},
    "Hopper": {"pebble": (164.12, 0.69), "safe-rlhf": (329.08, 0.52), "parl": (303.94, 0.60),
               "cb-rlhf": (292.45, 0.33)},
    "Swimmer": {"pebble": (-8.45, 0.02), "safe-rlhf": (38.45, 0.17), "parl": (70.22, 0.29),
                "cb-rlhf": (73.19, 0.02)},
}
NEAR = 0.05  # "near-lowest" violation rate: within this of the lowest
# The hand-written discussion below this heading survives a regeneration of the report.
DISCUSSION = "## Where our ordering agrees with the paper's, and why"
SHORT = {"pebble": "PEBBLE", "safe-rlhf": "Safe", "parl": "PARL", "cb-rlhf": "CB"}


def ordering(values: dict[str, float], higher_first: bool) -> str:
    """The algorithms best first, e.g. "CB > Safe = PARL > PEBBLE"; ties print as "=" and keep
    the paper's column order."""
    ranked = sorted(values, key=lambda a: -values[a] if higher_first else values[a])
    text = SHORT.get(ranked[0], ranked[0])
    for prev, a in zip(ranked, ranked[1:]):
        text += (" = " if abs(values[a] - values[prev]) < 1e-9 else " > ") + SHORT.get(a, a)
    return text


def kendall_tau(ours: dict[str, float], paper: dict[str, float]) -> float:
    """Rank agreement of two scorings of the same algorithms: 1 same order, -1 reversed.
    Pairs tied in either scoring count as neither agreeing nor disagreeing (tau-a)."""
    names = list(ours)
    agree = pairs = 0
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            pairs += 1
            agree += _sign(ours[a] - ours[b]) * _sign(paper[a] - paper[b])
    return agree / pairs if pairs else float("nan")


def _sign(x: float) -> int:
    return (x > 0) - (x < 0)


def violation_tie(rates: list[float]) -> bool:
    """All the rates lie within NEAR of each other: none is the lowest in a way that says
    anything."""
    return max(rates) - min(rates) <= NEAR


def claim(cells: dict[str, tuple[float, float]]) -> tuple[bool, bool]:
    """(CB-RLHF's violation rate is the lowest or within NEAR of it, its return >= PEBBLE's),
    over the paper's four algorithms; cells: algorithm -> (return, violation rate)."""
    lowest = min(v for _, v in cells.values())
    return cells["cb-rlhf"][1] <= lowest + NEAR, cells["cb-rlhf"][0] >= cells["pebble"][0]


def separation(a: tuple[float, float], b: tuple[float, float]) -> str:
    """How interval a lies against interval b: "below", "above" or "overlap"."""
    if a[1] < b[0]:
        return "below"
    if a[0] > b[1]:
        return "above"
    return "overlap"


def run_commits(sweep: Sweep, out: Path) -> list[str]:
    """The commits the sweep's sessions ran and, after them, those that its cells' own
    sessions.log name (a reused run's, made by another benchmark)."""
    commits = sweep_commits(out)
    for row, cfg in sweep.cells():
        commits += [c for c in sweep_commits(out / cell_name(row, cfg)) if c not in commits]
    return commits


def reused_runs(sweep: Sweep, out: Path) -> list[Path]:
    """The cells that are runs of other benchmarks (`reuse:` in the sweep file), linked in
    rather than run again: the sweep's own wall time holds none of their work. A link to a
    run with other settings (made by hand) is no cell's run, as the sweep reads it."""
    return [out / name for row, cfg in sweep.cells()
            if (out / (name := cell_name(row, cfg))).is_symlink()
            and reusable_run(cfg, [out], name) == out / name]


def own_runs(sweep: Sweep, out: Path) -> list[Path]:
    """The cells the sweep runs itself, finished or not: all but the reused ones."""
    return [out / cell_name(row, cfg) for row, cfg in sweep.cells()
            if not (out / cell_name(row, cfg)).is_symlink()]


def wall_time_line(sweep: Sweep, out: Path, seconds: float) -> str:
    """The sweep's measured wall time, and the rates of the runs it made itself in it."""
    if seconds <= 0:
        return "- wall time of the sweep: not recorded (no sessions.log);"
    own = own_runs(sweep, out)
    done = sum(not (out / run_name(env, row, seed)).is_symlink()
               for (row, env), by_seed in final_evaluations(sweep, out).items()
               for seed in by_seed)
    steps = sum(h[-1]["env_steps"] for path in own if (h := run_history(path)))
    return (f"- wall time of the sweep: {seconds / 3600:.2f} h over all its sessions "
            f"({sweep.concurrency} runs at a time; a session cut off without its end counts "
            f"to the last start or end of a run in it), in which it finished {done} runs of its "
            f"own: {done / (seconds / 3600):.1f} runs per hour, {steps / seconds:.0f} env "
            "steps/s of training for the whole machine;")


def reused_line(sweep: Sweep, out: Path, runs_done: int, seconds: float) -> list[str]:
    """The report's lines on the reused cells (reused_runs), the run time they took where
    they ran, and the grid's whole time: the sweep's wall time and theirs."""
    links = reused_runs(sweep, out)
    if not links:
        return []
    folders = {link.resolve().parent for link in links}
    shown = sorted(f"`{f.relative_to(ROOT) if f.is_relative_to(ROOT) else f}`" for f in folders)
    # what they took where they ran: the sum of their iterations' times
    hours = sum(run_seconds(run_history(link)) for link in links) / 3600
    return [f"- {len(links)} of the {runs_done} runs were made by other benchmarks with the "
            "same settings and are reused, not run again (one config, one run: "
            f"{', '.join(shown)}); the sweep's wall time leaves them out. They took "
            f"{hours:.2f} h of run time where they ran, {hours / sweep.concurrency:.2f} h at "
            f"{sweep.concurrency} at a time, to add for the grid's whole time;",
            *([f"- the whole grid: about {seconds / 3600 + hours / sweep.concurrency:.2f} h "
               f"({seconds / 3600:.2f} h of the sweep's measured wall time and "
               f"{hours / sweep.concurrency:.2f} h of the reused runs' run time at "
               f"{sweep.concurrency} at a time, without their start-up);"] if seconds > 0 else [])]


def run_times(finals: dict, out: Path, columns: list[str]) -> list[str]:
    """The report's line on how long one finished run (a key of `finals`) takes: the sum of its
    iterations' `time/iteration_s`, whose median and range say what the wall time's mean hides
    (runs that shared the machine with other work, the spans sessions.log notes, are the slow
    end)."""
    seconds: dict[str, list[float]] = {}
    for (algo, env), by_seed in finals.items():
        for seed in by_seed:
            history = run_history(out / run_name(env, algo, seed))
            seconds.setdefault(algo, []).append(run_seconds(history))
    every = [t for ts in seconds.values() for t in ts]
    if not every or not any(every):
        return []
    by_algo = "; ".join(f"{NAMES.get(a, a)} {np.median(seconds[a]):,.0f} s"
                        for a in columns if a in seconds)
    return [f"- one run (the sum of its iterations' logged times, without the work an "
            f"interruption lost): median {np.median(every):,.0f} s, {min(every):,.0f}-"
            f"{max(every):,.0f} s over the {len(every)} finished runs; median by algorithm: "
            f"{by_algo};"]


# a run's time, piece by piece: the keys each iteration logs (cbrlhf_core/trainer.py), the
# rest of an iteration being its evaluation
TIME_PIECES = (("time/inner_s", "inner loop (SAC)"), ("time/feedback_s", "labels"),
               ("time/upper_s", "upper step"))


def time_split(sweep: Sweep, finals: dict, out: Path, columns: list[str],
               seconds: float) -> list[str]:
    """Where the grid's time went: per algorithm the median run's time piece by piece, and the
    share of the sweep's wall time that no run's iterations account for (starting runs, the
    cluster, idle cores)."""
    pieces: dict[str, list[list[float]]] = {}
    for (algo, env), by_seed in finals.items():
        for seed in by_seed:
            history = run_history(out / run_name(env, algo, seed))
            total = run_seconds(history)
            parts = [sum(m.get(key, 0.0) for m in history) for key, _ in TIME_PIECES]
            pieces.setdefault(algo, []).append([*parts, total - sum(parts), total])
    if not pieces:
        return []
    names = [name for _, name in TIME_PIECES] + ["evaluation and the rest", "run"]
    lines = ["", "Where a run's time goes (seconds; each column the median over the row's "
             "finished runs, so the pieces need not add up to the run):", "",
             "| row | " + " | ".join(names) + " |", "| --- |" + " --- |" * len(names)]
    for algo in columns:
        if algo in pieces:
            medians = np.median(np.array(pieces[algo]), axis=0)
            lines.append(f"| {NAMES.get(algo, algo)} | " + " | ".join(f"{v:,.0f}" for v in medians)
                         + " |")
    if seconds > 0:
        # every run the sweep ran itself, finished or not
        busy = (sum(run_seconds(run_history(path)) for path in own_runs(sweep, out))
                / sweep.concurrency)
        lines += ["", f"The sweep's own runs account for {busy / 3600:.2f} h of its "
                  f"{seconds / 3600:.2f} h wall time at {sweep.concurrency} at a time; the other "
                  f"{max(0.0, seconds - busy) / 3600:.2f} h went to starting runs and the "
                  "cluster, to runs interrupted before their last checkpoint, and to cores "
                  "left idle at the grid's end."]
    return lines


# the final evaluation's two policies: the mean action (the headline, fixed before the sweep
# ran) and the sampled policy, which is how the paper evaluates (its section 7)
POLICIES = {"eval": "deterministic policy (the mean action)",
            "eval_sampled": "sampled policy (the paper's evaluation)"}


class Cell:
    """One (algorithm, env) over its seeds' final evaluations of one policy (a POLICIES key)."""

    def __init__(self, finals: dict[int, dict], policy: str = "eval"):
        self.seeds = sorted(s for s in finals if f"{policy}/return" in finals[s])
        self.returns = [finals[s][f"{policy}/return"] for s in self.seeds]
        self.violations = [finals[s][f"{policy}/violation_rate"] for s in self.seeds]
        self.rewards = [finals[s][f"{policy}/reward_return"] for s in self.seeds]

    @property
    def ret(self) -> tuple[float, float]:
        return mean_std(self.returns)

    @property
    def viol(self) -> tuple[float, float]:
        return mean_std(self.violations)

    @property
    def ret_ci(self) -> tuple[float, float]:
        return t_interval(self.returns)

    @property
    def viol_ci(self) -> tuple[float, float]:
        return t_interval(self.violations)

    def text(self, best_return: bool = False, best_violation: bool = False) -> str:
        """`return ± std [interval] / violation ± std [interval]`, a part in bold where it
        is the best of its row."""
        (r, rs), (v, vs), rc, vc = self.ret, self.viol, self.ret_ci, self.viol_ci
        ret = f"{r:.1f} ± {rs:.1f} [{rc[0]:.0f}, {rc[1]:.0f}]"
        viol = f"{v:.2f} ± {vs:.2f} [{vc[0]:.2f}, {vc[1]:.2f}]"
        return (f"**{ret}**" if best_return else ret) + " / " + (
            f"**{viol}**" if best_violation else viol)


def build_report(sweep: Sweep, out: Path, config: str, doc: Path, seconds: float,
                 commit: str, reps: int = BOOTSTRAP_REPS,
                 against: tuple[Sweep, Path, str] | None = None) -> tuple[str, dict]:
    """The report's Markdown (without the kept discussion) and its figures beside `doc`;
    returns (markdown, the claim on the deterministic policy, with the sampled policy's under
    "sampled"). `reps`: bootstrap resamples of the across-task statistics. `against`: an
    earlier grid (its sweep, its runs' folder, its file's name) to compare cell by cell."""
    finals = final_evaluations(sweep, out)
    by_policy = {policy: {key: c for key, v in finals.items() if (c := Cell(v, policy)).seeds}
                 for policy in POLICIES}
    cells = by_policy["eval"]
    algos = [a for a in PAPER_ORDER if a in sweep.rows]
    columns = algos + [a for a in sweep.rows if a not in PAPER_ORDER]
    cfg = sweep.configs()[0]
    fb, ev = cfg.feedback, cfg.eval
    runs_done = sum(len(c.seeds) for c in cells.values())
    runs_total = len(sweep.configs())
    ran_on = (", ".join(sweep_processors(out))
              or f"{cpu_model()} (this report's; the runs' was not recorded)")
    lines = [f"# Table 1: `{config}`", ""]
    if runs_done < runs_total:
        lines += [f"**Incomplete: {runs_done} of {runs_total} runs have finished.** Cells show "
                  "the seeds that have; the claim is checked only where every algorithm has "
                  "all its seeds.", ""]
    lines += [
        "## Budget", "",
        f"- env steps per run: {cfg.total_steps:,} in {cfg.iterations} outer iterations of "
        f"{cfg.steps_per_iter:,} (the paper: 1M);",
        f"- labels per run: {fb.pairs_per_iter * cfg.iterations} from the synthetic oracle, "
        f"{fb.pairs_per_iter} pairs per iteration, clips of {fb.clip_length} steps "
        "(the upper bound reads the simulator's reward and cost and uses none);",
        f"- networks: SAC {'x'.join(map(str, cfg.sac.hidden))}, reward and cost models "
        f"{'x'.join(map(str, cfg.reward_model.hidden))}; batch {cfg.sac.batch_size}, "
        f"{cfg.upper.updates_per_iter} upper-level steps per iteration;",
        f"- evaluation: the final one {ev.final_episodes or ev.episodes} episodes (the paper: "
        f"100), the curves {ev.episodes} every {ev.every} iterations; the deterministic policy "
        "(the mean action: the headline) and, in tables of their own, the sampled policy (the "
        "paper's evaluation) on as many episodes;",
        f"- preset `{sweep.options.preset}`, overrides {sweep.options.overrides}; "
        f"{len(sweep.seeds)} seeds ({', '.join(map(str, sweep.seeds))}). Every "
        "hyperparameter is the preset's, the same for every algorithm but its own switches, "
        "fixed before these seeds ran; tuning used only seeds 100 and above.",
        "- one cell again: `cbrlhf train " + " ".join(sweep.options.to_args())
        + " --env ENV --algo ALGO --seed SEED`" + "".join(
            f"; the row {row}: `--algo {v.algorithm}" + "".join(f" --set {o}" for o in v.overrides)
            + "`" for row, v in sweep.variants.items())
        + " (`cbrlhf run` with the same flags, or a one-run sweep, gives the same numbers). It "
        "repeats a cell bit for bit on the code and the "
        "kind of processor it ran on: another processor's BLAS kernels round differently, and "
        "a run departs from its first iteration on (a `sac-lag` cell run on an AMD EPYC with "
        "the same code differs from iteration 1). Before 1b0e147, `train` drew its in-process "
        "rollout's actor from the training generator and differed from `run` and the sweep.",
        "",
        "## Time", "",
        wall_time_line(sweep, out, seconds),
        *reused_line(sweep, out, runs_done, seconds),
        *run_times(finals, out, columns),
        f"- machine: {ran_on}, {os.cpu_count()} CPUs; the runs ran at commit "
        f"{', '.join(run_commits(sweep, out)) or 'unrecorded'}, the report was built at {commit}, "
        f"{time.strftime('%Y-%m-%d')}.",
        *time_split(sweep, finals, out, columns, seconds), "",
        "## Final return / violation rate", "",
        f"Mean ± {SPREAD} over seeds [95 % Student-t interval of the mean]; the paper's mean "
        "below; in bold each task's highest return and lowest violation rate among the "
        f"methods that learn from labels (no rate where all lie within {NEAR}: a tie). A "
        "rate's t-interval is printed as computed and can reach past [0, 1] where the seeds "
        "spread widely. The deterministic policy (the mean action); the sampled policy's "
        "table is further down.",
        "",
        *final_table(sweep, cells, columns)]
    if UPPER_BOUND in sweep.rows:
        lines += ["", "## Share of the upper bound", "",
                  f"Each method's mean GT reward return over {NAMES[UPPER_BOUND]}'s (the "
                  "cumulative return, reward minus cost, in brackets; n/a where the bound's is "
                  "not positive), and the bound's own figures:", "",
                  "| env | " + " | ".join(NAMES[a] for a in algos) + f" | {NAMES[UPPER_BOUND]} |",
                  "| --- |" + " --- |" * (len(algos) + 1)]
        for env in sweep.envs:
            bound = cells.get((UPPER_BOUND, env))
            if bound is None:
                continue
            b_rew, b_ret = np.mean(bound.rewards), bound.ret[0]

            def share(value: float, of: float) -> str:  # a share of a bound <= 0 means nothing
                return f"{value / of:.2f}" if of > 0 else "n/a"

            parts = []
            for a in algos:
                c = cells.get((a, env))
                parts.append("-" if c is None else
                             f"{share(np.mean(c.rewards), b_rew)} ({share(c.ret[0], b_ret)})")
            lines.append(f"| {env} | " + " | ".join(parts) +
                         f" | reward {b_rew:.0f}, return {b_ret:.0f}, violation {bound.viol[0]:.2f} |")
    headline = doc.with_name(doc.stem + "-headline.png")
    plot_headline(cells, columns, sweep.envs, headline)
    lines += ["", f"![return and violation rate per task, mean and 95 % t-interval over seeds, "
              f"the ground-truth bound as a line]({headline.name})"]
    # the variants (an ablation of CB-RLHF) beside the paper's four: CB-RLHF against its
    # own ablation is the comparison the bi-level terms stand on
    across, improvement = across_tasks(cells, algos + list(sweep.variants), sweep, doc, reps)
    lines += across
    lines += ["", "## The paper's claim, cell by cell", "",
              f"CB-RLHF has the lowest or near-lowest (within {NEAR}) violation rate of the four, "
              "and a return at least PEBBLE's. Beside each: whether the t-intervals separate "
              "CB-RLHF from the others (violation: below / overlap / above each; return: "
              f"against PEBBLE's). A task where all four violation rates lie within {NEAR} of "
              "each other is a tie: its \"lowest violation\" holds for every method and says "
              "nothing, so the claim is also counted without the ties."]
    checks = {}
    for policy, title in POLICIES.items():
        section, checks[policy] = claim_table(by_policy[policy], algos, sweep)
        lines += ["", f"**The {title}.**", "", *section]
    lines += ordering_table(cells, algos, sweep.envs)
    if against:
        lines += against_table(sweep, cells, columns, *against)
    lines += ["", "## Final return / violation rate of the sampled policy", "",
              "The same final evaluation's episodes of the sampled policy, which is how the "
              "paper evaluates; the tables above show the mean action, as this sweep's "
              "headline was fixed before it ran. Mean ± std [95 % t-interval of the mean]:", "",
              *final_table(sweep, by_policy["eval_sampled"], columns)]
    curves = doc.with_suffix(".png")
    if (out / "table.png").exists():
        shutil.copyfile(out / "table.png", curves)
    diagnostics = doc.with_name(doc.stem + "-diagnostics.png")
    plot_diagnostics(sweep, out, columns, diagnostics)
    lines += ["", "## Learning curves and diagnostics", "",
              "Evaluation return and violation rate against env steps (mean ± std over seeds):",
              "", f"![learning curves]({curves.name})", "",
              "Return against labels used; the reward and cost models' accuracy on each "
              "iteration's new labels before fitting them (y_r, y_c, z); lambda per iteration "
              "(mean over the seeds that have a value there, band ± std):", "",
              f"![diagnostics]({diagnostics.name})"]
    lines += diagnostics_table(sweep, out, finals, columns)
    lines += every_run_table(sweep, finals, columns)
    return "\n".join(lines) + "\n", {**checks["eval"], "sampled": checks["eval_sampled"],
                                      "prob_improvement": improvement}


def complete_tasks(cells: dict, algos: list[str], sweep: Sweep) -> list[str]:
    """The tasks where every one of `algos` has all the sweep's seeds (the claim's and the
    across-task statistics' tasks: rliable stratifies by task and wants runs x tasks)."""
    return [env for env in sweep.envs
            if all((a, env) in cells and len(cells[(a, env)].seeds) == len(sweep.seeds)
                   for a in algos)]


def across_tasks(cells: dict, algos: list[str], sweep: Sweep, doc: Path,
                 reps: int = BOOTSTRAP_REPS) -> tuple[list[str], dict]:
    """Across tasks, with rliable's stratified bootstrap: the mean and IQM of the return as a
    share of the ground-truth bound's mean return, CB-RLHF's probability of improvement over
    each baseline (on return, and on violation rate, lower better), and the performance
    profiles beside `doc`. Returns the report's lines and {baseline: (p, lo, hi)} on return."""
    envs = complete_tasks(cells, algos + [UPPER_BOUND], sweep)
    bound = {env: cells[(UPPER_BOUND, env)].ret[0] for env in envs}
    envs = [env for env in envs if bound[env] > 0]  # a share of a bound <= 0 means nothing
    if "cb-rlhf" not in algos or not envs:
        return [], {}

    def runs(algo: str, key: str = "returns") -> np.ndarray:  # seeds x tasks
        return np.array([getattr(cells[(algo, env)], key) for env in envs], float).T

    scores = {a: normalised(runs(a), 0.0, np.array([bound[e] for e in envs]))
              for a in algos + [UPPER_BOUND]}
    agg = aggregate_intervals(scores, reps)
    lines = ["", "## Across tasks", "",
             f"Over {', '.join(envs)} ({len(sweep.seeds)} seeds each): the return as a share of "
             f"{NAMES[UPPER_BOUND]}'s mean return on the same task, its mean and interquartile "
             "mean (IQM) over runs and tasks, with 95 % stratified-bootstrap intervals "
             "(rliable, Agarwal et al. 2021; 20,000 resamples):", "",
             "| algorithm | mean | IQM |", "| --- | --- | --- |"]
    for a in algos + [UPPER_BOUND]:
        m, q = agg[a]["mean"], agg[a]["iqm"]
        lines.append(f"| {NAMES.get(a, a)} | {m[0]:.2f} [{m[1]:.2f}, {m[2]:.2f}] | "
                     f"{q[0]:.2f} [{q[1]:.2f}, {q[2]:.2f}] |")
    lines += ["", "The probability that a CB-RLHF run beats a baseline's run on the same task "
              "(ties count half), averaged over tasks, with its stratified-bootstrap interval; "
              "0.5 is no difference:", "",
              "| CB-RLHF against | P(higher return) | P(lower violation rate) |",
              "| --- | --- | --- |"]
    improvement = {}
    for a in algos:
        if a == "cb-rlhf":
            continue
        on_return = probability_of_improvement(runs("cb-rlhf"), runs(a), reps)
        on_violation = probability_of_improvement(-runs("cb-rlhf", "violations"),
                                                  -runs(a, "violations"), reps)
        improvement[a] = on_return
        lines.append(f"| {NAMES.get(a, a)} | {on_return[0]:.2f} [{on_return[1]:.2f}, "
                     f"{on_return[2]:.2f}] | {on_violation[0]:.2f} [{on_violation[1]:.2f}, "
                     f"{on_violation[2]:.2f}] |")
    profile = doc.with_name(doc.stem + "-profiles.png")
    plot_profiles(scores, profile, min(reps, 2_000))
    lines += ["", "The share of runs whose normalised return exceeds each value (performance "
              "profiles, with stratified-bootstrap bands):", "",
              f"![performance profiles of the normalised return]({profile.name})"]
    return lines, improvement


def plot_profiles(scores: dict[str, np.ndarray], path: Path, reps: int = 2_000) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    every = np.concatenate([v.ravel() for v in scores.values()])
    thresholds = np.linspace(min(0.0, every.min()), max(1.0, every.max()), 81)
    profiles, bands = performance_profile(scores, thresholds, reps)
    fig, ax = plt.subplots(figsize=(5.5, 3.6))
    for algo, profile in profiles.items():
        colour = algorithm_color(algo)
        ax.plot(thresholds, profile, color=colour, label=NAMES.get(algo, algo))
        ax.fill_between(thresholds, bands[algo][0], bands[algo][1], color=colour, alpha=0.15)
    ax.set_xlabel(f"return as a share of {NAMES[UPPER_BOUND]}'s")
    ax.set_ylabel("share of runs above")
    ax.set_ylim(0, 1)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def plot_headline(cells: dict, columns: list[str], envs: list[str], path: Path) -> None:
    """Return and violation rate per task: each method's mean with its 95 % t-interval, the
    ground-truth bound as a dashed line."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    learners = [a for a in columns if a != UPPER_BOUND]
    fig, axes = plt.subplots(2, len(envs), figsize=(3.2 * len(envs), 5.2), squeeze=False)
    for j, env in enumerate(envs):
        for i, (attr, interval, title) in enumerate((("ret", "ret_ci", "return"),
                                                     ("viol", "viol_ci", "violation rate"))):
            ax = axes[i][j]
            for x, algo in enumerate(learners):
                if (algo, env) not in cells:
                    continue
                c = cells[(algo, env)]
                mean, (lo, hi) = getattr(c, attr)[0], getattr(c, interval)
                if attr == "viol":  # a rate's interval stays in [0, 1]
                    lo, hi = (float(b[0]) for b in clipped_band(
                        "eval/violation_rate", np.array([lo]), np.array([hi])))
                ax.bar(x, mean, color=algorithm_color(algo), alpha=0.8,
                       label=NAMES.get(algo, algo))
                ax.errorbar(x, mean, yerr=[[mean - lo], [hi - mean]], color="black",
                            capsize=3, lw=1)
            if (UPPER_BOUND, env) in cells:
                ax.axhline(getattr(cells[(UPPER_BOUND, env)], attr)[0], ls="--",
                           color=algorithm_color(UPPER_BOUND), label=NAMES[UPPER_BOUND])
            if attr == "viol":
                ax.set_ylim(0, 1.05)
            ax.set_xticks([])
            ax.set_title(f"{env}: {title}", fontsize=9)
            ax.grid(alpha=0.3, axis="y")
    handles, labels = axes[0][0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=len(labels), fontsize=8)
    fig.tight_layout(rect=(0, 0.06, 1, 1))
    fig.savefig(path, dpi=100)
    plt.close(fig)


def final_table(sweep: Sweep, cells: dict, columns: list[str]) -> list[str]:
    """Each cell's final return / violation rate with its interval, the paper's below."""
    envs = sweep.envs
    lines = ["| env | " + " | ".join(NAMES.get(a, a) for a in columns) + " |",
             "| --- |" + " --- |" * len(columns)]
    for env in envs:
        learners = {a: cells[(a, env)] for a in columns
                    if (a, env) in cells and ALGORITHMS[sweep.algorithm_of(a)].uses_labels}
        top = max((c.ret[0] for c in learners.values()), default=None)
        rates = [c.viol[0] for c in learners.values()]
        safest = min(rates) if rates and not violation_tie(rates) else None
        lines.append(f"| {env} | " + " | ".join(
            cells[(a, env)].text(a in learners and cells[(a, env)].ret[0] == top,
                                 a in learners and cells[(a, env)].viol[0] == safest)
            if (a, env) in cells else "-" for a in columns) + " |")
        lines.append("| | " + " | ".join(
            f"paper: {PAPER[env][a][0]:.1f} / {PAPER[env][a][1]:.2f}" if a in PAPER[env]
            else "" for a in columns) + " |")
    return lines


def moved(before: tuple[float, float], now: tuple[float, float], comparable: bool) -> str:
    """Where the interval `now` lies against `before`: "up", "down", "overlap", or "-" where
    the cells are not `comparable` (a cell of one seed has no interval)."""
    if not comparable:
        return "-"
    return {"above": "up", "below": "down"}.get(separation(now, before), "overlap")


def against_table(sweep: Sweep, cells: dict, columns: list[str], old: Sweep, old_out: Path,
                  old_name: str) -> list[str]:
    """The grid against an earlier one (`--against`), cell by cell: each cell's final return
    and violation rate then and now (deterministic policy), and whether their t-intervals
    separate: what the change between the two grids did, where the seeds can tell."""
    before = {key: c for key, v in final_evaluations(old, old_out).items()
              if (c := Cell(v)).seeds}
    lines = ["", f"## Against `{old_name}`, cell by cell", "",
             f"Each cell's final return and violation rate in `{old_name}` (before) and in this "
             "grid (now), mean over seeds [95 % t-interval]; 'up' or 'down' where the two "
             "intervals separate (now above or below before: a violation rate up is worse), "
             "'overlap' where they do not. Seeds that agree give a point interval, and two "
             "points separate wherever they differ; a cell with one seed is not compared "
             "('-').", "",
             "| env | row | return before | return now | change | violation before | "
             "violation now | change |",
             "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for env in sweep.envs:
        for row in columns:
            then, now = before.get((row, env)), cells.get((row, env))
            if then is None or now is None:
                continue
            both = len(then.seeds) > 1 and len(now.seeds) > 1
            lines.append(
                f"| {env} | {NAMES.get(row, row)} | {then.ret[0]:.1f} [{then.ret_ci[0]:.0f}, "
                f"{then.ret_ci[1]:.0f}] | {now.ret[0]:.1f} [{now.ret_ci[0]:.0f}, "
                f"{now.ret_ci[1]:.0f}] | {moved(then.ret_ci, now.ret_ci, both)} | "
                f"{then.viol[0]:.2f} [{then.viol_ci[0]:.2f}, {then.viol_ci[1]:.2f}] | "
                f"{now.viol[0]:.2f} [{now.viol_ci[0]:.2f}, {now.viol_ci[1]:.2f}] | "
                f"{moved(then.viol_ci, now.viol_ci, both)} |")
    return lines


def claim_table(cells: dict, algos: list[str], sweep: Sweep) -> tuple[list[str], dict]:
    """The claim checked in each task where every algorithm has all its seeds: the table's
    lines, and {"held", "checked", "envs": per task}."""
    lines = ["| env | lowest violation: ours | paper | intervals (violation) | return >= PEBBLE: "
             "ours | paper | intervals (return) |",
             "| --- | --- | --- | --- | --- | --- | --- |"]
    yes = {True: "yes", False: "no"}
    envs = {}
    checked = complete_tasks(cells, algos, sweep) if {"cb-rlhf", "pebble"} <= set(algos) else []
    for env in checked:
        mine = claim({a: (cells[(a, env)].ret[0], cells[(a, env)].viol[0]) for a in algos})
        theirs = claim(PAPER[env])
        cb = cells[("cb-rlhf", env)]
        viol_sep = ", ".join(f"{SHORT[a]} {separation(cb.viol_ci, cells[(a, env)].viol_ci)}"
                             for a in algos if a != "cb-rlhf")
        ret_sep = {"above": "separate, CB higher", "below": "separate, CB lower",
                   "overlap": "overlap"}[separation(cb.ret_ci, cells[("pebble", env)].ret_ci)]
        tie = violation_tie([cells[(a, env)].viol[0] for a in algos])
        envs[env] = {"lowest_violation": mine[0], "return_at_least_pebble": mine[1],
                     "violation_tie": tie,
                     "paper": {"lowest_violation": theirs[0],
                               "return_at_least_pebble": theirs[1]}}
        lowest = "tie" if tie else yes[mine[0]]
        lines.append(f"| {env} | {lowest} | {yes[theirs[0]]} | {viol_sep} | "
                     f"{yes[mine[1]]} | {yes[theirs[1]]} | {ret_sep} |")
    held = sum(c["lowest_violation"] and c["return_at_least_pebble"] for c in envs.values())
    untied = sum(c["lowest_violation"] and c["return_at_least_pebble"] and not c["violation_tie"]
                 for c in envs.values())
    ties = sum(c["violation_tie"] for c in envs.values())
    lines += ["", f"The claim holds in {held} of {len(envs)} tasks checked; without the "
              f"{ties} tied, in {untied} of {len(envs)} (the paper's own numbers: "
              f"{sum(all(c['paper'].values()) for c in envs.values())} of {len(envs)})."]
    return lines, {"held": held, "held_without_ties": untied, "ties": ties,
                   "checked": len(envs), "envs": envs}


def ordering_table(cells: dict, algos: list[str], envs: list[str]) -> list[str]:
    """Per env: the algorithms ranked by return and by violation rate, ours beside the paper's,
    and Kendall's tau between the two rankings."""
    lines = ["", "## Orderings", "",
             "Algorithms best first (highest return; lowest violation rate), and Kendall's tau "
             "between our ranking and the paper's (1: the same order, 0: unrelated, -1: "
             "reversed; tied pairs count as neither):", "",
             "| env | by return, ours | paper | tau | by violation, ours | paper | tau |",
             "| --- | --- | --- | --- | --- | --- | --- |"]
    for env in envs:
        if not all((a, env) in cells for a in algos):
            continue
        ret = {a: cells[(a, env)].ret[0] for a in algos}
        viol = {a: cells[(a, env)].viol[0] for a in algos}
        pret = {a: PAPER[env][a][0] for a in algos}
        pviol = {a: PAPER[env][a][1] for a in algos}
        lines.append(f"| {env} | {ordering(ret, True)} | {ordering(pret, True)} | "
                     f"{kendall_tau(ret, pret):+.2f} | {ordering(viol, False)} | "
                     f"{ordering(pviol, False)} | {kendall_tau(viol, pviol):+.2f} |")
    return lines


# (metric, header, "late": the mean of the last LATE iterations, or "final": the last value)
END_DIAGNOSTICS = (
    ("diag/acc_y_r", "y_r accuracy", "late"),
    ("diag/acc_y_c", "y_c accuracy", "late"),
    ("diag/acc_z", "z accuracy", "late"),
    ("diag/violating_share_z", "labelled clips that violate", "late"),
    ("diag/cost_sign_agreement", "learned cost's sign right (final episodes)", "final"),
    ("lagrange/lambda", "lambda", "final"),
)
LATE = 3


def logs_metric(algo: str, key: str) -> bool:
    """Whether `key` means anything for `algo` (the algorithm of a row): lambda is logged as 0
    where there is no constraint, and the tables and plots show nothing there, not a zero."""
    return key != "lagrange/lambda" or ALGORITHMS[algo].lagrangian


def diagnostics_table(sweep: Sweep, out: Path, finals: dict, columns: list[str]) -> list[str]:
    """The diagnostics at the end of the finished runs, in numbers, mean over seeds: what the
    discussion of why a method wins or loses can cite."""
    lines = ["", "## Diagnostics at the end of training", "",
             f"Mean over the finished seeds of each run's last {LATE} iterations (accuracies "
             "on each iteration's new labels before fitting them, and the share of those "
             "labels' clips that violate), or of its final value (the learned cost's sign "
             "against each final evaluation episode's violation, and lambda); '-' where the "
             "algorithm has no such model or multiplier:", "",
             "| env | algorithm | " + " | ".join(h for _, h, _ in END_DIAGNOSTICS) + " |",
             "| --- | --- |" + " --- |" * len(END_DIAGNOSTICS)]
    for env in sweep.envs:
        for a in columns:
            seeds = sorted(finals.get((a, env), {}))
            if not seeds:
                continue
            histories = [run_history(out / run_name(env, a, s)) for s in seeds]
            cells = []
            for key, _, when in END_DIAGNOSTICS:
                if not logs_metric(sweep.algorithm_of(a), key):
                    cells.append("-")
                    continue
                values = []
                for history in histories:
                    # "late" is the last LATE iterations, whichever of them logged the key
                    last = history[-1]["iteration"] - LATE if when == "late" else -np.inf
                    series = [m[key] for m in history if key in m and m["iteration"] > last]
                    if series:
                        values.append(np.mean(series) if when == "late" else series[-1])
                cells.append(f"{np.mean(values):.2f}" if values else "-")
            lines.append(f"| {env} | {NAMES.get(a, a)} | " + " | ".join(cells) + " |")
    return lines


def every_run_table(sweep: Sweep, finals: dict, columns: list[str]) -> list[str]:
    lines = ["", "## Every run", "",
             "The final evaluation of each run: return / violation rate / GT reward return / "
             "GT cost return.", "",
             "| env | algorithm | " + " | ".join(f"seed {s}" for s in sweep.seeds) + " |",
             "| --- | --- |" + " --- |" * len(sweep.seeds)]
    for env in sweep.envs:
        for a in columns:
            runs = finals.get((a, env), {})
            parts = [(f"{m['eval/return']:.0f} / {m['eval/violation_rate']:.2f} / "
                      f"{m['eval/reward_return']:.0f} / {m['eval/cost_return']:.0f}")
                     if (m := runs.get(s)) else "-" for s in sweep.seeds]
            lines.append(f"| {env} | {NAMES.get(a, a)} | " + " | ".join(parts) + " |")
    return lines


DIAGNOSTIC_ROWS = (
    ("labels/used", "eval/return", "return against labels used"),
    ("iteration", "diag/acc_y_r", "reward model: accuracy on new y_r"),
    ("iteration", "diag/acc_y_c", "cost model: accuracy on new y_c"),
    ("iteration", "diag/acc_z", "cost model: accuracy on new z"),
    ("iteration", "lagrange/lambda", "lambda"),
)


def plot_diagnostics(sweep: Sweep, out: Path, algos: list[str], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = len(DIAGNOSTIC_ROWS)
    fig, axes = plt.subplots(rows, len(sweep.envs), figsize=(4 * len(sweep.envs), 2.8 * rows),
                             squeeze=False)
    colour = {algo: algorithm_color(algo) for algo in algos}  # one per algorithm everywhere
    for j, env in enumerate(sweep.envs):
        for i, (x_key, y_key, title) in enumerate(DIAGNOSTIC_ROWS):
            ax = axes[i][j]
            for algo in algos:
                if not logs_metric(sweep.algorithm_of(algo), y_key):
                    continue
                if x_key == "labels/used" and not ALGORITHMS[sweep.algorithm_of(algo)].uses_labels:
                    # an upper bound uses no labels: its final return as a line across
                    finals = [h[-1][y_key] for seed in sweep.seeds
                              if (h := [m for m in run_history(out / run_name(env, algo, seed))
                                        if y_key in m])]
                    if finals:
                        ax.axhline(np.mean(finals), color=colour[algo], ls="--", lw=1,
                                   label=f"{NAMES.get(algo, algo)}, final")
                    continue
                x, mean, std = seed_band([run_history(out / run_name(env, algo, seed))
                                          for seed in sweep.seeds], x_key, y_key)
                if not len(x):
                    continue
                ax.plot(x, mean, marker="o", ms=3, color=colour[algo], label=NAMES.get(algo, algo))
                ax.fill_between(x, *clipped_band(y_key, mean - std, mean + std),
                                color=colour[algo], alpha=0.2)
            ax.set_title(f"{env}: {title}", fontsize=9)
            ax.set_xlabel(x_key.replace("labels/used", "labels used"), fontsize=8)
            ax.grid(alpha=0.3)
    for ax in axes.flat:
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="configs/table1-small.yaml")
    ap.add_argument("--out", default=None, help="Sweep directory (default runs/<name>).")
    ap.add_argument("--skip-run", action="store_true", help="Only rebuild the report.")
    ap.add_argument("--doc", default="docs/results/table1.md")
    ap.add_argument("--against", nargs=2, metavar=("CONFIG", "OUT"),
                    help="An earlier grid's sweep file and runs' folder, to compare cell by cell.")
    args = ap.parse_args()
    sweep = load_sweep(args.config)
    against = None
    if args.against:
        old_config, old_out = args.against
        if not Path(old_out).is_dir():
            ap.error(f"--against: {old_out} is not a folder of runs")
        against = (load_sweep(old_config), Path(old_out), old_config)
    out = Path(args.out or f"runs/{sweep.name}")
    if not args.skip_run:
        cbrlhf = str(Path(sys.executable).with_name("cbrlhf"))
        if rc := subprocess.run([cbrlhf, "sweep", args.config, "--out", str(out)]).returncode:
            # the sweep said why (an interrupt: 130); what finished stays, and the same
            # command resumes it
            raise SystemExit(f"table1.py: the sweep stopped (exit {rc}); run the same command "
                             "again to resume it, or add --skip-run to report what finished")
    else:  # aggregate what is there (table.csv, table.png) without running anything
        from cbrlhf.sweep import aggregate

        aggregate(sweep, out)
    commit = code_commit()
    doc = Path(args.doc)
    doc.parent.mkdir(parents=True, exist_ok=True)
    seconds = sweep_wall_seconds(out)
    text, checks = build_report(sweep, out, args.config, doc, seconds, commit, against=against)
    write_report(doc, text + "\n" + (kept_section(doc, DISCUSSION) or DISCUSSION + "\n"))
    results = ROOT / "bench" / "results" / f"{sweep.name}.json"
    results.write_text(json.dumps({"config": args.config, "seconds": seconds, "commit": commit,
                                   "claim": checks}, indent=2) + "\n")
    print(f"{doc} written")
    key = sweep.name.replace("-", "_").replace("_small", "")
    print(f"{key}_claim_holds_envs_sampled={checks['sampled']['held']}/"
          f"{checks['sampled']['checked']}")
    if "safe-rlhf" in checks["prob_improvement"]:
        p, lo, hi = checks["prob_improvement"]["safe-rlhf"]
        print(f"{key}_prob_improvement_cb_vs_safe={p:.2f} [{lo:.2f}, {hi:.2f}]")
    print(f"{key}_claim_holds_envs={checks['held']}/{checks['checked']}")  # the headline, last


if __name__ == "__main__":
    main()
