"""The options of one experiment are declared once (services/run_options.py): the CLI's
flags, the sweep file's keys, the launch body and the launcher's command line all agree."""

import shlex

import pytest
import yaml
from typer.main import get_command

from cbrlhf.cli import app
from cbrlhf.labeling import schemas
from cbrlhf.labeling.launcher import command_line
from cbrlhf.labeling.models import Experiment
from cbrlhf.run_options import ExperimentOptions, PipelineOptions
from cbrlhf.sweep import SweepError, load_sweep

FLAGS = {"--env", "--algorithm", "--algo", "--device", "--preset", "--steps", "--steps-per-iter",
         "--pairs-per-iter", "--seed", "--set"}


def flags_of(name: str) -> set[str]:
    command = get_command(app).commands[name]
    return {opt for p in command.params for opt in [*p.opts, *getattr(p, "secondary_opts", [])]}


def test_train_and_run_share_the_experiment_flags_and_their_defaults():
    assert FLAGS <= flags_of("train") and FLAGS <= flags_of("run")
    defaults = {}
    for name in ("train", "run"):
        command = get_command(app).commands[name]
        defaults[name] = {p.name: p.default for p in command.params if p.opts[0] in FLAGS}
    assert defaults["train"] == defaults["run"] and defaults["train"]["preset"] == "demo"


def test_the_launcher_command_line_parses_back_into_the_same_options():
    launch = schemas.Launch(preset="test", steps=400, pairs_per_iter=4, seed=3, workers=1,
                            clips=False, label_timeout_s=30, gl="osmesa", cpus_per_worker=0.25,
                            overrides=["sac.lr=3e-4", "eval.episodes=2"])
    exp = Experiment(id=1, name="x", env="Swimmer", algorithm="pebble")
    args = shlex.split(command_line(exp, launch, "http://127.0.0.1:1", "/tmp/runs"))
    assert args[:2] == ["cbrlhf", "run"] and "--no-clips" in args
    parsed = get_command(app).commands["run"].make_context("run", args[2:])
    back = ExperimentOptions(**{k: parsed.params[k] for k in ExperimentOptions.model_fields})
    assert back == ExperimentOptions(**launch.model_dump(include=set(ExperimentOptions.model_fields)))
    assert parsed.params["algorithm"] == "pebble" and parsed.params["workers"] == 1
    pipeline = PipelineOptions(**{k: parsed.params[k] for k in PipelineOptions.model_fields})
    assert pipeline == PipelineOptions(**launch.model_dump(include=set(PipelineOptions.model_fields)))


def test_run_takes_the_pipeline_flags_and_train_does_not():
    pipeline_flags = {"--workers", "--cpus-per-worker", "--trainer-cpus", "--clips", "--no-clips",
                      "--clip-size", "--gl", "--label-timeout-s", "--label-timeout",
                      "--labels-per-query", "--tensorboard", "--no-tensorboard"}
    assert pipeline_flags <= flags_of("run")
    assert not pipeline_flags & flags_of("train")


@pytest.mark.parametrize("flags, message", [
    (["--workers", "0"], "--workers: Input should be greater than or equal to 1"),
    (["--gl", "vulkan"], "--gl: unknown GL backend 'vulkan'"),
    (["--clip-size", "100"], "--clip-size: clip width must be a multiple of 16"),
])
def test_a_bad_pipeline_flag_is_one_line_naming_it(flags, message):
    from typer.testing import CliRunner

    result = CliRunner().invoke(app, ["run", "--preset", "test", *flags])
    assert result.exit_code != 0 and message in result.output
    assert "Traceback" not in result.output


def test_a_sweep_file_holds_the_same_options(tmp_path):
    path = tmp_path / "grid.yaml"
    path.write_text(yaml.safe_dump({"algorithms": ["sac"], "envs": ["Swimmer"], "seeds": [0, 1],
                                    "preset": "test", "steps": 400,
                                    "overrides": ["eval.episodes=2"]}))
    sweep = load_sweep(path)
    assert sweep.options == ExperimentOptions(preset="test", steps=400,
                                              overrides=["eval.episodes=2"])
    assert [c.seed for c in sweep.configs()] == [0, 1]
    assert all(c.eval.episodes == 2 and c.total_steps == 400 for c in sweep.configs())
    assert sweep.pipeline == PipelineOptions(workers=1, trainer_cpus=0.5, clips=False)
    path.write_text(yaml.safe_dump({"algorithms": ["sac"], "envs": ["Swimmer"], "seeds": [0],
                                    "pipeline": {"workers": 3, "label_timeout_s": 20}}))
    assert load_sweep(path).pipeline == PipelineOptions(workers=3, trainer_cpus=0.5, clips=False,
                                                        label_timeout_s=20)
    path.write_text(yaml.safe_dump({"algorithms": ["sac"], "envs": ["Swimmer"], "seeds": [0],
                                    "set": ["eval.episodes=2"], "workers_per_run": 2}))
    with pytest.raises(SweepError, match="`set` is now `overrides`; `workers_per_run` is now "
                                         "`pipeline: workers`"):
        load_sweep(path)
    path.write_text(yaml.safe_dump({"algorithms": ["sac"], "envs": ["Swimmer"], "seeds": [0],
                                    "pipeline": {"workers": 0}}))
    with pytest.raises(SweepError, match="pipeline.workers|workers: Input should be greater"):
        load_sweep(path)
    path.write_text(yaml.safe_dump({"algorithms": ["sac"], "envs": ["Swimmer"], "seeds": [0],
                                    "preset": "huge"}))
    with pytest.raises(SweepError, match="unknown preset 'huge'"):
        load_sweep(path)
