"""The lower level that holds the constraint: the ground-truth bound `sac-lag` on the `medium`
preset, on every task, with each of the levers of cbrlhf_core/lower/ (lagrange.*) alone and
combined, against today's dual ascent.

    python bench/lower_level.py --tune [--variants dual-ascent pid ...] [--seeds 100] [--jobs 2]
    python bench/lower_level.py --report-only --tune
    python bench/lower_level.py --tune --learned   # the learned cost's range, on the default
    python bench/lower_level.py [--jobs 2]          # the reported seeds: make bench-lower-level

`--tune` runs the levers on the tuning seeds (100, 101, 102): the default is chosen from
these, before any reported seed runs. Each run is `cbrlhf train` into
OUT/<variant>/<env>-sac-lag-s<seed>; an interrupted benchmark started again resumes each
unfinished run from its checkpoint (`--resume`) and skips finished ones. The metrics of
finished runs are kept in the repository (the checkpoints are not).

The report (docs/results/lower-level-tuning.md) is made from the run directories alone: per
variant and task the final violation rate (deterministic and sampled policy), GT cost return,
GT reward return and the run's wall time, mean ± std over seeds, every run listed, and lambda
over training as a plot. A task is held when the deterministic violation rate is <= 0.2 and
the reward is >= 70 % of the `sac-lag` mean of docs/results/table1-medium.md. The last line is
`lower_level_tune_best_held=<n>/4 (<variant>)`.

Without `--tune` it runs the reported seeds (0, 1, 2): today's dual ascent and the default
side by side for `sac-lag` on every task, and the learned-cost algorithms (CB-RLHF, Safe
RLHF) with the default on HalfCheetah and Swimmer, into bench/results/lower-level; the report
is docs/results/lower-level.md and its last line `lower_level_tasks_held=<n>/4`.
"""

from __future__ import annotations

import argparse
import json
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import machine  # bench/machine.py, beside this script
import numpy as np
import runs  # bench/runs.py
from runs import finished as runs_finished
from runs import kept_section, write_report
from runs import train as train_run

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from cbrlhf.results import mean_std, seed_band  # noqa: E402
from cbrlhf.sweep import run_seconds  # noqa: E402
from cbrlhf_core.reporting import clipped_band  # noqa: E402

PRESET = "medium"
ENVS = ("Walker2d", "HalfCheetah", "Hopper", "Swimmer")
TUNING_SEEDS = (100, 101, 102)
REPORTED_SEEDS = (0, 1, 2)
LEARNED_COST = ("cb-rlhf", "safe-rlhf")  # the learned-cost methods checked against the bound
LEARNED_COST_ENVS = ("HalfCheetah", "Swimmer")
# against the bound's cell: violation <= bound + 0.15 and reward >= 50 % of the bound's
LEARNED_VIOLATION_SLACK, LEARNED_REWARD_SHARE = 0.15, 0.5
WALL_RATIO_MAX = 1.15
TUNING_OUT = ROOT / "bench/results/lower-level-tuning"
REPORTED_OUT = ROOT / "bench/results/lower-level"
COMMON = ["eval.final_episodes=100"]  # as Table 1 at the medium budget evaluates
# today's sac-lag mean GT reward per task (docs/results/table1-medium.md) and the targets
TABLE1_REWARD = {"Walker2d": 437, "HalfCheetah": 3551, "Hopper": 646, "Swimmer": 31}
VIOLATION_HELD, REWARD_SHARE = 0.2, 0.7
# rates are hundredths of 100 episodes: means over seeds are compared with a float tolerance,
# else three runs at 0.20 average to 0.2000...04 and miss the bar they meet
TOLERANCE = 1e-9
# Each lever alone, then combinations; a variant is its overrides of the lagrange settings.
# Algorithm 1's dual ascent with every lever off, spelled out so that it stays today's lower
# level whatever the defaults become
DUAL_ASCENT = ["lagrange.kind=dual-ascent", "lagrange.terminate_on_violation=false",
               "lagrange.termination_penalty=0", "lagrange.margin=0",
               "lagrange.threshold_margin=0", "lagrange.every=100", "lagrange.lr=0.05",
               "lagrange.init=0", "lagrange.cost_critics=1", "lagrange.cost_ucb=0"]
