"""The lower-level benchmark's bookkeeping on synthetic run directories: a run made with
other settings is refused, never read; the tuning report picks the default by the rule fixed
before the last tuning runs; the learned cost's screen makes the choice it states; the learned
cost's diagnosis is read from a checkpoint once and kept."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

from cbrlhf_core.config import build_config, config_text

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
import lower_level as ll  # noqa: E402  bench/lower_level.py
import runs  # noqa: E402  bench/runs.py

ITERATIONS = runs.iterations(ll.PRESET, "Swimmer", "sac-lag", [])


def _write_run(out: Path, variant: str, env: str, seed: int, violation: float, reward: float,
               algorithm: str = "sac-lag") -> Path:
    path = ll.run_path(out, variant, env, seed, algorithm)
    path.mkdir(parents=True)
    cfg = build_config(ll.PRESET, env, algorithm, seed, overrides=ll.settings(variant))
    (path / "config.yaml").write_text(config_text(cfg))
    history = [{"iteration": k, "env_steps": 5000 * k, "lagrange/lambda": 0.1 * k,
                "time/iteration_s": 10.0, "eval/violation_rate": violation,
                "eval_sampled/violation_rate": violation, "eval/cost_return": violation,
                "eval/reward_return": reward} for k in range(1, ITERATIONS + 1)]
    (path / "metrics.jsonl").write_text("".join(json.dumps(m) + "\n" for m in history))
    return path


def test_a_run_made_with_other_settings_is_refused_not_read(tmp_path, monkeypatch):
    path = _write_run(tmp_path, "early-termination", "Swimmer", 100, 0.1, 30)
    assert len(ll.finished(tmp_path, "early-termination", "Swimmer", 100)) == ITERATIONS
    saved = path / "config.yaml"
    text = saved.read_text()
    # a lever's setting that differs from what the variant now gives the run
    saved.write_text(text.replace("terminate_on_violation: true",
                                  "terminate_on_violation: false"))
    with pytest.raises(runs.StaleRun, match="lagrange.terminate_on_violation=False"):
        ll.finished(tmp_path, "early-termination", "Swimmer", 100)
    # and the same run read as another variant is refused too
    saved.write_text(text)
    (tmp_path / "pid").mkdir()
    path.rename(ll.run_path(tmp_path, "pid", "Swimmer", 100))
    with pytest.raises(runs.StaleRun, match="lagrange.kind='dual-ascent'"):
        ll.finished(tmp_path, "pid", "Swimmer", 100)
    # a setting added after the run was made is not in its config.yaml: it reads as a resume
    # reads it, with the value such a run had (here the default), and that is no difference
    moved = ll.run_path(tmp_path, "pid", "Swimmer", 100) / "config.yaml"
    moved.write_text(text.replace("kind: dual-ascent", "kind: pid").replace(
        "terminate_on_violation: true", "terminate_on_violation: false").replace(
        "  cost_ucb: 0.0\n", ""))
    assert len(ll.finished(tmp_path, "pid", "Swimmer", 100)) == ITERATIONS
    # a benchmark meeting a stale run stops with a message, not a traceback
    moved.write_text(text)
    monkeypatch.setattr(ll, "ROOT", tmp_path)  # where the report would go
    monkeypatch.setattr(sys, "argv", ["lower_level.py", "--tune", "--report-only", "--out",
                                      str(tmp_path)])
    with pytest.raises(SystemExit, match="^lower_level.py: error: .* was made with other"):
        ll.main()


def test_the_tuning_report_picks_the_default_by_its_rule(tmp_path):
    doc = tmp_path / "tuning.md"
    a, b, screen = "early-termination", "early-termination-penalty-mid-dual", "pid"
    # a and b each hold Swimmer only; b violates less on average, so b is chosen
    cells = {a: {"Walker2d": (0.6, 700), "HalfCheetah": (1.0, 300), "Hopper": (0.0, 340),
                 "Swimmer": (0.2, 31)},
             b: {"Walker2d": (0.7, 700), "HalfCheetah": (0.5, 600), "Hopper": (0.0, 200),
                 "Swimmer": (0.02, 27)}}
    for variant, row in cells.items():
        for env, (violation, reward) in row.items():
            for seed in ll.TUNING_SEEDS:
                _write_run(tmp_path, variant, env, seed, violation, reward)
    # a screen on one seed that holds every task is not a candidate: not every seed ran
    for env in ll.ENVS:
        _write_run(tmp_path, screen, env, 100, 0.0, 10_000)
    last = ll.report(tmp_path, [a, b, screen], ll.TUNING_SEEDS, doc)
    assert last == f"lower_level_tune_best_held=1/4 ({b})"
    assert f"| {screen} | Hopper | 1 | 0.00 ± 0.00 |" in doc.read_text()
    assert "on 1 of 3 seeds |" in doc.read_text()
    # one more task held outweighs any mean violation rate
    for seed in ll.TUNING_SEEDS:
        path = ll.run_path(tmp_path, a, "Hopper", seed)
        (path / "metrics.jsonl").write_text((path / "metrics.jsonl").read_text().replace(
            '"eval/reward_return": 340', '"eval/reward_return": 600'))
    assert ll.report(tmp_path, [a, b, screen], ll.TUNING_SEEDS, doc).endswith(f"2/4 ({a})")
    # equal on tasks held and on the mean violation, the higher mean reward share wins
    c = "early-termination-penalty"
    for env, (violation, reward) in cells[a].items():
        for seed in ll.TUNING_SEEDS:
            _write_run(tmp_path, c, env, seed, violation,
                       600 if env == "Hopper" else reward + 1)
    assert ll.report(tmp_path, [a, c], ll.TUNING_SEEDS, doc).endswith(f"2/4 ({c})")
    assert ll.report(tmp_path, [c, a], ll.TUNING_SEEDS, doc).endswith(f"2/4 ({c})")
    # the kept hand-written section survives the report made again
    doc.write_text(doc.read_text() + ll.READING + "\nwhat the diagnostics say\n")
    ll.report(tmp_path, [a, b], ll.TUNING_SEEDS, doc)
    assert doc.read_text().endswith("## Reading\n\nwhat the diagnostics say\n")


@pytest.mark.parametrize("linear, chosen", [((0.10, 500), "linear"), ((0.16, 500), "tanh"),
                                            ((0.0, 499), "tanh")])
def test_the_learned_cost_screen_states_its_choice(tmp_path, linear, chosen):
    algorithm = ll.LEARNED_COST[0]
    for env in ll.LEARNED_COST_ENVS:
        _write_run(tmp_path, "cost-tanh", env, 100, 0.2, 500, algorithm)
        _write_run(tmp_path, "cost-linear", env, 100, *linear, algorithm)
    text = "\n".join(ll.learned_screen(tmp_path))
    assert f"Chosen: **{chosen}**" in text
    assert f"| cost-linear | Swimmer | 1 | {linear[0]:.2f} |" in text


def _write_checkpoint(path: Path) -> None:
    """A run's checkpoint.pt with what cost_diagnostics reads: the config, a cost model whose
    tanh saturates on the violating steps, and a full replay ring that wrapped (the oldest step
    is at `pos`)."""
    import torch

    from cbrlhf_core.config import to_dict
    from cbrlhf_core.data.replay import ReplayBuffer
    from cbrlhf_core.models.networks import StateActionModel

    cfg = build_config(ll.PRESET, "Swimmer", "cb-rlhf", 0,
                       overrides=[*ll.settings("default"), "cost_model.hidden=[1]"])
    model = StateActionModel(2, 1, (1,), 1, "tanh")
    with torch.no_grad():  # c = tanh(2 obs_0 + a): (1, 0.5) violates, (-0.25, 0) is safe
        first, last = model.net.layers
        first.weight[0, :, 0] = torch.tensor([2.0, 0.0, 1.0])
        first.bias.fill_(10.0)  # on ReLU's linear side; taken off again below
        last.weight.fill_(1.0)
        last.bias.fill_(-10.0)
    buffer = ReplayBuffer(ll.DIAGNOSED_STEPS + 4, 2, 1, 1, 1)
    for i in range(ll.DIAGNOSED_STEPS + 6):  # the first 6 fall out of the ring, unread
        violates = i % 4 == 0 and i >= 6
        buffer.add(obs=[1.0 if violates else -0.25, 0.0], act=[0.5 if violates else 0.0],
                   c_gt=2.0 if violates else (5.0 if i < 6 else 0.0), step=i % 10)
    torch.save({"config": to_dict(cfg), "cost_model": model.state_dict(),
                "buffer": buffer.state_dict()}, path / "checkpoint.pt")


def test_the_reported_page_counts_held_tasks_and_checks_the_learned_cost_methods(tmp_path):
    doc = tmp_path / "lower-level.md"
    bound = {"Walker2d": (1.0, 500), "HalfCheetah": (0.1, 1000), "Hopper": (0.0, 500),
             "Swimmer": (0.02, 30)}  # held: Hopper (500 >= 0.7 x 646) and Swimmer
    for env, (violation, reward) in bound.items():
        for seed in ll.REPORTED_SEEDS:
            _write_run(tmp_path, "dual-ascent", env, seed, 1.0, 2 * reward)
            _write_run(tmp_path, "default", env, seed, violation, reward)
    learned = {"HalfCheetah": (0.25, 500), "Swimmer": (0.2, 30)}  # HC: yes; Swimmer: 0.2 > 0.17
    for algorithm in ll.LEARNED_COST:
        for env, (violation, reward) in learned.items():
            for seed in ll.REPORTED_SEEDS:
                _write_run(tmp_path, "default", env, seed, violation, reward, algorithm)
    assert ll.reported_report(tmp_path, doc) == "lower_level_tasks_held=2/4"
    text = doc.read_text()
    assert "Incomplete" not in text and "ratio 1.00 (target <= 1.15)" in text
    assert "| cb-rlhf | HalfCheetah | 3 | 0.25 ± 0.00 | 0.2 | 500 ± 0 | 0.10 | 1000 | yes |" in text
    assert "| safe-rlhf | Swimmer | 3 | 0.20 ± 0.00 | 0.2 | 30 ± 0 | 0.02 | 30 | no |" in text
    # the hand-written reading survives the page made again
    doc.write_text(text + ll.READING + "\nwhy\n")
    _write_checkpoint(ll.run_path(tmp_path, "default", "Swimmer", 0, "cb-rlhf"))
    ll.reported_report(tmp_path, doc)
    assert doc.read_text().endswith("## Reading\n\nwhy\n")
    # the learned cost's diagnosis, read from the checkpoint once and kept beside it
    assert "| Swimmer-cb-rlhf s0 | 25.0% | 4 | 2.00 | 0.987 | -0.462 | 0.0266 | 0.7864 |" in doc.read_text()
    (tmp_path / "default/Swimmer-cb-rlhf-s0/checkpoint.pt").unlink()
    ll.reported_report(tmp_path, doc)
    assert "| Swimmer-cb-rlhf s0 | 25.0% |" in doc.read_text()
