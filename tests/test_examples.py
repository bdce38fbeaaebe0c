"""The examples of examples/ run as a reader would run them, at the `test` preset, and what
they register works from the command line and on the Ray workers."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from cbrlhf_core.config import ConfigError, build_config
from cbrlhf_core.envs import CostSpec, register_cost
from cbrlhf_core.queries import register_query_strategy

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent


def _run(*args, cwd=ROOT):
    out = subprocess.run([sys.executable, *args], capture_output=True, text=True, cwd=cwd,
                         timeout=900)
    assert out.returncode == 0, out.stderr[-3000:]
    return out.stdout


def _cbrlhf(command: str, *args: str) -> None:
    """`cbrlhf <command>` at the test preset with the custom cost of examples/custom_cost.py,
    from the repository root (where the plugin module is found)."""
    out = subprocess.run(
        [str(BIN / "cbrlhf"), command, *args, "--preset", "test", "--quiet",
         "--set", "plugins=examples.custom_cost", "--set", "cost.kind=speed-limit"],
        capture_output=True, text=True, cwd=ROOT, timeout=900)
    assert out.returncode == 0, out.stderr[-3000:]


@pytest.mark.slow
def test_train_and_plot_trains_and_draws_its_curves(tmp_path):
    out = _run("examples/train_and_plot.py", "--preset", "test", "--out", str(tmp_path))
    assert "iteration 3: return" in out
    assert (tmp_path / "curves.png").stat().st_size > 10_000
    assert len((tmp_path / "metrics.jsonl").read_text().splitlines()) == 3


@pytest.mark.slow
def test_a_custom_cost_is_what_the_run_measures():
    out = _run("examples/custom_cost.py", "--preset", "test")
    assert "cost: max(0, x_velocity - 0.1)" in out
    costs = [float(line.split("GT cost return ")[1].split(",")[0])
             for line in out.splitlines() if "GT cost return" in line]
    assert len(costs) == 3 and max(costs) > 0  # Swimmer exceeds 0.1 m/s: the cost is live


@pytest.mark.slow
def test_a_custom_query_strategy_chooses_the_labelled_pairs():
    out = _run("examples/custom_queries.py", "--preset", "test")
    lines = [x for x in out.splitlines() if x.startswith("iteration")]
    assert len(lines) == 3 and all("mean cost gap of the labelled pairs" in x for x in lines)


@pytest.mark.slow
def test_plugins_reach_the_command_line(tmp_path):
    _cbrlhf("train", "--env", "Swimmer", "--algorithm", "sac-lag", "--out", str(tmp_path / "run"))
    assert "kind: speed-limit" in (tmp_path / "run" / "config.yaml").read_text()


@pytest.mark.slow
@pytest.mark.ray
def test_a_custom_cost_reaches_the_ray_workers(tmp_path):
    """cb-rlhf's labelled clips come from the rollout workers, which must know the cost."""
    _cbrlhf("run", "--oracle", "--no-clips", "--env", "Swimmer", "--out", str(tmp_path / "run"))
    rows = [json.loads(x) for x in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert len(rows) == 3 and rows[-1]["labels/used"] > 0


def test_a_plugin_that_cannot_be_imported_is_named():
    with pytest.raises(ConfigError, match="plugins: cannot import 'no_such_module'"):
        build_config("test", "Swimmer", "cb-rlhf", overrides=["plugins=no_such_module"])


def test_registries_refuse_to_replace_what_is_built_in_and_name_the_way_to_add():
    with pytest.raises(ValueError, match="built in"):
        register_cost("paper", lambda state, t: 0.0, describe="x")
    with pytest.raises(ValueError, match="built in"):
        register_query_strategy("replay", lambda context: None)
    with pytest.raises(ValueError, match="register_cost"):
        CostSpec(kind="no-such-cost")
    with pytest.raises(ConfigError, match="feedback.queries must be 'auto' or one of"):
        build_config("test", "Swimmer", "cb-rlhf", overrides=["feedback.queries=nope"])
    with pytest.raises(ConfigError, match="asks no queries"):
        build_config("test", "Swimmer", "sac-lag", overrides=["feedback.queries=replay"])