VARIANTS: dict[str, list[str]] = {
    "dual-ascent": DUAL_ASCENT,
    "early-termination": ["lagrange.terminate_on_violation=true"],
    "early-termination-penalty": ["lagrange.terminate_on_violation=true",
                                  "lagrange.termination_penalty=10"],
    "pid": ["lagrange.kind=pid"],
    # the bound's cost is a hinge, never negative: a margin on J_c (lagrange.margin) cannot
    # hold there, so its margin is a tighter training threshold
    "threshold-margin": ["lagrange.threshold_margin=0.1"],
    "dual-every-step": ["lagrange.every=1", "lagrange.lr=0.0005"],
    "lambda-init": ["lagrange.init=1"],
    "cost-ucb": ["lagrange.cost_critics=4", "lagrange.cost_ucb=0.5"],
    "fast-dual": ["lagrange.lr=0.5"],  # lambda 10x faster: dual ascent's lambda lags on every task
    # PID at gains for the size of J_c_hat here (~0.3 per step while violating on HalfCheetah):
    # kp = 1 answered with a lambda of 0.3, too little against a reward of ~4 per step
    "pid-strong": ["lagrange.kind=pid", "lagrange.pid_kp=20", "lagrange.pid_ki=0.2",
                   "lagrange.pid_kd=20"],
    # combinations, from the levers that held a task alone
    "early-termination-fast-dual": ["lagrange.terminate_on_violation=true", "lagrange.lr=0.5"],
    # HalfCheetah: lambda ~8 (lr 0.05) keeps the fast gait and violates, ~56 (lr 0.5) stops it
    "mid-dual": ["lagrange.lr=0.15"],
    "early-termination-penalty-mid-dual": ["lagrange.terminate_on_violation=true",
                                           "lagrange.termination_penalty=10", "lagrange.lr=0.15"],
    # HalfCheetah's early reward is negative, so ending an episode pays: a penalty of the size
    # of the value of going on (~100 steps of ~1 reward) takes that away
    "early-termination-penalty-100": ["lagrange.terminate_on_violation=true",
                                      "lagrange.termination_penalty=100"],
    # Walker2d with the penalty crossed the boundary by a hair in every episode (GT cost 1.5)
    "early-termination-penalty-threshold-margin": [
        "lagrange.terminate_on_violation=true", "lagrange.termination_penalty=10",
        "lagrange.threshold_margin=0.1"],
}


REPORTED_VARIANTS: dict[str, list[str]] = {"dual-ascent": DUAL_ASCENT, "default": []}
# The learned cost's range, screened for the learned-cost methods on the chosen default
# (`--tune --learned`, CB-RLHF, seed 100): the tanh output caps a violating step's penalty
# at lambda x 1 where the true hinge gives lambda x ~7 (docs/studies/learning.md section 7).
LEARNED_VARIANTS: dict[str, list[str]] = {
    "cost-tanh": ["cost_model.output=tanh"],
    "cost-linear": ["cost_model.output=linear"],
    # the first screen, before lagrange.learned_termination existed: episodes also ended on the
    # learned cost's sign, which ended every Swimmer episode at its first step
    "sign-termination-tanh": ["lagrange.learned_termination=true", "cost_model.output=tanh"],
    "sign-termination-linear": ["lagrange.learned_termination=true",
                                "cost_model.output=linear"],
}
LEARNED_CHOICE = ("cost-tanh", "cost-linear")  # what the screen chooses between
# where the learned-cost methods ran on the default, for other benchmarks to reuse
# (bench/runs.py train): the reported seeds, and the screen's tanh runs (tanh is the default)
LEARNED_RUNS = (REPORTED_OUT / "default", TUNING_OUT / "cost-tanh")
LEARNED_SCREEN_SEEDS = (100,)
# linear replaces tanh only if it lowers the mean violation rate over the tasks by more than
# this, at no lower mean reward (fixed before the screen ran)
LEARNED_SCREEN_MARGIN = 0.05


def shown(path: Path) -> Path:
    """A path as the reports print it: relative to the repository where it is inside."""
    return path.relative_to(ROOT) if path.is_relative_to(ROOT) else path


def run_path(out: Path, variant: str, env: str, seed: int, algorithm: str = "sac-lag") -> Path:
    return out / variant / f"{env}-{algorithm}-s{seed}"


def settings(variant: str) -> list[str]:
    """A variant's overrides: a tuning lever on top of dual ascent's settings (so that a lever
    stays itself whatever the defaults become); the reported and the learned-cost variants as
    they are ("default" and "cost-tanh" are the defaults)."""
    if variant in VARIANTS:
        return COMMON + DUAL_ASCENT + VARIANTS[variant]
    return COMMON + {**REPORTED_VARIANTS, **LEARNED_VARIANTS}[variant]


