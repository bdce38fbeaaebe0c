"""The `cbrlhf` command line."""

from __future__ import annotations

import json
import sys
from typing import Annotated

import typer
from rich.console import Console
from rich.table import Table

from cbrlhf.cli_options import experiment_flags
from cbrlhf.run_options import ExperimentOptions, GivenFlags, PipelineOptions
from cbrlhf_core.config import ExperimentConfig

app = typer.Typer(
    help="cbrlhf: constrained RL from human feedback (CB-RLHF and its baselines).",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
console = Console()
err_console = Console(stderr=True)


class Progress:
    """The progress of every long command: what it counts, n/N, the time, and a status line
    the command keeps current. On a terminal a live bar; elsewhere (output to a file, nohup,
    SLURM, a Ray job's log) one plain line each time the count moves, with the same fields;
    nothing with `quiet`."""

    def __init__(self, description: str, total: int, completed: int = 0, quiet: bool = False):
        import time

        self.description, self.total, self.quiet = description, total, quiet
        self.completed, self.started = completed, time.monotonic()
        self.live = None
        if not quiet and console.is_terminal:
            from rich.progress import BarColumn, MofNCompleteColumn, TextColumn, TimeElapsedColumn
            from rich.progress import Progress as Bar

            self.live = Bar(TextColumn("[bold]{task.description}"), BarColumn(),
                            MofNCompleteColumn(), TimeElapsedColumn(),
                            TextColumn("{task.fields[status]}"), console=console)
            self.task = self.live.add_task(description, total=total, completed=completed,
                                           status="")

    def __enter__(self) -> Progress:
        if self.live is not None:
            self.live.__enter__()
        return self

    def __exit__(self, *exc) -> None:
        if self.live is not None:
            self.live.__exit__(*exc)

    def update(self, completed: int, status: str) -> None:
        import time

        if self.live is not None:
            self.live.update(self.task, completed=completed, status=status)
        elif not self.quiet and completed != self.completed:
            elapsed = time.strftime("%H:%M:%S", time.gmtime(time.monotonic() - self.started))
            console.print(f"{self.description} {completed}/{self.total}  {elapsed}  {status}",
                          soft_wrap=True, highlight=False)
        self.completed = completed


Quiet = Annotated[bool, typer.Option(
    "--quiet", "-q", help="No progress and no per-iteration lines: errors and the results only.")]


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
    samples: Annotated[str | None, typer.Option(
        help="Also run the studies (sampled estimators, clips after a lead-in) at these pair "
             "counts, e.g. 100,1000.")] = None,
    studies: Annotated[bool, typer.Option(
        "--studies", help="Also run the studies, at 100,1000,10000 pairs.")] = False,
    as_json: Annotated[bool, typer.Option("--json", help="Print one JSON object.")] = False,
) -> None:
    """Check the hypergradients (eq. 7-10) against finite differences on a tabular CMDP.

    Exits non-zero when an exact relative error exceeds 1e-6."""
    from cbrlhf_core.gradcheck import STUDY_NOTES, STUDY_SAMPLES, GradcheckSettings, run_gradcheck

    try:
        if samples is None:
            counts = STUDY_SAMPLES if studies else ()
        else:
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
        if "studies" in result:
            est = Table(title="study: sampled estimators, relative error of (H_phi, H_psi) vs "
                              "exact")
            est.add_column("estimator")
            for n in counts:
                est.add_column(f"{n} pairs")
            for name, errs in result["studies"]["sampled"]["estimators"].items():
                est.add_row(name, *(f"{errs[str(n)]:.3f}" for n in counts))
            console.print(est)
            console.print(STUDY_NOTES["sampled"], highlight=False)
            lead = Table(title="study: clips after a lead-in of unrecorded steps, hypergradient "
                               "vs finite differences, by what the score sum covers")
            for col in ("lead-in steps", "scores summed over", "exact",
                        *(f"{n} pairs" for n in counts)):
                lead.add_column(col)
            for start, errs in result["studies"]["lead_in"].items():
                for name, fmt in (("lead-in and clip", ".2e"), ("clip only", ".3f")):
                    lead.add_row(start, name, format(errs[name], fmt),
                                 *(f"{errs['sampled, ' + name][str(n)]:.3f}" for n in counts))
            console.print(lead)
            console.print(STUDY_NOTES["lead_in"], highlight=False)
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
    given: GivenFlags,
    out: Annotated[str | None, typer.Option(help="Run directory (metrics, checkpoint, plots).")] = (
        None),
    resume: Annotated[bool, typer.Option(
        help="Continue the run in --out from its checkpoint (more --steps extend it).")] = False,
    quiet: Quiet = False,
) -> None:
    """Run one experiment in this process with the synthetic oracle (no Ray, no HTTP)."""
    from pathlib import Path

    from cbrlhf.sweep import log_session
    from cbrlhf_core.config import ConfigError
    from cbrlhf_core.feedback import SyntheticOracle
    from cbrlhf_core.trainer import Trainer

    out_dir = Path(out) if out else Path("runs") / given.run_name
    cfg, checkpoint = _open_run_dir(out_dir, given.on if resume else cfg, resume)
    oracle = SyntheticOracle(cfg.feedback.teacher, seed=cfg.seed)
    progress = Progress("outer iterations", cfg.iterations, quiet=quiet)

    def on_iteration(m: dict) -> None:
        progress.update(m["iteration"], _iteration_status(m))

    try:
        if checkpoint is not None:
            trainer = Trainer.resume(checkpoint, oracle, out_dir=out_dir, config=cfg,
                                     on_iteration=on_iteration)
        else:
            trainer = Trainer(cfg, oracle, out_dir=out_dir, on_iteration=on_iteration)
    except ConfigError as exc:  # e.g. async feedback, which the in-process oracle cannot give
        _fail(str(exc))
    progress.completed = trainer.iteration
    if not quiet:
        console.print(f"{cfg.algorithm} on {cfg.env}: {cfg.iterations} outer iterations of "
                      f"{cfg.steps_per_iter} env steps, {cfg.feedback.pairs_per_iter} pairs "
                      f"each; device {trainer.device}; run directory {out_dir}")
    _interruptible()
    checkpoint = out_dir / "checkpoint.pt"
    log_session(out_dir, "start")  # which code, on which processor, worked on the run when
    try:
        with progress:
            progress.update(trainer.iteration, "")
            history = trainer.run()
    except KeyboardInterrupt:
        log_session(out_dir, "end")
        trainer.close()
        if checkpoint.is_file():  # written at the end of every outer iteration
            _fail(f"interrupted: `cbrlhf train --out {out_dir} --resume` continues the run after "
                  f"its last finished outer iteration", code=130)
        _fail("interrupted before the first outer iteration finished: nothing was saved",
              code=130)
    log_session(out_dir, "end")
    trainer.close()
    _print_results(history, cfg, out_dir, f"checkpoint: {checkpoint}  "
                                          f"tensorboard: {out_dir / 'tensorboard'}")


