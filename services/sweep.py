"""`cbrlhf sweep CONFIG.yaml`: a grid of (algorithm, env, seed) as concurrent trainer actors on
one cluster and one labeling service, aggregated into a Table-1-style table and plots."""

from __future__ import annotations

import csv
import itertools
import json
import os
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import yaml
from pydantic import ValidationError

from cbrlhf.results import SPREAD, mean_std, seed_band, t_interval
from cbrlhf.run_options import ExperimentOptions, PipelineOptions
from cbrlhf_core.algorithms import ALGORITHMS
from cbrlhf_core.checkpoint import differing_settings, open_run_dir
from cbrlhf_core.config import ConfigError, ExperimentConfig, run_name, stored_config
from cbrlhf_core.envs import get_task
from cbrlhf_core.reporting import algorithm_color, algorithm_name, clipped_band, readable_limits

# Column order of the paper's Table 1.
PAPER_ORDER = ("pebble", "safe-rlhf", "parl", "cb-rlhf")


class SweepError(ValueError):
    """A sweep file that cannot be run; the message says what to change."""


class SweepInterrupted(Exception):
    """Raised inside a running cell when the sweep is being stopped."""


@dataclass(frozen=True)
class Variant:
    """A row of the grid that is an algorithm with settings of its own: an ablation."""

    algorithm: str
    overrides: tuple[str, ...] = ()


@dataclass
class Sweep:
    name: str
    algorithms: list[str]
    envs: list[str]
    seeds: list[int]
    options: ExperimentOptions = field(default_factory=ExperimentOptions)
    """preset, steps, steps_per_iter, pairs_per_iter, overrides: the file's top-level keys."""
    concurrency: int = 2
    pipeline: PipelineOptions = field(default_factory=lambda: PipelineOptions(**SWEEP_PIPELINE))
    """How each run uses the cluster: the file's `pipeline:` mapping, over SWEEP_PIPELINE."""
    reuse: list[Path] = field(default_factory=list)
    """Folders of runs made elsewhere (`cbrlhf train`, `cbrlhf run`, another sweep) that count
    as cells: a cell the sweep lacks takes the finished run of its name and its settings from
    the first folder that has it, instead of running it again (reusable_run, link_reused).
    The file's paths are relative to the file's own folder."""

    variants: dict[str, Variant] = field(default_factory=dict)
    """Rows beside the algorithms, each an algorithm with settings of its own on top of
    `overrides` (`cb-rlhf-bilevel-off: {algorithm: cb-rlhf, overrides: [upper.bilevel=false]}`);
    their runs are named by the row (`HalfCheetah-cb-rlhf-bilevel-off-s0`)."""

    def missing_reuse(self) -> list[Path]:
        """The folders of `reuse` that do not exist (yet: another benchmark makes them)."""
        return [folder for folder in self.reuse if not folder.exists()]

    @property
    def rows(self) -> list[str]:
        """The grid's rows: the algorithms, then the variants."""
        return [*self.algorithms, *self.variants]

    def algorithm_of(self, row: str) -> str:
        return self.variants[row].algorithm if row in self.variants else row

    def cells(self) -> list[tuple[str, ExperimentConfig]]:
        """Every (row, config), seed by seed: a sweep cut short holds whole seeds of the grid.
        A cell's run is named `cell_name(row, cfg)`."""
        out = []
        for seed, env, row in itertools.product(self.seeds, self.envs, self.rows):
            options = self.options
            if row in self.variants:
                options = options.model_copy(update={"overrides": [
                    *options.overrides, *self.variants[row].overrides]})
            out.append((row, options.config(env, self.algorithm_of(row), seed)))
        return out

    def configs(self) -> list[ExperimentConfig]:
        return [cfg for _, cfg in self.cells()]


def cell_name(row: str, cfg: ExperimentConfig) -> str:
    """A cell's run directory name: the row's, so that a variant's runs sit beside its
    algorithm's (`{env}-{row}-s{seed}`; an algorithm's row is the run's usual name)."""
    return run_name(cfg.env, row, cfg.seed)