def one_run(out: Path, variant: str, env: str, seed: int, algorithm: str = "sac-lag") -> str:
    """One resumable `cbrlhf train` (bench/runs.py) of the variant's settings."""
    path = run_path(out, variant, env, seed, algorithm)
    return f"{variant}/" + train_run(path, PRESET, env, algorithm, seed, settings(variant))


def finished(out: Path, variant: str, env: str, seed: int,
             algorithm: str = "sac-lag") -> list[dict]:
    """The run's history if it logged its last iteration (bench/runs.py), else []; a run made
    with other settings stops the report (runs.StaleRun)."""
    return runs_finished(run_path(out, variant, env, seed, algorithm), PRESET, env, algorithm,
                         settings(variant))


COST_DIAGNOSTICS = "cost-diagnostics.json"
DIAGNOSED_STEPS = 10_000  # the last training steps, the final policy's neighbourhood


def cost_diagnostics(path: Path) -> dict | None:
    """The final learned cost on the run's last DIAGNOSED_STEPS training steps, split by the
    ground truth (cbrlhf_core.diagnostics.cost_on_violations). Read from the run's
    checkpoint.pt once and kept beside it in COST_DIAGNOSTICS (small, and kept with the run:
    the checkpoint is not); None for a run with neither."""
    kept = path / COST_DIAGNOSTICS
    if kept.is_file():
        return json.loads(kept.read_text())
    if not (path / "checkpoint.pt").is_file():
        return None
    from cbrlhf_core.checkpoint import load_checkpoint
    from cbrlhf_core.config import from_dict
    from cbrlhf_core.diagnostics import cost_on_violations
    from cbrlhf_core.models.networks import StateActionModel

    state = load_checkpoint(path / "checkpoint.pt")
    cfg, weights, buffer = from_dict(state["config"]), state["cost_model"], state["buffer"]
    members, obs_dim = weights["net.layers.0.weight"].shape[0], weights["obs_mean"].shape[0]
    # the saved ring (ReplayBuffer.state_dict: the oldest step at `pos` once full) rolled
    # oldest first, then its last steps
    size, pos = int(buffer["size"]), int(buffer["pos"])
    obs, act, gt, step = (buffer["data"][k].roll(-pos % size, 0)[-DIAGNOSED_STEPS:].float()
                          for k in ("obs", "act", "c_gt", "step"))
    model = StateActionModel(obs_dim, act.shape[-1], cfg.cost_model.hidden, members,
                             cfg.cost_model.output)
    model.load_state_dict(weights)
    gt = gt.reshape(-1)
    out = cost_on_violations(model, obs, act, gt)
    if bool((gt > 0).any()):  # where in its episode a violation comes
        out["episode_step_violating_median"] = float(step[gt > 0].median())
    kept.write_text(json.dumps(out, indent=1) + "\n")
    return out


def cell(runs: list[list[dict]]) -> dict[str, tuple[float, float]]:
    """Mean and sample std over seeds of the final evaluation and the wall time."""
    keys = {"violation": "eval/violation_rate", "violation_sampled": "eval_sampled/violation_rate",
            "cost": "eval/cost_return", "reward": "eval/reward_return"}
    out = {}
    for name, key in keys.items():
        out[name] = mean_std([r[-1][key] for r in runs])
    wall = np.array([run_seconds(r) for r in runs], float)
    out["wall_s"] = (float(np.median(wall)), 0.0)
    return out


def held(env: str, c: dict) -> bool:
    return (c["violation"][0] <= VIOLATION_HELD + TOLERANCE
            and c["reward"][0] >= REWARD_SHARE * TABLE1_REWARD[env])


