"""The `cbrlhf` command line."""

from __future__ import annotations

import json
import sys
from typing import Annotated

import typer
from rich.console import Console
from rich.table import Table

app = typer.Typer(
    help="cbrlhf: constrained RL from human feedback (CB-RLHF and its baselines).",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
console = Console()
err_console = Console(stderr=True)


def _fail(message: str, code: int = 2) -> None:
    err_console.print(f"[bold red]error:[/] {message}")
    raise typer.Exit(code)


@app.command()
def gradcheck(
    seed: Annotated[int, typer.Option(help="Seed of the random tabular CMDP.")] = 0,
    states: Annotated[int, typer.Option(help="Number of states.")] = 3,
    actions: Annotated[int, typer.Option(help="Number of actions.")] = 2,
    horizon: Annotated[int, typer.Option(help="Horizon H.")] = 3,
    samples: Annotated[str, typer.Option(help="Pair counts for the sampled estimators.")] = (
        "100,1000,10000"
    ),
    as_json: Annotated[bool, typer.Option("--json", help="Print one JSON object.")] = False,
) -> None:
    """Check the hypergradients (eq. 7-10) against finite differences on a tabular CMDP.

    Exits non-zero when an exact relative error exceeds 1e-6."""
    from cbrlhf_core.gradcheck import GradcheckSettings, run_gradcheck

    try:
        counts = tuple(int(x) for x in samples.split(",") if x.strip())
        if not counts or min(counts) < 2:
            raise ValueError("--samples needs comma-separated counts >= 2, e.g. 100,1000")
        result = run_gradcheck(GradcheckSettings(
            seed=seed, states=states, actions=actions, horizon=horizon, samples=counts))
    except ValueError as exc:
        _fail(str(exc))
    if as_json:
        print(json.dumps(result))
    else:
        table = Table(title=f"gradcheck: seed {seed}, {states} states, {actions} actions, "
                            f"horizon {horizon}")
        for col in ("case", "lambda*", "nu", "rel. err phi", "rel. err psi", "branch phi/psi"):
            table.add_column(col)
        for case in ("interior", "boundary"):
            r = result[case]
            table.add_row(case, f"{r['lambda_star']:.6g}", f"{r['nu']:.4g}",
                          f"{r['rel_err_phi']:.2e}", f"{r['rel_err_psi']:.2e}",
                          f"{r['branch_phi']}/{r['branch_psi']}")
        k = result["kink"]
        table.add_row("kink", f"{k['lambda_star']:.2g}", f"{k['nu']:.2g}", "-", "-",
                      f"{k['branch_phi']}/{k['branch_psi']}")
        console.print(table)
        est = Table(title="sampled estimators: relative error of (H_phi, H_psi) vs exact")
        est.add_column("estimator")
        for n in counts:
            est.add_column(f"{n} pairs")
        for name, errs in result["sampled"]["estimators"].items():
            est.add_row(name, *(f"{errs[str(n)]:.3f}" for n in counts))
        console.print(est)
        verdict = "[green]PASSED[/]" if result["passed"] else "[red]FAILED[/]"
        console.print(f"max exact relative error {result['max_rel_err']:.2e} (tolerance 1e-6): "
                      f"{verdict}")
    if not result["passed"]:
        raise typer.Exit(1)


@app.command()
def envs(
    cost: Annotated[str, typer.Option(help="Cost kind: paper or velocity.")] = "paper",
) -> None:
    """List the constrained tasks with their observation/action sizes and cost definitions."""
    from cbrlhf_core.envs import CostSpec, describe_tasks

    try:
        rows = describe_tasks(CostSpec(kind=cost))
    except ValueError as exc:
        _fail(str(exc))
    table = Table(title=f"constrained tasks ({cost} cost; a trajectory violates iff its "
                        "cumulative cost > 0)")
    for col in ("task", "gym id", "obs", "act", "threshold", "per-step cost"):
        table.add_column(col)
    for r in rows:
        table.add_row(r["name"], r["gym_id"], str(r["obs_dim"]), str(r["act_dim"]),
                      f"{r['threshold']:g}", r["cost"])
    console.print(table)


@app.command()
def train(
    env: Annotated[str, typer.Option(help="Task: Walker2d, HalfCheetah, Hopper or Swimmer.")] = (
        "Swimmer"),
    algo: Annotated[str, typer.Option(help="cb-rlhf, safe-rlhf, parl or pebble.")] = "cb-rlhf",
    preset_name: Annotated[str, typer.Option(
        "--preset", help="Starting configuration: paper, demo or test.")] = "paper",
    steps: Annotated[int | None, typer.Option(help="Total environment steps.")] = None,
    steps_per_iter: Annotated[int | None, typer.Option(
        help="Environment steps per outer iteration.")] = None,
    labels_per_iter: Annotated[int | None, typer.Option(
        help="Trajectory pairs labelled per outer iteration.")] = None,
    seed: Annotated[int, typer.Option(help="Random seed.")] = 0,
    device: Annotated[str, typer.Option(help="auto, cpu or cuda.")] = "auto",
    overrides: Annotated[list[str] | None, typer.Option(
        "--set", help="Any setting as key=value, e.g. --set sac.lr=3e-4 (repeatable).")] = None,
    out: Annotated[str | None, typer.Option(help="Run directory (metrics, checkpoint, plots).")] = (
        None),
    resume: Annotated[bool, typer.Option(
        help="Continue the run in --out from its checkpoint.")] = False,
) -> None:
    """Run one experiment in this process with the synthetic oracle (no Ray, no HTTP)."""
    from pathlib import Path

    from cbrlhf_core.config import ConfigError, apply_overrides, preset
    from cbrlhf_core.envs import get_task
    from cbrlhf_core.feedback import SyntheticOracle
    from cbrlhf_core.reporting import SUMMARY_COLUMNS, summary_rows, write_plots
    from cbrlhf_core.trainer import Trainer

    try:
        cfg = preset(preset_name)
        cfg.env, cfg.algo, cfg.seed, cfg.device = get_task(env).name, algo, seed, device
        if steps is not None:
            cfg.total_steps = steps
        if steps_per_iter is not None:
            cfg.steps_per_iter = steps_per_iter
        if labels_per_iter is not None:
            cfg.feedback.pairs_per_iter = labels_per_iter
        apply_overrides(cfg, overrides or [])
        cfg.validate()
    except (ConfigError, ValueError) as exc:
        _fail(str(exc))
    out_dir = Path(out) if out else Path("runs") / f"{cfg.env}-{cfg.algo}-s{cfg.seed}"
    checkpoint = out_dir / "checkpoint.pt"
    if resume and not checkpoint.is_file():
        _fail(f"--resume: there is no checkpoint at {checkpoint}")
    if not resume and (out_dir / "metrics.jsonl").exists():
        _fail(f"{out_dir} already holds a run; pass --resume to continue it or choose another --out")

    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    oracle = SyntheticOracle(cfg.feedback.teacher, seed=cfg.seed)
    progress = Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                        TimeElapsedColumn(), TextColumn("{task.fields[status]}"), console=console)

    def on_iteration(m: dict) -> None:
        status = (f"steps {m['env_steps']}  labels {m['labels/used']}  "
                  f"return {m.get('eval/return', float('nan')):.1f}  "
                  f"viol {m.get('eval/violation_rate', float('nan')):.2f}  "
                  f"lambda {m.get('lagrange/lambda', 0.0):.3f}")
        progress.update(task, completed=m["iteration"], status=status)

    if resume:
        trainer = Trainer.resume(checkpoint, oracle, out_dir=out_dir, on_iteration=on_iteration)
    else:
        trainer = Trainer(cfg, oracle, out_dir=out_dir, on_iteration=on_iteration)
    console.print(f"{cfg.algo} on {cfg.env}: {cfg.iterations} outer iterations of "
                  f"{cfg.steps_per_iter} env steps, {cfg.feedback.pairs_per_iter} pairs each; "
                  f"device {trainer.device}; run directory {out_dir}")
    with progress:
        task = progress.add_task("outer iterations", total=cfg.iterations,
                                 completed=trainer.iteration, status="")
        history = trainer.run()
    trainer.close()
    table = Table(title=f"{cfg.algo} on {cfg.env} (seed {cfg.seed})")
    for _, name, _ in SUMMARY_COLUMNS:
        table.add_column(name, justify="right")
    for row in summary_rows(history):
        table.add_row(*row)
    console.print(table)
    plot = write_plots(history, out_dir, title=f"{cfg.algo} on {cfg.env}")
    console.print(f"metrics: {out_dir / 'metrics.jsonl'}  checkpoint: {checkpoint}"
                  + (f"  plots: {plot}" if plot else ""))


def main() -> None:  # pragma: no cover
    app()


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