# A sweep's runs differ from one `cbrlhf run` where many runs share a cluster and the
# synthetic oracle labels them: one worker and half a CPU for the trainer per run, and no clips
# (the oracle reads the ground truth; nobody watches them).
SWEEP_PIPELINE = {"workers": 1, "trainer_cpus": 0.5, "clips": False}
# keys of earlier sweep files, and where they went
_MOVED = {"set": "overrides", "workers_per_run": "pipeline: workers",
          "cpus_per_worker": "pipeline: cpus_per_worker", "trainer_cpus": "pipeline: trainer_cpus",
          "clips": "pipeline: clips", "clip_size": "pipeline: clip_size",
          "label_timeout_s": "pipeline: label_timeout_s"}


def load_sweep(path: str | Path) -> Sweep:
    path = Path(path)
    try:
        raw = yaml.safe_load(path.read_text())
    except FileNotFoundError:
        raise SweepError(f"no sweep file at {path}") from None
    except yaml.YAMLError as exc:
        raise SweepError(f"{path} is not valid YAML: {exc}") from None
    if not isinstance(raw, dict):
        raise SweepError(f"{path} must hold a mapping (name:, algorithms:, envs:, seeds: ...)")
    option_keys = set(ExperimentOptions.model_fields) - {"seed"}  # a sweep has `seeds`
    known = (set(Sweep.__dataclass_fields__) - {"options"}) | option_keys
    unknown = set(raw) - known
    if unknown:
        moved = [f"`{k}` is now `{_MOVED[k]}`" for k in sorted(unknown) if k in _MOVED]
        hint = f" ({'; '.join(moved)})" if moved else ""
        raise SweepError(f"{path}: unknown key(s) {', '.join(sorted(unknown))}{hint}; "
                         f"known: {', '.join(sorted(known))}")
    if not isinstance(raw.get("pipeline", {}), dict):
        raise SweepError(f"{path}: pipeline must be a mapping (workers:, clips: ...)")
    try:
        raw["options"] = ExperimentOptions(**{k: raw.pop(k) for k in option_keys if k in raw})
        raw["pipeline"] = PipelineOptions(**{**SWEEP_PIPELINE, **raw.get("pipeline", {})})
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(p) for p in first["loc"])
        raise SweepError(f"{path}: {where}: {first['msg'].removeprefix('Value error, ')}") from None
    raw.setdefault("name", path.stem)
    raw["variants"] = _variants(path, raw.get("variants", {}), raw.get("algorithms"))
    if not isinstance(raw.get("reuse", []), list):
        raise SweepError(f"{path}: reuse must be a list of folders of runs")
    raw["reuse"] = [(path.parent / str(folder)).resolve() for folder in raw.get("reuse", [])]
    for folder in raw["reuse"]:
        if folder.exists() and not folder.is_dir():
            raise SweepError(f"{path}: reuse: {folder} is not a folder (paths are relative to "
                             f"the sweep file's folder, {path.parent.resolve()})")
    for key in ("algorithms", "envs", "seeds"):
        if not isinstance(raw.get(key), list) or not raw[key]:
            raise SweepError(f"{path}: {key} must be a non-empty list")
    bad = [a for a in raw["algorithms"] if a not in ALGORITHMS]
    if bad:
        raise SweepError(f"{path}: unknown algorithm(s) {bad}; choose from {', '.join(ALGORITHMS)}")
    try:
        raw["envs"] = [get_task(e).name for e in raw["envs"]]
        sweep = Sweep(**raw)
        sweep.configs()  # every cell must validate before anything starts
    except (ConfigError, ValueError, TypeError) as exc:
        raise SweepError(f"{path}: {exc}") from None
    if sweep.concurrency < 1:
        raise SweepError(f"{path}: concurrency must be at least 1")
    return sweep