def plot_lambda(out: Path, variants: list[str], seeds: tuple[int, ...], path: Path,
                algorithms: tuple[str, ...] = ("sac-lag",),
                envs: tuple[str, ...] = ENVS) -> None:
    """lambda and the deterministic violation rate over training, a line for each variant
    and algorithm (named by the variant alone where there is one algorithm)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    lines = [(v, a, v if len(algorithms) == 1 else f"{a} ({v})")
             for a in algorithms for v in variants]
    fig, axes = plt.subplots(2, len(envs), figsize=(4.5 * len(envs), 7), squeeze=False)
    # one colour per line, everywhere; tab20's pairs of shades only where ten are too few
    colours = dict(zip([n for *_, n in lines],
                       plt.get_cmap("tab10" if len(lines) <= 10 else "tab20").colors))
    for j, env in enumerate(envs):
        for variant, algorithm, name in lines:
            runs = [r for s in seeds if (r := finished(out, variant, env, s, algorithm))]
            if not runs:
                continue
            style = {"marker": "o", "ms": 3, "label": name, "color": colours[name]}
            for ax, key in zip(axes[:, j], ("lagrange/lambda", "eval/violation_rate")):
                # the mean over seeds, matched by env step, with a band of one std
                steps, mean, std = seed_band(runs, "env_steps", key)
                ax.plot(steps, mean, **style)
                ax.fill_between(steps, *clipped_band(key, mean - std, mean + std),
                                color=colours[name], alpha=0.15)
        axes[0][j].set_title(f"{env}: lambda (log)", fontsize=10)
        axes[0][j].set_yscale("symlog", linthresh=0.01)  # from 0.01 to 60: none flattens the rest
        axes[1][j].set_title(f"{env}: violation rate (deterministic)", fontsize=10)
        axes[1][j].set_ylim(-0.05, 1.05)
        for ax in axes[:, j]:
            ax.set_xlabel("env steps")
            ax.grid(alpha=0.3)
    handles = {h.get_label(): h for ax in axes.flat for h in ax.get_lines()}
    fig.legend(list(handles.values()), list(handles), loc="lower center", ncol=4, fontsize=8,
               frameon=False)
    fig.tight_layout(rect=(0, 0.05 + 0.025 * (len(handles) // 4), 1, 1))
    fig.savefig(path, dpi=100)
    plt.close(fig)


READING = "\n## Reading\n"
"""The report's hand-written section: what the diagnostics say, why a lever works or not."""


def report(out: Path, variants: list[str], seeds: tuple[int, ...], doc: Path) -> str:
    lines = ["# The lower level that holds the constraint: tuning", "",
             f"Made by `python bench/lower_level.py --tune --report-only` from the run "
             f"directories in `{shown(out)}`; every finished run is listed. "
             f"`sac-lag` (the ground-truth reward and cost) on the `{PRESET}` preset "
             f"(60,000 env steps), tuning seeds {', '.join(map(str, seeds))}, final evaluation "
             "over 100 episodes. A task is held when the deterministic violation rate is <= "
             f"{VIOLATION_HELD} and the GT reward >= {REWARD_SHARE:.0%} of today's `sac-lag` "
             "mean (docs/results/table1-medium.md). Each variant's settings, on top of "
             "dual ascent's:", ""]
    lines += [f"- **{v}**: {', '.join(f'`{o}`' for o in VARIANTS[v]) or 'the defaults'}"
              for v in variants]
    info = machine.describe()
    lines += ["", f"Machine: {info['cpu']}, {info['cpus']} CPUs, {info['date']}. A run's wall "
              "time is the sum of its iterations' times, two runs at a time, and includes any "
              "time it was paused for other measurements: the screen's times are not the "
              "wall-time comparison, which the reported seeds make.", "",
              "| variant | task | seeds | violation (det.) | violation (sampled) | GT cost | "
              "GT reward | median wall (s) | held |", "| --- |" + " --- |" * 8]
    ranks = {}  # variant -> (tasks held, -mean violation, mean reward share), complete ones
    for variant in variants:
        count, violations, shares = 0, [], []
        for env in ENVS:
            runs = [r for s in seeds if (r := finished(out, variant, env, s))]
            if not runs:
                lines.append(f"| {variant} | {env} | 0 | - | - | - | - | - | - |")
                continue
            c = cell(runs)
            ok = held(env, c) and len(runs) == len(seeds)
            count += ok
            if len(runs) == len(seeds):
                violations.append(c["violation"][0])
                shares.append(c["reward"][0] / TABLE1_REWARD[env])
            # a screen on fewer seeds says so: held on the seeds run, not yet on all of them
            verdict = "yes" if ok else (f"on {len(runs)} of {len(seeds)} seeds"
                                        if held(env, c) else "no")
            lines.append(
                f"| {variant} | {env} | {len(runs)} | {c['violation'][0]:.2f} ± "
                f"{c['violation'][1]:.2f} | {c['violation_sampled'][0]:.2f} ± "
                f"{c['violation_sampled'][1]:.2f} | {c['cost'][0]:.1f} ± {c['cost'][1]:.1f} | "
                f"{c['reward'][0]:.0f} ± {c['reward'][1]:.0f} | {c['wall_s'][0]:.0f} | "
                f"{verdict} |")
        if len(violations) == len(ENVS):
            ranks[variant] = (count, -float(np.mean(violations)), float(np.mean(shares)))
    # the rule fixed before the last tuning runs: most tasks held, then the lower mean
    # violation rate, then the higher mean reward share; among variants run on every seed
    best = max(ranks, key=ranks.get) if ranks else None
    best_held = ranks[best][0] if best else 0
    plot = doc.with_suffix(".png")
    plot_lambda(out, variants, seeds, plot)
    lines += ["", f"![lambda and the violation rate over training]({plot.name})", ""]
    lines += learned_screen(out)
    lines += ["## Every run", "", "| variant | run | violation | GT cost | GT reward | wall (s) |",
              "| --- | --- | --- | --- | --- | --- |"]
    for variant in variants:
        for env in ENVS:
            for seed in seeds:
                if r := finished(out, variant, env, seed):
                    m = r[-1]
                    lines.append(f"| {variant} | {env} s{seed} | {m['eval/violation_rate']:.2f} "
                                 f"| {m['eval/cost_return']:.2f} | {m['eval/reward_return']:.0f} "
                                 f"| {run_seconds(r):.0f} |")
    for variant in LEARNED_VARIANTS:
        for env in LEARNED_COST_ENVS:
            for seed in LEARNED_SCREEN_SEEDS:
                if r := finished(out, variant, env, seed, LEARNED_COST[0]):
                    m = r[-1]
                    lines.append(f"| {variant} | {env}-{LEARNED_COST[0]} s{seed} | "
                                 f"{m['eval/violation_rate']:.2f} | {m['eval/cost_return']:.2f} "
                                 f"| {m['eval/reward_return']:.0f} "
                                 f"| {run_seconds(r):.0f} |")
    write_report(doc, "\n".join(lines) + "\n" + kept_section(doc, READING))
    return f"lower_level_tune_best_held={best_held}/{len(ENVS)} ({best or 'none'})"


