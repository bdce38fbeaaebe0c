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


def main() -> None:  # pragma: no cover
    app()


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