def _variants(path: Path, given, algorithms) -> dict[str, Variant]:
    """The file's `variants:` mapping, checked: each a new row name with a known algorithm."""
    if not isinstance(given, dict):
        raise SweepError(f"{path}: variants must be a mapping of row names to "
                         "{algorithm: ..., overrides: [...]}")
    out = {}
    for name, spec in given.items():
        where = f"{path}: variants: {name}"
        if not isinstance(spec, dict) or set(spec) - {"algorithm", "overrides"}:
            raise SweepError(f"{where} must be a mapping with algorithm: and overrides:")
        if spec.get("algorithm") not in ALGORITHMS:
            raise SweepError(f"{where}: algorithm must be one of {', '.join(ALGORITHMS)}")
        if name in ALGORITHMS or name in (algorithms or []) or "/" in str(name):
            raise SweepError(f"{where}: a variant needs a name of its own, not an algorithm's "
                             "and without '/'")
        overrides = spec.get("overrides", [])
        if not isinstance(overrides, list) or not all(isinstance(o, str) for o in overrides):
            raise SweepError(f"{where}: overrides must be a list of key=value strings")
        out[str(name)] = Variant(spec["algorithm"], tuple(overrides))
    return out


def run_sweep(sweep: Sweep, out_dir: Path, ray_address: str | None = None,
              on_update: Callable[[dict], None] = lambda s: None) -> dict:
    """Run every cell (those already finished in `out_dir` are kept); returns the summary.

    Ctrl-C (KeyboardInterrupt) stops the sweep: no new cell starts, the running ones stop
    where their last checkpoint left them (nothing is marked failed), and the interrupt is
    raised again; the same call later resumes them."""
    from cbrlhf.labeling.embedded import EmbeddedService
    from cbrlhf.pipeline import RunTarget, run_experiment, start_ray

    out_dir.mkdir(parents=True, exist_ok=True)
    log_session(out_dir, "start")
    started = start_ray(ray_address)
    service = EmbeddedService(out_dir / "service", port=0)
    lock = threading.Lock()
    stopping = threading.Event()
    state: dict = {"done": 0, "failed": {}, "active": {}, "total": 0}
    pool = ThreadPoolExecutor(max_workers=sweep.concurrency)
    try:
        cells = sweep.cells()
        state["total"] = len(cells)
        state["reused"] = {name: str(source) for name, source in link_reused(sweep, out_dir).items()}

        def one(row: str, cfg: ExperimentConfig) -> None:
            name = cell_name(row, cfg)
            run_dir = out_dir / name
            if stopping.is_set():
                return
            if run_dir.is_symlink() and name not in state["reused"]:
                # never train into another benchmark's run
                with lock:
                    state["failed"][name] = (
                        f"{run_dir} links to {run_dir.resolve()}, which is not a finished run "
                        "with this cell's settings; remove the link to run the cell here")
                    state["done"] += 1
                on_update(dict(state))
                return

            def progress(p: dict) -> None:
                if stopping.is_set():  # the run's own cleanup ends its actors, Ray still up
                    raise SweepInterrupted(name)
                with lock:
                    state["active"][name] = ("queued" if p.get("waiting") else
                                             f"{p['iteration']}/{p['iterations']}")
                on_update(dict(state))

            try:
                # an interrupted cell continues, if the sweep file still gives its settings
                resume = (run_dir / "checkpoint.pt").is_file()
                if resume:
                    cfg, _, _ = open_run_dir(run_dir, cfg, resume=True,
                                             resume_hint="resuming this cell")
                run_experiment(cfg, run_dir, RunTarget(api=service.url, token=service.admin_token,
                                                       teacher=cfg.feedback.teacher),
                               sweep.pipeline, on_progress=progress, resume=resume)
                (run_dir / "error.txt").unlink(missing_ok=True)  # an earlier attempt's
            except Exception as exc:  # noqa: BLE001 - one failed cell does not stop the grid
                if stopping.is_set():  # interrupted, not failed: it resumes next time
                    return
                text = str(exc).strip() or type(exc).__name__
                (run_dir / "error.txt").write_text(text + "\n")
                with lock:
                    state["failed"][name] = text.splitlines()[-1][:300] + f" (see {run_dir}/error.txt)"
            finally:
                with lock:
                    state["active"].pop(name, None)
                    state["done"] += 1
                on_update(dict(state))

        def kept(row: str, cfg: ExperimentConfig) -> bool:  # finished here, or reused
            name = cell_name(row, cfg)
            foreign = (out_dir / name).is_symlink() and name not in state["reused"]
            return not foreign and _finished(out_dir / name, cfg)

        # the count starts at what is already done, not at what the pool has passed over
        todo = [(row, cfg) for row, cfg in cells if not kept(row, cfg)]
        state["done"] = len(cells) - len(todo)
        on_update(dict(state))
        futures = [pool.submit(one, row, cfg) for row, cfg in todo]
        for future in futures:
            future.result()
    except KeyboardInterrupt:
        stopping.set()
        pool.shutdown(wait=False, cancel_futures=True)
        raise
    finally:
        pool.shutdown(wait=True)  # interrupted: the running cells stop at their next progress
        service.stop()
        if started:
            import ray

            ray.shutdown()
        log_session(out_dir, "end")
    summary = aggregate(sweep, out_dir)
    summary["failed"] = state["failed"]
    summary["reused"] = state["reused"]
    return summary