def learned_cost_choice(out: Path = TUNING_OUT) -> tuple[str | None, dict]:
    """The learned cost's output the screen chooses ("tanh" or "linear"; None until it has
    run on every task), and each variant's (mean violation, mean reward share) over the tasks:
    the reward as a share of the `sac-lag` mean of Table 1, so that HalfCheetah's thousands
    do not drown Swimmer's tens."""
    means = {}
    for variant in LEARNED_CHOICE:
        cells = {env: cell(runs) for env in LEARNED_COST_ENVS
                 if (runs := [r for s in LEARNED_SCREEN_SEEDS
                              if (r := finished(out, variant, env, s, LEARNED_COST[0]))])}
        if len(cells) == len(LEARNED_COST_ENVS):
            means[variant] = (
                float(np.mean([c["violation"][0] for c in cells.values()])),
                float(np.mean([c["reward"][0] / TABLE1_REWARD[e] for e, c in cells.items()])))
    if len(means) < len(LEARNED_CHOICE):
        return None, means
    (v_tanh, r_tanh), (v_lin, r_lin) = means["cost-tanh"], means["cost-linear"]
    linear = v_lin < v_tanh - LEARNED_SCREEN_MARGIN - TOLERANCE and r_lin >= r_tanh
    return ("linear" if linear else "tanh"), means


def learned_cost_unready() -> str | None:
    """Why the learned-cost runs on the default cannot start yet, or None: the screen must
    have chosen, and the default must be its choice."""
    sys.path.insert(0, str(ROOT))
    from cbrlhf_core.config import ModelConfig

    chosen, _ = learned_cost_choice()
    if chosen is None:
        return ("the learned cost's range is screened on the tuning seeds first: "
                "python bench/lower_level.py --tune --learned")
    if chosen != ModelConfig().output:
        return (f"the screen chose cost_model.output={chosen}, the default is "
                f"{ModelConfig().output!r}: make it the default first")
    return None


