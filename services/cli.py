"""The `cbrlhf` command line."""

from __future__ import annotations

import json
import sys
from typing import Annotated

import typer
from rich.console import Console
from rich.table import Table

from cbrlhf_core.config import ExperimentConfig
from services.cli_options import experiment_flags
from services.run_options import ExperimentOptions, PipelineOptions

app = typer.Typer(
    help="cbrlhf: constrained RL from human feedback (CB-RLHF and its baselines).",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
console = Console()
err_console = Console(stderr=True)


def _progress():
    """The one progress bar of every long command: what it counts, a bar, n/N, the time, and
    a status line the command keeps current."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    return Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                    TimeElapsedColumn(), TextColumn("{task.fields[status]}"), console=console)


def _fail(message: str, code: int = 2) -> None:
    err_console.print(f"[bold red]error:[/] {message}")
    raise typer.Exit(code)


def _interruptible() -> None:
    """Make SIGINT raise KeyboardInterrupt here even where it was inherited ignored: a command
    started in the background (`nohup cbrlhf sweep ... &`) has SIGINT ignored, and `kill -INT`
    must still stop it cleanly."""
    import signal

    signal.signal(signal.SIGINT, signal.default_int_handler)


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
        lead = Table(title="clips after a lead-in of unrecorded steps: exact hypergradient vs "
                           "finite differences, by what the score sum covers")
        for col in ("lead-in steps", "scores summed over", "exact",
                    *(f"{n} pairs" for n in counts)):
            lead.add_column(col)
        for start, errs in result["lead_in"].items():
            for name, fmt in (("lead-in and clip", ".2e"), ("clip only", ".3f")):
                lead.add_row(start, name, format(errs[name], fmt),
                             *(f"{errs['sampled, ' + name][str(n)]:.3f}" for n in counts))
        console.print(lead)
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
@experiment_flags(_fail)
def train(
    cfg: ExperimentConfig,
    options: ExperimentOptions,
    out: Annotated[str | None, typer.Option(help="Run directory (metrics, checkpoint, plots).")] = (
        None),
    resume: Annotated[bool, typer.Option(
        help="Continue the run in --out from its checkpoint.")] = False,
) -> None:
    """Run one experiment in this process with the synthetic oracle (no Ray, no HTTP)."""
    from pathlib import Path

    from cbrlhf_core.config import ConfigError
    from cbrlhf_core.feedback import SyntheticOracle
    from cbrlhf_core.trainer import Trainer

    out_dir = Path(out) if out else Path("runs") / cfg.run_name
    checkpoint = out_dir / "checkpoint.pt"
    if resume and not checkpoint.is_file():
        _fail(f"--resume: there is no checkpoint at {checkpoint}")
    if not resume and (out_dir / "metrics.jsonl").exists():
        _fail(f"{out_dir} already holds a run; pass --resume to continue it or choose another --out")

    oracle = SyntheticOracle(cfg.feedback.teacher, seed=cfg.seed)
    progress = _progress()

    def on_iteration(m: dict) -> None:
        status = (f"steps {m['env_steps']}  labels {m['labels/used']}  "
                  f"return {m.get('eval/return', float('nan')):.1f}  "
                  f"viol {m.get('eval/violation_rate', float('nan')):.2f}  "
                  f"lambda {m.get('lagrange/lambda', 0.0):.3f}")
        progress.update(task, completed=m["iteration"], status=status)

    try:
        if resume:
            trainer = Trainer.resume(checkpoint, oracle, out_dir=out_dir, on_iteration=on_iteration)
        else:
            trainer = Trainer(cfg, oracle, out_dir=out_dir, on_iteration=on_iteration)
    except ConfigError as exc:  # e.g. async feedback, which the in-process oracle cannot give
        _fail(str(exc))
    cfg = trainer.cfg  # resumed: the checkpoint's settings, not the flags' defaults
    console.print(f"{cfg.algorithm} on {cfg.env}: {cfg.iterations} outer iterations of "
                  f"{cfg.steps_per_iter} env steps, {cfg.feedback.pairs_per_iter} pairs each; "
                  f"device {trainer.device}; run directory {out_dir}")
    _interruptible()
    try:
        with progress:
            task = progress.add_task("outer iterations", total=cfg.iterations,
                                     completed=trainer.iteration, status="")
            history = trainer.run()
    except KeyboardInterrupt:
        trainer.close()
        if checkpoint.is_file():  # written at the end of every outer iteration
            _fail(f"interrupted: `cbrlhf train --out {out_dir} --resume` continues the run after "
                  f"its last finished outer iteration", code=130)
        _fail("interrupted before the first outer iteration finished: nothing was saved",
              code=130)
    trainer.close()
    _print_results(history, cfg, out_dir, f"checkpoint: {checkpoint}")


def _print_results(history: list[dict], cfg, out_dir, extra: str) -> None:
    """The results table, the plots, and where everything is."""
    from cbrlhf_core.reporting import SUMMARY_COLUMNS, summary_rows, write_plots

    table = Table(title=f"{cfg.algorithm} on {cfg.env} (seed {cfg.seed})")
    for _, name, _ in SUMMARY_COLUMNS:
        table.add_column(name, justify="right")
    for row in summary_rows(history):
        table.add_row(*row)
    console.print(table)
    plot = write_plots(history, out_dir, title=f"{cfg.algorithm} on {cfg.env}")
    console.print(f"metrics: {out_dir / 'metrics.jsonl'}  {extra}"
                  + (f"  plots: {plot}" if plot else ""))

# ------------------------------------------------------------------ the labeling service
def _settings(database_url: str | None, data_dir: str | None, dev: bool):
    from pydantic import ValidationError

    from services.labeling.core.config import Settings

    kwargs: dict = {}
    if database_url:
        kwargs["database_url"] = database_url
    if data_dir:
        kwargs["data_dir"] = data_dir
    if dev:
        kwargs["dev"] = True
    try:
        return Settings(**kwargs)
    except ValidationError as exc:
        _fail("bad setting: " + "; ".join(f"{'.'.join(map(str, e['loc']))}: {e['msg']}"
                                          for e in exc.errors()))


DatabaseUrl = Annotated[str | None, typer.Option(
    help="SQLAlchemy URL (also CBRLHF_DATABASE_URL); default: SQLite in the data directory.")]
DataDir = Annotated[str | None, typer.Option(
    help="Data directory for the SQLite file and the clips (also CBRLHF_DATA_DIR).")]


@app.command()
def serve(
    host: Annotated[str, typer.Option(help="Interface to listen on.")] = "127.0.0.1",
    port: Annotated[int, typer.Option(help="TCP port.")] = 8000,
    database_url: DatabaseUrl = None,
    data_dir: DataDir = None,
    dev: Annotated[bool, typer.Option(
        "--dev", help="Local/dev mode: generate an admin token if CBRLHF_ADMIN_TOKEN is unset.")] = False,
    log_level: Annotated[str, typer.Option(help="uvicorn log level.")] = "info",
) -> None:
    """Run the labeling service (REST API under /api/v1, docs at /docs). Migrations run first."""
    import uvicorn
    from sqlalchemy.exc import SQLAlchemyError

    from services.labeling.core.config import SettingsError
    from services.labeling.limits import server_options
    from services.labeling.main import create_app, tune_gc_for_serving

    settings = _settings(database_url, data_dir, dev)
    try:
        application = create_app(settings)
    except SettingsError as exc:
        _fail(str(exc))
    except SQLAlchemyError as exc:
        _fail(f"cannot open the database {_redact(settings.resolved_database_url)}: "
              f"{type(exc.orig or exc).__name__}: {str(exc.orig or exc).strip().splitlines()[0]}")
    if settings.dev and not settings.admin_token:
        console.print(f"dev mode: the admin token is in {settings.data_dir / 'admin-token'}")
    console.print(f"labeling service on http://{host}:{port} (API docs: /docs), database "
                  f"{_redact(settings.resolved_database_url)}")
    tune_gc_for_serving()
    uvicorn.run(application, host=host, port=port, log_level=log_level,
                **server_options(settings))


def _redact(url: str) -> str:
    """A database URL without its password, for messages and logs."""
    from sqlalchemy.engine import make_url

    try:
        return make_url(url).render_as_string(hide_password=True)
    except Exception:  # noqa: BLE001 - an unparseable URL is shown as a placeholder
        return "<database url>"


db_app = typer.Typer(help="Database schema (Alembic migrations).", no_args_is_help=True)
app.add_typer(db_app, name="db")


@db_app.command("upgrade")
def db_upgrade(database_url: DatabaseUrl = None, data_dir: DataDir = None,
               revision: Annotated[str, typer.Option(help="Target revision.")] = "head") -> None:
    """Apply the migrations up to REVISION (the service also does this when it starts)."""
    from sqlalchemy.exc import SQLAlchemyError

    from services.labeling import db

    settings = _settings(database_url, data_dir, dev=True)
    engine = db.engine_for(settings)
    try:
        before = db.current_revision(engine)
        db.upgrade(engine, revision)
        after = db.current_revision(engine)
    except SQLAlchemyError as exc:
        _fail(f"cannot migrate {_redact(settings.resolved_database_url)}: {exc.orig or exc}")
    console.print(f"{_redact(settings.resolved_database_url)}: schema {before or 'empty'} -> {after}")


ApiUrl = Annotated[str, typer.Option("--api", help="URL of the labeling service.",
                                     envvar="CBRLHF_API")]
Token = Annotated[str, typer.Option(help="Bearer token (or CBRLHF_TOKEN).", envvar="CBRLHF_TOKEN")]


@app.command()
def token(
    name: Annotated[str, typer.Argument(help="Who the token is for (unique).")],
    role: Annotated[str, typer.Option(help="annotator, trainer, oracle or admin.")] = "annotator",
    experiment: Annotated[list[int] | None, typer.Option(
        help="Experiment an annotator may label (repeatable).")] = None,
    api: ApiUrl = "http://127.0.0.1:8000",
    admin_token: Annotated[str, typer.Option(help="An admin token (or CBRLHF_ADMIN_TOKEN).",
                                             envvar="CBRLHF_ADMIN_TOKEN")] = "",
) -> None:
    """Create an annotator (or trainer, oracle, admin) and print its token once."""
    from services.labeling.client import ApiError, LabelingClient

    if not admin_token:
        _fail("--admin-token (or CBRLHF_ADMIN_TOKEN) is needed to create tokens")
    with LabelingClient(api, admin_token, retry_s=5) as client:
        try:
            made = client.create_account(name, role, experiment or [])
        except ApiError as exc:
            _fail(exc.message)
    console.print(f"{made['role']} {made['name']} (id {made['id']}); token, shown only now:")
    print(made["token"])


@app.command()
def oracle(
    api: ApiUrl = "http://127.0.0.1:8000",
    token: Token = "",
    teacher: Annotated[list[str] | None, typer.Option(
        help="rational, stochastic, mistake, myopic, skip or equal (repeatable; combined).")] = None,
    beta: Annotated[float | None, typer.Option(help="Bradley-Terry rationality (stochastic).")] = None,
    mistake: Annotated[float | None, typer.Option(help="Probability of flipping an answer.")] = None,
    gamma: Annotated[float | None, typer.Option(help="Myopic discount.")] = None,
    skip_threshold: Annotated[float | None, typer.Option(help="Skip below this return.")] = None,
    equal_threshold: Annotated[float | None, typer.Option(help="Equal within this margin.")] = None,
    seed: Annotated[int, typer.Option(help="Seed of the teachers' noise.")] = 0,
    experiment: Annotated[int | None, typer.Option(help="Only this experiment.")] = None,
    max_labels: Annotated[int | None, typer.Option(help="Stop after this many labels.")] = None,
    idle_exit: Annotated[float | None, typer.Option(
        help="Stop after this many seconds with nothing to label.")] = None,
    retry: Annotated[float, typer.Option(
        help="Seconds to keep retrying while the service is unreachable.")] = 60.0,
    delay_s: Annotated[float, typer.Option(
        min=0, max=3600, help="Seconds spent on each pair before answering (a slow "
                              "annotator).")] = 0.0,
) -> None:
    """Label pending queries over HTTP with the synthetic oracle (a token with role oracle)."""
    from cbrlhf_core.feedback.oracle import teacher_from_names
    from services.labeling.client import ApiError, LabelingClient
    from services.oracle import run_oracle

    if not token:
        _fail("--token (or CBRLHF_TOKEN) is needed: a token with role oracle")
    try:
        cfg = teacher_from_names(teacher or ["rational"], beta=beta, mistake=mistake, gamma=gamma,
                                 skip_threshold=skip_threshold, equal_threshold=equal_threshold)
    except (TypeError, ValueError) as exc:
        _fail(str(exc))
    _interruptible()
    with LabelingClient(api, token, retry_s=retry) as client:
        try:
            me = client.me()
            if me["role"] != "oracle":
                _fail(f"the token belongs to {me['name']}, role {me['role']}; the oracle needs "
                      f"role oracle")
            console.print(f"oracle {me['name']} labelling at {api} ({cfg})")
            n = run_oracle(client, cfg, seed=seed, experiment=experiment, max_labels=max_labels,
                           idle_exit_s=idle_exit, delay_s=delay_s)
        except ApiError as exc:
            _fail(str(exc))
        except KeyboardInterrupt:
            n = None
    if n is not None:
        console.print(f"gave {n} label(s)")


# ------------------------------------------------------------------ the pipeline on Ray
@app.command()
@experiment_flags(_fail)
def run(
    cfg: ExperimentConfig,
    options: ExperimentOptions,
    oracle: Annotated[bool, typer.Option(
        "--oracle/--human", help="Labels from the synthetic oracle, or from people in the "
                                 "browser.")] = True,
    ray_address: Annotated[str | None, typer.Option(
        help="Join this Ray cluster (default: start a local one).")] = None,
    api: Annotated[str | None, typer.Option(
        help="Use this labeling service (default: run one in this process on SQLite).")] = None,
    token: Annotated[str | None, typer.Option(
        help="With --api: a trainer or admin token.", envvar="CBRLHF_TOKEN")] = None,
    out: Annotated[str | None, typer.Option(help="Run directory.")] = None,
    feedback: Annotated[str | None, typer.Option(
        help="sync: each outer iteration waits for its labels (Algorithm 1); async: training "
             "never waits, and each update uses the labels that have arrived. Default: async "
             "with --human, sync with the oracle.")] = None,
    oracle_annotators: Annotated[int, typer.Option(
        min=1, max=64, help="Embedded oracle: annotators labelling in parallel.")] = 1,
    oracle_delay_s: Annotated[float, typer.Option(
        min=0, max=3600, help="Embedded oracle: seconds each annotator spends on a pair "
                              "(a slow annotator).")] = 0.0,
    *,
    pipeline: PipelineOptions,
) -> None:
    """Run one experiment on Ray: rollout workers render clips, the labeling service collects
    labels (oracle or people), the trainer actor runs Algorithm 1."""
    from cbrlhf_core.config import ConfigError
    from services.rollout.gl import choose_backend, configure_gl

    explicit = any(o.startswith("feedback.mode=") for o in options.overrides)
    if feedback is not None or not (oracle or explicit):
        cfg.feedback.mode = feedback or "async"
        try:
            cfg.validate()
        except ConfigError as exc:
            _fail(f"--feedback: {exc}")

    try:
        backend = configure_gl(pipeline.gl)
    except ValueError as exc:
        _fail(str(exc))
    if api is not None and not token:
        _fail("--api needs --token (a trainer or admin token of that service)")
    if pipeline.clips and backend is None and choose_backend() is None:
        _fail("no off-screen OpenGL found for the clips: install libosmesa6 (CPU) or libegl1 "
              "(GPU), or pass --no-clips")
    from pathlib import Path

    from services.labeling.client import ApiError
    from services.pipeline import RunTarget, run_experiment
    from services.rollout.render import RenderError

    out_dir = Path(out) if out else Path("runs") / cfg.run_name
    target = RunTarget(ray_address=ray_address, api=api, token=token, human=not oracle,
                       teacher=cfg.feedback.teacher, annotators=oracle_annotators,
                       label_delay_s=oracle_delay_s)
    progress = _progress()
    task = progress.add_task("outer iterations", total=cfg.iterations, status="starting")

    def on_start(h) -> None:
        console.print(f"{cfg.algorithm} on {cfg.env}: {cfg.iterations} outer iterations, "
                      f"{cfg.feedback.pairs_per_iter} pairs each; labeling service {h.url} "
                      f"(experiment {h.experiment_id}); run directory {out_dir}")
        if h.annotator_token:
            console.print(f"label in the browser: {h.url}/  token: {h.annotator_token}")
        if h.admin_token_file:
            console.print(f"dashboard: {h.url}/dashboard.html  (admin token in {h.admin_token_file})")

    def on_progress(p: dict) -> None:
        if p.get("waiting"):
            progress.update(task, status="waiting for free CPUs on the cluster")
            return
        last = p.get("last") or {}
        labels = (f"labels {p['labels_received']} used, {p['labels_pending']} pending"
                  if "labels_pending" in p else
                  f"labels {p['labels_received']}/{p['labels_wanted']}")
        status = (f"steps {p['env_steps']}  {labels}  "
                  f"return {last.get('eval/return', float('nan')):.1f}  "
                  f"viol {last.get('eval/violation_rate', float('nan')):.2f}")
        progress.update(task, completed=p["iteration"], status=status)

    _interruptible()
    try:
        with progress:
            history = run_experiment(cfg, out_dir, target, pipeline, on_start, on_progress)
    except KeyboardInterrupt:
        _fail(f"interrupted: the same command again resumes the run in {out_dir} after its "
              f"last finished outer iteration", code=130)
    except (ApiError, RenderError) as exc:
        _fail(str(exc))
    except Exception as exc:  # noqa: BLE001 - a failed run says why, in one line
        cause = exc.__cause__ or exc
        _fail(f"the run failed: {type(cause).__name__}: {str(cause).strip().splitlines()[-1]}")
    _print_results(history, cfg, out_dir, f"tensorboard: {out_dir / 'tensorboard'}")


@app.command()
def sweep(
    config: Annotated[str, typer.Argument(help="A sweep file, e.g. configs/table1-small.yaml.")],
    out: Annotated[str | None, typer.Option(help="Sweep directory (default runs/<name>).")] = None,
    ray_address: Annotated[str | None, typer.Option(
        help="Join this Ray cluster (default: start a local one).")] = None,
    gl: Annotated[str, typer.Option(help="Off-screen GL: auto, egl or osmesa.")] = "auto",
) -> None:
    """Run a grid of (algorithm, env, seed) as concurrent trainer actors and aggregate it into
    a Table-1-style table (Markdown, CSV) and plots. Finished runs in the directory are kept."""
    import time
    from pathlib import Path

    from services.rollout.gl import configure_gl
    from services.sweep import SweepError, load_sweep, run_sweep

    try:
        configure_gl(gl)
        spec = load_sweep(config)
    except (SweepError, ValueError) as exc:
        _fail(str(exc))
    out_dir = Path(out) if out else Path("runs") / spec.name
    cells = len(spec.configs())
    console.print(f"sweep {spec.name}: {len(spec.algorithms)} algorithms x {len(spec.envs)} envs x "
                  f"{len(spec.seeds)} seeds = {cells} runs, {spec.concurrency} at a time, in {out_dir}")
    progress = _progress()
    task = progress.add_task("runs", total=cells, status="")

    def on_update(state: dict) -> None:
        active = "  ".join(f"{k} {v}" for k, v in sorted(state["active"].items()))
        failed = f"  [red]{len(state['failed'])} failed[/]" if state["failed"] else ""
        progress.update(task, completed=state["done"], status=active + failed)

    started = time.monotonic()
    _interruptible()
    try:
        with progress:
            summary = run_sweep(spec, out_dir, ray_address, on_update)
    except KeyboardInterrupt:
        _fail(f"interrupted: finished runs are kept and the others resume from their last "
              f"checkpoint when you run `cbrlhf sweep {config} --out {out_dir}` again", code=130)
    console.print(summary["markdown"])
    console.print(f"{out_dir / 'table.md'}  {out_dir / 'table.csv'}  {out_dir / 'table.png'}  "
                  f"(wall time {time.monotonic() - started:.0f} s)")
    for name, error in summary["failed"].items():
        err_console.print(f"[red]failed:[/] {name}: {error}")
    if summary["failed"]:
        raise typer.Exit(1)


def main() -> None:  # pragma: no cover
    app()


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