def reusable_run(cfg: ExperimentConfig, folders: list[Path], name: str | None = None
                 ) -> Path | None:
    """The finished run named `name` (a sweep's cell name) or as `cfg`'s run in the first of
    `folders` that holds one made with exactly its settings; a run with other settings, or
    unfinished, is passed over."""
    for folder in folders:
        for run_dir in dict.fromkeys((folder / (name or cfg.run_name), folder / cfg.run_name)):
            if _finished(run_dir, cfg) and _made_with(run_dir, cfg):
                return run_dir
    return None


def link_run(run_dir: Path, source: Path) -> bool:
    """Make `run_dir`, where nothing is yet, a relative symbolic link to the run `source`: one
    run, read from both places. Whether `run_dir` is now that link. The link goes between the
    real folders, so that it reads the same from any checkout, whichever of its folders was
    reached through another link (a frozen tree's results)."""
    if not run_dir.exists() and not run_dir.is_symlink():
        run_dir.parent.mkdir(parents=True, exist_ok=True)
        run_dir.symlink_to(os.path.relpath(source.resolve(), run_dir.parent.resolve()),
                           target_is_directory=True)
    return run_dir.is_symlink() and run_dir.resolve() == source.resolve()


def link_reused(sweep: Sweep, out_dir: Path) -> dict[str, Path]:
    """`reuse:`: link each cell the sweep lacks to the run that can stand for it
    (reusable_run). Returns every cell that is such a link, new and old, and its run."""
    linked = {}
    for row, cfg in sweep.cells():
        name = cell_name(row, cfg)
        if (source := reusable_run(cfg, sweep.reuse, name)) and link_run(out_dir / name, source):
            linked[name] = source
    return linked


SESSIONS = "sessions.log"
"""A sweep's or a run's spans of work, one line each: "start|end|pause|resume <UTC time>
<epoch s>", a start with the code's commit and the processor."""