def _open_run_dir(out_dir, requested, resume: bool):
    """(the config to run, the checkpoint to resume or None) for `out_dir`, or the command
    ends saying why (checkpoint.open_run_dir); a resume says what it changed."""
    from cbrlhf_core.checkpoint import open_run_dir
    from cbrlhf_core.config import ConfigError

    try:
        cfg, checkpoint, changes = open_run_dir(out_dir, requested, resume)
    except ConfigError as exc:
        _fail(str(exc))
    for change in changes:
        console.print(f"resuming with {change}")
    return cfg, checkpoint


def _iteration_status(m: dict) -> str:
    """One outer iteration's line: what to look at first."""
    return (f"steps {m['env_steps']}  labels {m['labels/used']}  "
            f"return {m.get('eval/return', float('nan')):.1f}  "
            f"viol {m.get('eval/violation_rate', float('nan')):.2f}  "
            f"lambda {m.get('lagrange/lambda', 0.0):.3f}")


def _print_results(history: list[dict], cfg, out_dir, extra: str) -> None:
    """The results table, the plots, and where everything is."""
    from cbrlhf_core.reporting import SUMMARY_COLUMNS, summary_rows, write_plots

    # no padding at the edges and no wrapping: the eight columns fit a terminal of 80
    table = Table(title=f"{cfg.algorithm} on {cfg.env} (seed {cfg.seed})", pad_edge=False)
    for _, name, _ in SUMMARY_COLUMNS:
        table.add_column(name, justify="right", no_wrap=True)
    for row in summary_rows(history):
        table.add_row(*row)
    console.print(table)
    plot = write_plots(history, out_dir, title=f"{cfg.algorithm} on {cfg.env}")
    console.print(f"metrics: {out_dir / 'metrics.jsonl'}  {extra}"
                  + (f"  plots: {plot}" if plot else ""))