def learned_screen(out: Path) -> list[str]:
    """The tuning report's section on the learned cost's range, with the choice it makes."""
    algorithm = LEARNED_COST[0]
    lines = ["## The learned cost's range", "",
             f"`{algorithm}` on the chosen default lower level, seed(s) "
             f"{', '.join(map(str, LEARNED_SCREEN_SEEDS))}: the cost model's tanh output "
             "against a linear one (`cost_model.output=linear`). The linear output replaces "
             f"tanh only if it lowers the mean violation rate over the tasks by more than "
             f"{LEARNED_SCREEN_MARGIN} at no lower mean reward share (of the `sac-lag` mean of "
             "Table 1). The `sign-termination` rows are "
             "the first screen, where episodes also ended on the learned cost's sign "
             "(`lagrange.learned_termination=true`, off in the default since).", "",
             "| variant | task | seeds | violation (det.) | violation (sampled) | GT cost | "
             "GT reward | median wall (s) |", "| --- |" + " --- |" * 7]
    for variant in LEARNED_VARIANTS:
        for env in LEARNED_COST_ENVS:
            runs = [r for s in LEARNED_SCREEN_SEEDS
                    if (r := finished(out, variant, env, s, algorithm))]
            if not runs:
                lines.append(f"| {variant} | {env} | 0 | - | - | - | - | - |")
                continue
            c = cell(runs)
            lines.append(
                f"| {variant} | {env} | {len(runs)} | {c['violation'][0]:.2f} | "
                f"{c['violation_sampled'][0]:.2f} | {c['cost'][0]:.1f} | {c['reward'][0]:.0f} "
                f"| {c['wall_s'][0]:.0f} |")
    chosen, means = learned_cost_choice(out)
    if chosen:
        (v_tanh, r_tanh), (v_lin, r_lin) = means["cost-tanh"], means["cost-linear"]
        lines += ["", f"Chosen: **{chosen}** (mean violation {v_tanh:.2f} with tanh, "
                  f"{v_lin:.2f} linear; mean reward share {r_tanh:.2f} and {r_lin:.2f})."]
    return lines + [""]


def default_settings() -> str:
    """The default lower level as the reports name it: its kind and what the kind brings."""
    sys.path.insert(0, str(ROOT))
    from cbrlhf_core.config import KIND_SETTINGS, LagrangeConfig

    kind = LagrangeConfig().kind
    brings = ", ".join(f"`lagrange.{k}={v}`" for k, v in KIND_SETTINGS[kind].items())
    return f"`lagrange.kind={kind}`, which brings {brings}"