def code_commit() -> str:
    """The short commit of the code running now ("" outside a git checkout)."""
    import subprocess

    try:
        return subprocess.run(["git", "-C", str(Path(__file__).resolve().parent), "rev-parse",
                               "--short", "HEAD"], capture_output=True, text=True,
                              timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return ""


def log_session(out_dir: Path, event: str) -> None:
    """One line of sessions.log; a start names the commit of the code that runs, if known,
    and last the processor (its kind decides how the BLAS kernels round)."""
    line = f"{event} {time.strftime('%Y-%m-%dT%H:%M:%SZ', time.gmtime())} {time.time():.0f}"
    if event == "start" and (commit := code_commit()):
        line += f" commit {commit}"
    if event == "start":
        line += f" cpu {processor()}"
    out_dir.mkdir(parents=True, exist_ok=True)
    with open(out_dir / SESSIONS, "a") as f:
        f.write(line + "\n")


def processor() -> str:
    """The processor's model name (/proc/cpuinfo; what platform knows elsewhere)."""
    import platform

    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.exists():
        for line in cpuinfo.read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    return platform.processor() or platform.machine()


def sweep_processors(out_dir: Path) -> list[str]:
    """The processors the sweep's sessions ran on, as sessions.log names them."""
    path = out_dir / SESSIONS
    found: list[str] = []
    for line in path.read_text().splitlines() if path.is_file() else []:
        if line.startswith("start") and " cpu " in line:
            cpu = line.split(" cpu ", 1)[1].strip()
            if cpu not in found:
                found.append(cpu)
    return found


def sweep_commits(out_dir: Path) -> list[str]:
    """The commits the sweep's sessions ran, in order, as sessions.log names them."""
    path = out_dir / SESSIONS
    commits: list[str] = []
    for line in path.read_text().splitlines() if path.is_file() else []:
        parts = line.split()
        if parts and parts[0] == "start" and "commit" in parts[:-1]:
            commit = parts[parts.index("commit") + 1]
            if commit not in commits:
                commits.append(commit)
    return commits


def sweep_wall_seconds(out_dir: Path) -> float:
    """The sweep's wall time over all its sessions: each start to its end, less the pauses.
    A session cut off without an end (a reboot, a killed process) ends at the last start or
    end of a run that its runs' own sessions.log record in its span: the work after that,
    which the cut-off lost, is not counted. Times come from the logs' text, never from file
    times, which a fresh clone resets."""
    path = out_dir / SESSIONS
    if not path.is_file():
        return 0.0
    # a reused run (a link, `reuse:`) was timed where it ran, not in the sweep's sessions
    run_events = [t for log in out_dir.glob(f"*/{SESSIONS}") if not log.parent.is_symlink()
                  for _, t in _session_events(log)]

    def last_event(begun: float, until: float) -> float:
        return max([t for t in run_events if begun <= t <= until], default=begun)

    total, begun = 0.0, None
    for event, t in _session_events(path):
        if event in ("start", "resume"):
            if begun is not None:  # the previous session never said it ended
                total += last_event(begun, t) - begun
            begun = t
        elif event in ("end", "pause") and begun is not None:
            total += t - begun
            begun = None
    if begun is not None:
        total += last_event(begun, float("inf")) - begun
    return total


def _session_events(path: Path) -> list[tuple[str, float]]:
    """The (event, epoch seconds) pairs of a sessions.log."""
    events = []
    for line in path.read_text().splitlines():
        parts = line.split()
        if len(parts) >= 3:
            events.append((parts[0], float(parts[2])))
    return events


def final_evaluations(sweep: Sweep, out_dir: Path) -> dict[tuple[str, str], dict[int, dict]]:
    """The final evaluation of each finished run, by (row, env) and seed (a row is an
    algorithm or a variant)."""
    out: dict[tuple[str, str], dict[int, dict]] = {}
    for row, cfg in sweep.cells():
        run_dir = out_dir / cell_name(row, cfg)
        if _finished(run_dir, cfg):
            final = run_history(run_dir)[-1]  # the last iteration is always evaluated
            out.setdefault((row, cfg.env), {})[cfg.seed] = final
    return out


def _finished(run_dir: Path, cfg: ExperimentConfig) -> bool:
    """Whether `run_dir` holds the cell's run, finished. A link (`reuse:`) counts only where
    the run behind it has the cell's settings: a link made by hand to another run does not."""
    path = run_dir / "metrics.jsonl"
    if not path.is_file():
        return False
    lines = path.read_text().splitlines()
    done = bool(lines) and json.loads(lines[-1])["iteration"] >= cfg.iterations
    return done and (not run_dir.is_symlink() or _made_with(run_dir, cfg))


def _made_with(run_dir: Path, cfg: ExperimentConfig) -> bool:
    """Whether the run in `run_dir` was made with exactly `cfg`'s settings."""
    try:
        return (run_dir / "config.yaml").is_file() and not differing_settings(
            stored_config(run_dir / "config.yaml"), cfg)
    except ConfigError:  # a config this code no longer reads is not this run's
        return False


def run_history(run_dir: Path) -> list[dict]:
    path = run_dir / "metrics.jsonl"
    return [json.loads(x) for x in path.read_text().splitlines()] if path.is_file() else []


def run_seconds(history: list[dict]) -> float:
    """How long a run took: the sum of its iterations' logged times (without the work an
    interruption lost, or the time its process took to start)."""
    return sum(m.get("time/iteration_s", 0.0) for m in history)


def aggregate(sweep: Sweep, out_dir: Path) -> dict:
    """table.md and table.csv (the final evaluation of the finished runs: mean ± sample std
    over seeds, 95 % t-intervals, services/results.py) and table.png (their curves)."""
    rows = []
    curves: dict[tuple[str, str], list[list[dict]]] = {}
    done = final_evaluations(sweep, out_dir)  # the one rule for "final": finished runs only
    for algo, env in itertools.product(sweep.rows, sweep.envs):
        by_seed = done.get((algo, env), {})
        finals = [by_seed[seed] for seed in sweep.seeds if seed in by_seed]
        for seed in sweep.seeds:
            if seed in by_seed:
                curves.setdefault((algo, env), []).append(
                    [m for m in run_history(out_dir / run_name(env, algo, seed))
                     if "eval/return" in m])
        if not finals:
            rows.append({"algorithm": algo, "env": env, "seeds": 0})
            continue
        returns = [m["eval/return"] for m in finals]
        violations = [m["eval/violation_rate"] for m in finals]
        ret, viol = mean_std(returns), mean_std(violations)
        ret_ci, viol_ci = t_interval(returns), t_interval(violations)
        rows.append({"algorithm": algo, "env": env, "seeds": len(finals),
                     "env_steps": finals[0]["env_steps"], "return_mean": ret[0],
                     "return_std": ret[1], "violation_mean": viol[0], "violation_std": viol[1],
                     "return_ci_low": ret_ci[0], "return_ci_high": ret_ci[1],
                     "violation_ci_low": viol_ci[0], "violation_ci_high": viol_ci[1]})
    with open(out_dir / "table.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=["algorithm", "env", "seeds", "env_steps",
                                               "return_mean", "return_std", "violation_mean",
                                               "violation_std", "return_ci_low",
                                               "return_ci_high", "violation_ci_low",
                                               "violation_ci_high"])
        writer.writeheader()
        writer.writerows(rows)
    algos = [a for a in PAPER_ORDER if a in sweep.rows] + [
        a for a in sweep.rows if a not in PAPER_ORDER]
    cell = {(r["algorithm"], r["env"]): r for r in rows}
    lines = [f"# {sweep.name}: final return / violation rate of the finished runs (mean ± "
             f"{SPREAD} over up to {len(sweep.seeds)} seeds; seeds counted per cell in "
             "table.csv, with 95 % t-intervals)", "",
             "| env | " + " | ".join(algos) + " |", "| --- |" + " --- |" * len(algos)]
    for env in sweep.envs:
        parts = []
        for algo in algos:
            r = cell[(algo, env)]
            parts.append("-" if not r["seeds"] else
                         f"{r['return_mean']:.2f} ± {r['return_std']:.2f} / "
                         f"{r['violation_mean']:.2f} ± {r['violation_std']:.2f}")
        lines.append(f"| {env} | " + " | ".join(parts) + " |")
    table = "\n".join(lines) + "\n"
    (out_dir / "table.md").write_text(table)
    _plot(curves, sweep, algos, out_dir / "table.png")
    return {"rows": rows, "markdown": table}


def _plot(curves, sweep: Sweep, algos: list[str], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, len(sweep.envs), figsize=(4 * len(sweep.envs), 6.4), squeeze=False)
    for j, env in enumerate(sweep.envs):
        for key, row, label in (("eval/return", 0, "return"),
                                ("eval/violation_rate", 1, "violation rate")):
            ax = axes[row][j]
            plotted = []
            for algo in algos:
                steps, mean, std = seed_band(curves.get((algo, env), []), "env_steps", key)
                if not len(steps):
                    continue
                low, high = clipped_band(key, mean - std, mean + std)
                color = algorithm_color(algo)
                ax.plot(steps, mean, marker="o", ms=3, color=color, label=algorithm_name(algo))
                ax.fill_between(steps, low, high, color=color, alpha=0.2)
                plotted.append(mean)
            off_scale = readable_limits(ax, plotted, key)
            if row == 1:
                ax.set_ylim(-0.05, 1.05)
            ax.set_title(f"{env}: {label}" + (" (a curve runs off the scale)" if off_scale
                                               else ""), fontsize=10 if not off_scale else 8)
            ax.set_xlabel("env steps")
            ax.grid(alpha=0.3)
    for ax in axes.flat:
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