@app.command("eval")
def evaluate(
    run_dir: Annotated[str, typer.Argument(help="A run directory (with checkpoint.pt).")],
    episodes: Annotated[int | None, typer.Option(
        min=1, max=100_000, help="Episodes (default: as many as the run's last evaluation).")] = None,
    sampled: Annotated[bool, typer.Option(help="Also evaluate the sampled policy.")] = True,
    video: Annotated[str | None, typer.Option(
        help="Render the first deterministic episode to this MP4 file.")] = None,
    clip_size: Annotated[int, typer.Option(help="The video's width and height in pixels.")] = 256,
    gl: Annotated[str, typer.Option(help="Off-screen GL for --video: auto, egl or osmesa.")] = (
        "auto"),
) -> None:
    """Evaluate a run's checkpoint on the ground truth, as the run's own evaluations do (the
    same seeds: a finished run's last row comes out again), and render an episode."""
    from pathlib import Path

    from cbrlhf_core.evaluation import checkpoint_policy, evaluate_policy

    checkpoint = Path(run_dir) / "checkpoint.pt"
    if not checkpoint.is_file():
        _fail(f"there is no checkpoint at {checkpoint}")
    if video:
        from cbrlhf.rollout.gl import configure_gl

        try:  # before MuJoCo's renderer is first imported, which reads MUJOCO_GL once
            configure_gl(gl)
        except ValueError as exc:
            _fail(str(exc))
    cfg, actor, iteration = checkpoint_policy(checkpoint)
    ev = cfg.eval
    count = episodes or (ev.final_episodes if iteration == cfg.iterations and ev.final_episodes
                         else ev.episodes)
    envs: list = []
    metrics, runs = evaluate_policy(envs, actor, cfg, count, iteration, sampled=sampled)
    for env in envs:
        env.close()
    table = Table(title=f"{cfg.algorithm} on {cfg.env} (seed {cfg.seed}) after iteration "
                        f"{iteration} of {cfg.iterations}, {count} episodes")
    # short headers, so that no value has to wrap in an 80-column terminal
    for col in ("policy", "return", "GT reward", "GT cost", "violation", "length"):
        table.add_column(col, justify="right", no_wrap=True)
    for policy, prefix in (("deterministic", "eval/"), ("sampled", "eval_sampled/")):
        if f"{prefix}return" in metrics:
            m = {k.removeprefix(prefix): v for k, v in metrics.items() if k.startswith(prefix)}
            table.add_row(policy, f"{m['return']:.1f} ± {m['return_std']:.1f}",
                          f"{m['reward_return']:.1f}", f"{m['cost_return']:.2f}",
                          f"{m['violation_rate']:.2f}", f"{m['episode_length']:.0f}")
    console.print(table)
    if video:
        _render_episode(cfg, actor, Path(video), clip_size)


def _render_episode(cfg, actor, path, size: int) -> None:
    """The first deterministic evaluation episode as an MP4."""
    from cbrlhf.rollout.render import ClipRenderer, RenderError, RenderSettings
    from cbrlhf_core.evaluation import EVAL_SEED
    from cbrlhf_core.rollout import actor_policy, make_experiment_env, rollout_clips

    try:
        settings = RenderSettings(width=size, height=size)
        renderer = ClipRenderer(cfg.env, settings)
    except (ValueError, RenderError) as exc:
        _fail(str(exc))
    env = make_experiment_env(cfg)
    # a clip of the whole episode: no lead-in, the mean action, the evaluation's first seed
    (episode,) = rollout_clips([env], actor_policy(actor), [EVAL_SEED + cfg.seed],
                               clip_length=cfg.eval.max_steps, start_max=0, policy_version=0,
                               env_name=cfg.env)
    env.close()
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(renderer.clip(episode))
    renderer.close()
    console.print(f"video: {path} ({len(episode)} steps, return "
                  f"{episode.rewards.sum() - episode.costs.sum():.1f}, cost "
                  f"{episode.costs.sum():.2f})")


config_app = typer.Typer(help="Experiment settings.", no_args_is_help=True)
app.add_typer(config_app, name="config")