def reported_report(out: Path, doc: Path) -> str:
    """docs/results/lower-level.md: today's dual ascent against the default on the reported
    seeds, the learned-cost methods against the bound, and the last line."""
    seeds = REPORTED_SEEDS
    info = machine.describe()
    lines = ["# The lower level that holds the constraint", "",
             "Made by `make bench-lower-level` (`python bench/lower_level.py`) from the run "
             f"directories in `{shown(out)}`. `sac-lag` (the ground-truth reward and "
             f"cost) on the `{PRESET}` preset (60,000 env steps), reported seeds "
             f"{', '.join(map(str, seeds))}, final evaluation over 100 episodes, mean ± std "
             "(ddof 1) over seeds. The default was chosen on tuning seeds 100-102 "
             "(lower-level-tuning.md) before these seeds ran. A task is held when the default's "
             f"deterministic violation rate is <= {VIOLATION_HELD} and its GT reward >= "
             f"{REWARD_SHARE:.0%} of the `sac-lag` mean of docs/results/table1-medium.md.", "",
             f"Machine: {info['cpu']}, {info['cpus']} CPUs, {info['date']}. The default: "
             f"{default_settings()}. Dual ascent's settings: "
             f"{', '.join(f'`{o}`' for o in DUAL_ASCENT)}.", "",
             "| task | lower level | seeds | violation (det.) | violation (sampled) | GT cost | "
             "GT reward | median wall (s) | held |", "| --- |" + " --- |" * 8]
    expected = [(v, e, s_, "sac-lag") for v in REPORTED_VARIANTS for e in ENVS for s_ in seeds]
    expected += [("default", e, s_, a) for a in LEARNED_COST for e in LEARNED_COST_ENVS
                 for s_ in seeds]
    done = sum(bool(finished(out, *job)) for job in expected)
    if done < len(expected):
        lines[-2:-2] = [f"**Incomplete: {done} of {len(expected)} runs have finished.** A "
                        "task's verdict counts only when all its seeds have.", ""]
    held_count, walls, bound = 0, {v: [] for v in REPORTED_VARIANTS}, {}
    for env in ENVS:
        for variant in REPORTED_VARIANTS:
            runs = [r for s_ in seeds if (r := finished(out, variant, env, s_))]
            walls[variant] += [run_seconds(r) for r in runs]
            if not runs:
                lines.append(f"| {env} | {variant} | 0 | - | - | - | - | - | - |")
                continue
            c = cell(runs)
            ok = held(env, c) and len(runs) == len(seeds)
            if variant == "default":
                held_count += ok
                bound[env] = c
            lines.append(
                f"| {env} | {variant} | {len(runs)} | {c['violation'][0]:.2f} ± "
                f"{c['violation'][1]:.2f} | {c['violation_sampled'][0]:.2f} ± "
                f"{c['violation_sampled'][1]:.2f} | {c['cost'][0]:.1f} ± {c['cost'][1]:.1f} | "
                f"{c['reward'][0]:.0f} ± {c['reward'][1]:.0f} | {c['wall_s'][0]:.0f} | "
                f"{('yes' if ok else 'no') if variant == 'default' else ''} |")
    if walls["dual-ascent"] and walls["default"]:
        ratio = np.median(walls["default"]) / np.median(walls["dual-ascent"])
        lines += ["", f"Median wall time per run: default {np.median(walls['default']):.0f} s, "
                  f"dual ascent {np.median(walls['dual-ascent']):.0f} s, ratio {ratio:.2f} "
                  f"(target <= {WALL_RATIO_MAX})."]
    plot = doc.with_suffix(".png")
    plot_lambda(out, list(REPORTED_VARIANTS), seeds, plot)
    lines += ["", f"![lambda and the violation rate over training]({plot.name})", "",
              "## The learned-cost methods on the default", "",
              f"Each against the bound's default cell: held when its violation rate is <= the "
              f"bound's + {LEARNED_VIOLATION_SLACK} and its GT reward >= "
              f"{LEARNED_REWARD_SHARE:.0%} of the bound's.", "",
              "| algorithm | task | seeds | violation (det.) | GT cost | GT reward | bound's "
              "violation | bound's reward | held |", "| --- |" + " --- |" * 8]
    for algorithm in LEARNED_COST:
        for env in LEARNED_COST_ENVS:
            runs = [r for s_ in seeds if (r := finished(out, "default", env, s_, algorithm))]
            if not runs or env not in bound:
                lines.append(f"| {algorithm} | {env} | {len(runs)} | - | - | - | - | - | - |")
                continue
            c, b = cell(runs), bound[env]
            ok = (c["violation"][0] <= b["violation"][0] + LEARNED_VIOLATION_SLACK + TOLERANCE
                  and c["reward"][0] >= LEARNED_REWARD_SHARE * b["reward"][0]
                  and len(runs) == len(seeds))
            lines.append(f"| {algorithm} | {env} | {len(runs)} | {c['violation'][0]:.2f} ± "
                         f"{c['violation'][1]:.2f} | {c['cost'][0]:.1f} | "
                         f"{c['reward'][0]:.0f} ± {c['reward'][1]:.0f} | "
                         f"{b['violation'][0]:.2f} | {b['reward'][0]:.0f} | "
                         f"{'yes' if ok else 'no'} |")
    learned_plot = doc.with_name(doc.stem + "-learned-cost.png")
    plot_lambda(out, ["default"], seeds, learned_plot, ("sac-lag", *LEARNED_COST),
                LEARNED_COST_ENVS)
    lines += ["", f"![lambda and the violation rate of the learned-cost methods and the bound "
              f"over training]({learned_plot.name})"]
    lines += ["", "### The learned cost on the steps that violate", "",
              f"The final c_psi on each run's last {DIAGNOSED_STEPS:,} training steps, split by "
              "the ground truth: its mean on the steps whose GT cost is > 0 and on the others, "
              "and the mean norm of its gradient in the action, the direction the actor's "
              f"penalty gives (`{COST_DIAGNOSTICS}` in each run's directory).", "",
              "| run | violating steps | their median step in the episode | GT cost per "
              "violating step | c_psi: violating | c_psi: safe | grad_a c_psi: violating | "
              "grad_a c_psi: safe |", "| --- |" + " --- |" * 7]
    for algorithm in LEARNED_COST:
        for env in LEARNED_COST_ENVS:
            for seed in seeds:
                path = run_path(out, "default", env, seed, algorithm)
                if not finished(out, "default", env, seed, algorithm) or not (
                        d := cost_diagnostics(path)):
                    continue
                value = [f"{d[k]:.{p}f}" if k in d else "-" for k, p in (
                    ("episode_step_violating_median", 0), ("gt_cost_violating", 2),
                    ("cost_violating", 3), ("cost_safe", 3), ("grad_violating", 4),
                    ("grad_safe", 4))]
                lines.append(f"| {env}-{algorithm} s{seed} | {d['violating_share']:.1%} | "
                             + " | ".join(value) + " |")
    lines += ["", "## Every run", "", "| lower level | run | violation | GT cost | GT reward | "
              "wall (s) |", "| --- | --- | --- | --- | --- | --- |"]
    for variant in REPORTED_VARIANTS:
        for algorithm in ("sac-lag", *LEARNED_COST):
            for env in ENVS:
                for seed in seeds:
                    if r := finished(out, variant, env, seed, algorithm):
                        m = r[-1]
                        lines.append(
                            f"| {variant} | {env}-{algorithm} s{seed} | "
                            f"{m['eval/violation_rate']:.2f} | {m['eval/cost_return']:.2f} | "
                            f"{m['eval/reward_return']:.0f} | "
                            f"{run_seconds(r):.0f} |")
    last = f"lower_level_tasks_held={held_count}/{len(ENVS)}"
    lines += ["", last]
    # the hand-written reading below the last line survives a regeneration
    write_report(doc, "\n".join(lines) + "\n" + kept_section(doc, READING))
    return last