@config_app.command("show")
@experiment_flags(_fail)
def config_show(cfg: ExperimentConfig, options: ExperimentOptions) -> None:
    """Print every setting of the experiment the same flags give `train` and `run`, as YAML
    (what a run directory's config.yaml holds)."""
    from cbrlhf_core.config import config_text

    print(config_text(cfg), end="")


# ------------------------------------------------------------------ the labeling service
def _settings(database_url: str | None, data_dir: str | None, dev: bool):
    from pydantic import ValidationError

    from cbrlhf.labeling.core.config import Settings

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

    from cbrlhf.labeling.core.config import SettingsError
    from cbrlhf.labeling.limits import server_options
    from cbrlhf.labeling.main import create_app, tune_gc_for_serving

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

    from cbrlhf.labeling import db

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
        help="Experiment an annotator may label, or a trainer or oracle is limited to "
             "(repeatable; none: a trainer or oracle sees every experiment).")] = None,
    api: ApiUrl = "http://127.0.0.1:8000",
    admin_token: Annotated[str, typer.Option(help="An admin token (or CBRLHF_ADMIN_TOKEN).",
                                             envvar="CBRLHF_ADMIN_TOKEN")] = "",
) -> None:
    """Create an annotator (or trainer, oracle, admin) and print its token once."""
    from cbrlhf.labeling.client import ApiError, LabelingClient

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
    from cbrlhf.labeling.client import ApiError, LabelingClient
    from cbrlhf.oracle import run_oracle
    from cbrlhf_core.feedback.oracle import teacher_from_names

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
    given: GivenFlags,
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
    resume: Annotated[bool, typer.Option(
        help="Continue the run in --out from its checkpoint (more --steps extend it).")] = False,
    quiet: Quiet = False,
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
    from cbrlhf.rollout.gl import choose_backend, configure_gl
    from cbrlhf_core.config import ConfigError

    explicit = any(o.startswith("feedback.mode=") for o in options.overrides)

    def feedback_mode(c: ExperimentConfig) -> ExperimentConfig:
        """--feedback, and --human's default (async) where neither it nor --set gives one."""
        if feedback is not None or not (oracle or explicit):
            c.feedback.mode = feedback or "async"
            try:
                c.validate()
            except ConfigError as exc:
                raise ConfigError(f"--feedback: {exc}") from None
        return c

    try:
        cfg = None if resume else feedback_mode(cfg)
    except ConfigError as exc:
        _fail(str(exc))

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

    from cbrlhf.labeling.client import ApiError
    from cbrlhf.pipeline import RunTarget, run_experiment
    from cbrlhf.rollout.render import RenderError
    from cbrlhf_core.trainer import unanswered_warning  # after configure_gl: it loads MuJoCo

    out_dir = Path(out) if out else Path("runs") / given.run_name
    cfg, checkpoint = _open_run_dir(
        out_dir, (lambda saved: feedback_mode(given.on(saved))) if resume else cfg, resume)
    target = RunTarget(ray_address=ray_address, api=api, token=token, human=not oracle,
                       teacher=cfg.feedback.teacher, annotators=oracle_annotators,
                       label_delay_s=oracle_delay_s)
    progress = Progress("outer iterations", cfg.iterations, quiet=quiet)

    def on_start(h) -> None:
        if quiet:
            return
        console.print(f"{cfg.algorithm} on {cfg.env}: {cfg.iterations} outer iterations, "
                      f"{cfg.feedback.pairs_per_iter} pairs each; labeling service {h.url} "
                      f"(experiment {h.experiment_id}); run directory {out_dir}")
        if h.annotator_token:
            console.print(f"label in the browser: {h.url}/  token: {h.annotator_token}")
        if h.admin_token_file:
            console.print(f"dashboard: {h.url}/dashboard.html  (admin token in {h.admin_token_file})")

    warned: set[int] = set()

    def on_progress(p: dict) -> None:
        if p.get("waiting"):
            progress.update(progress.completed, "waiting for free CPUs on the cluster")
            return
        last = p.get("last") or {}
        warning = unanswered_warning(last) if last else None
        if warning and not quiet and last["iteration"] not in warned:
            warned.add(last["iteration"])
            err_console.print(f"[yellow]warning:[/] {warning}", highlight=False)
        labels = (f"labels {p['labels_received']} used, {p['labels_pending']} pending"
                  if "labels_pending" in p else
                  f"labels {p['labels_received']}/{p['labels_wanted']}")
        status = (f"steps {p['env_steps']}  {labels}  "
                  f"return {last.get('eval/return', float('nan')):.1f}  "
                  f"viol {last.get('eval/violation_rate', float('nan')):.2f}")
        progress.update(p["iteration"], status)

    _interruptible()
    try:
        with progress:
            history = run_experiment(cfg, out_dir, target, pipeline, on_start, on_progress,
                                     resume=checkpoint is not None)
    except KeyboardInterrupt:
        _fail(f"interrupted: the same command with --resume continues the run in {out_dir} "
              f"after its last finished outer iteration", code=130)
    except (ApiError, RenderError) as exc:
        _fail(str(exc))
    except Exception as exc:  # noqa: BLE001 - a failed run says why, in one line
        cause = exc.__cause__ or exc
        _fail(f"the run failed: {type(cause).__name__}: {str(cause).strip().splitlines()[-1]}")
    _print_results(history, cfg, out_dir, f"tensorboard: {out_dir / 'tensorboard'}")
    unanswered = [m["iteration"] for m in history if unanswered_warning(m)]
    if unanswered and history[-1]["labels/used"] == 0:
        err_console.print(f"[yellow]warning:[/] no label arrived in this run (iterations "
                          f"{', '.join(map(str, unanswered))} waited for answers): the reward "
                          f"model was never fitted, and the policy trained on an unfitted "
                          f"reward; --set feedback.wait_first_label=true waits for the first "
                          f"label", highlight=False)
    elif unanswered:
        err_console.print(f"[yellow]warning:[/] {len(unanswered)} of {len(history)} iterations "
                          f"got no label (iterations {', '.join(map(str, unanswered))})",
                          highlight=False)