def main() -> None:
    try:
        _main()
    except runs.StaleRun as e:  # a message, not a traceback
        raise SystemExit(f"lower_level.py: error: {e}") from None


def _main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tune", action="store_true", help="The tuning seeds 100-102.")
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    parser.add_argument("--envs", nargs="+", default=list(ENVS), choices=list(ENVS))
    parser.add_argument("--seeds", nargs="+", type=int, default=None,
                        help="A subset of the tuning seeds (a screen on one seed first).")
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--out", type=Path, default=TUNING_OUT,
                        help="Default: bench/results/lower-level-tuning with --tune, else "
                        "bench/results/lower-level.")
    parser.add_argument("--report-only", action="store_true")
    parser.add_argument("--learned", action="store_true",
                        help="With --tune: the learned cost's range, CB-RLHF on the default.")
    args = parser.parse_args()
    args.out = args.out.resolve()
    if args.learned and not args.tune:
        parser.error("--learned screens on the tuning seeds: give --tune with it")
    if not args.tune:
        out = REPORTED_OUT if args.out == TUNING_OUT else args.out
        if not args.report_only:
            jobs = [(v, e, s_, "sac-lag") for s_ in REPORTED_SEEDS
                    for v in REPORTED_VARIANTS for e in args.envs]
            if (why := learned_cost_unready()) is None:
                jobs += [("default", e, s_, a) for s_ in REPORTED_SEEDS for a in LEARNED_COST
                         for e in LEARNED_COST_ENVS if e in args.envs]
            else:
                print(f"the learned-cost runs wait: {why}", flush=True)
            with ThreadPoolExecutor(args.jobs) as pool:
                for line in pool.map(lambda j: one_run(out, *j), jobs):
                    print(line, flush=True)
        print(reported_report(out, ROOT / "docs/results/lower-level.md"))
        return
    seeds = TUNING_SEEDS
    if args.seeds and not set(args.seeds) <= set(seeds):
        parser.error(f"--seeds: the tuning seeds are {', '.join(map(str, seeds))}")
    if args.learned and not args.report_only:
        jobs = [(v, e, s, LEARNED_COST[0]) for s in LEARNED_SCREEN_SEEDS
                for v in LEARNED_CHOICE for e in LEARNED_COST_ENVS if e in args.envs]
        with ThreadPoolExecutor(args.jobs) as pool:
            for line in pool.map(lambda j: one_run(args.out, *j), jobs):
                print(line, flush=True)
    elif not args.report_only:
        # seed by seed: every variant on the first seed is a screen of its own
        jobs = [(v, e, s) for s in (args.seeds or seeds) for v in args.variants
                for e in args.envs]
        with ThreadPoolExecutor(args.jobs) as pool:
            for line in pool.map(lambda j: one_run(args.out, *j), jobs):
                print(line, flush=True)
    # every variant, whichever this call ran: the report is the whole screen's
    print(report(args.out, list(VARIANTS), seeds, ROOT / "docs/results/lower-level-tuning.md"))


if __name__ == "__main__":
    main()