@app.command()
def sweep(
    config: Annotated[str, typer.Argument(help="A sweep file, e.g. configs/table1-small.yaml.")],
    out: Annotated[str | None, typer.Option(help="Sweep directory (default runs/<name>).")] = None,
    ray_address: Annotated[str | None, typer.Option(
        help="Join this Ray cluster (default: start a local one).")] = None,
    gl: Annotated[str, typer.Option(help="Off-screen GL: auto, egl or osmesa.")] = "auto",
    quiet: Quiet = False,
) -> None:
    """Run a grid of (algorithm, env, seed) as concurrent trainer actors and aggregate it into
    a Table-1-style table (Markdown, CSV) and plots. Finished runs in the directory are kept."""
    import time
    from pathlib import Path

    from cbrlhf.rollout.gl import configure_gl
    from cbrlhf.sweep import SweepError, load_sweep, run_sweep

    try:
        configure_gl(gl)
        spec = load_sweep(config)
    except (SweepError, ValueError) as exc:
        _fail(str(exc))
    out_dir = Path(out) if out else Path("runs") / spec.name
    cells = len(spec.configs())
    variants = f" + {len(spec.variants)} variants" if spec.variants else ""
    console.print(f"sweep {spec.name}: {len(spec.algorithms)} algorithms{variants} x "
                  f"{len(spec.envs)} envs x {len(spec.seeds)} seeds = {cells} runs, "
                  f"{spec.concurrency} at a time, in {out_dir}")
    for folder in spec.missing_reuse():
        err_console.print(f"[yellow]reuse:[/] {folder} does not exist: no run is reused from it")
    progress = Progress("runs", cells, quiet=quiet)

    def on_update(state: dict) -> None:
        active = "  ".join(f"{k} {v}" for k, v in sorted(state["active"].items()))
        failed = f"  [red]{len(state['failed'])} failed[/]" if state["failed"] else ""
        progress.update(state["done"], active + failed)

    started = time.monotonic()
    _interruptible()
    try:
        with progress:
            summary = run_sweep(spec, out_dir, ray_address, on_update)
    except KeyboardInterrupt:
        _fail(f"interrupted: finished runs are kept and the others resume from their last "
              f"checkpoint when you run `cbrlhf sweep {config} --out {out_dir}` again", code=130)
    console.print(summary["markdown"])
    if summary["reused"]:
        console.print(f"{len(summary['reused'])} of {cells} runs reused from "
                      f"{', '.join(sorted({str(Path(p).parent) for p in summary['reused'].values()}))}")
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
