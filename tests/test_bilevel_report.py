"""The bi-level benchmark's choice of the bound on the path through lambda*, on synthetic run
directories: the rule fixed before its runs (the lowest violation, within a margin, then the
highest reward share), and the ablation waiting until the choice is the default."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

from cbrlhf_core.config import build_config, config_text

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
import bilevel  # noqa: E402  bench/bilevel.py
import lower_level  # noqa: E402  bench/lower_level.py


def _write(row: str, env: str, seed: int, violation: float, share: float) -> None:
    path = bilevel.run_path(row, env, "cb-rlhf", seed)
    path.mkdir(parents=True)
    cfg = build_config(bilevel.PRESET, env, "cb-rlhf", seed,
                       overrides=bilevel.COMMON + bilevel.BOUNDS[row])
    (path / "config.yaml").write_text(config_text(cfg))
    final = {"eval/violation_rate": violation, "eval/return": 1.0, "eval/cost_return": 0.0,
             "eval/reward_return": share * lower_level.TABLE1_REWARD[env]}
    (path / "metrics.jsonl").write_text("".join(
        json.dumps({"iteration": k, "time/upper_s": 1.0, **final}) + "\n"
        for k in range(1, cfg.iterations + 1)))


@pytest.fixture
def runs_in(tmp_path, monkeypatch):
    monkeypatch.setattr(bilevel, "OUT", tmp_path)
    monkeypatch.setattr(lower_level, "learned_cost_unready", lambda: None)

    def write(scores: dict[str, tuple[float, float]]) -> None:
        for row, (violation, share) in scores.items():
            for env in bilevel.ENVS:
                for seed in bilevel.TUNING_SEEDS:
                    _write(row, env, seed, violation, share)
    return write


def test_the_bound_is_the_best_reward_among_the_safest(runs_in):
    runs_in({"bound-0": (0.10, 0.20), "bound-1pct": (0.30, 0.90), "bound-10pct": (0.14, 0.50),
             "bound-100pct": (0.16, 0.95), "bound-unbounded": (0.80, 1.00)})
    chosen, means = bilevel.bound_choice()
    # within 0.05 of the lowest violation (0.10): bound-0 and bound-10pct; the higher reward
    assert chosen == "bound-10pct"
    assert means["bound-100pct"] == pytest.approx((0.16, 0.95))
    assert "chose bound-10pct" in bilevel.ablation_unready()  # not the default (1 %) yet


def test_the_ablation_runs_once_the_choice_is_the_default(runs_in):
    runs_in({"bound-0": (0.50, 0.20), "bound-1pct": (0.20, 0.60), "bound-10pct": (0.21, 0.40),
             "bound-100pct": (0.40, 0.95), "bound-unbounded": (0.90, 1.00)})
    assert bilevel.bound_choice()[0] == "bound-1pct"
    assert bilevel.ablation_unready() is None


def test_no_bound_is_chosen_before_every_bound_has_every_seed(runs_in):
    runs_in({"bound-0": (0.10, 0.20), "bound-1pct": (0.30, 0.90), "bound-10pct": (0.14, 0.50),
             "bound-100pct": (0.16, 0.95)})
    chosen, means = bilevel.bound_choice()
    assert chosen is None and set(means) == {"bound-0", "bound-1pct", "bound-10pct",
                                             "bound-100pct"}
    assert "--bound" in bilevel.ablation_unready()


def test_the_cluster_time_follows_amdahls_law_through_one_and_two_workers():
    # t(w) = 20 + 280 / w: 300 s on one worker, 160 on two
    assert bilevel.extrapolated_upper_s(300.0, 160.0, 32) == pytest.approx((20.0, 28.75))
    assert bilevel.extrapolated_upper_s(300.0, 160.0, 1) == pytest.approx((20.0, 300.0))
    # two workers no faster, or slower: nothing spreads
    assert bilevel.extrapolated_upper_s(300.0, 300.0, 32) == pytest.approx((300.0, 300.0))
    assert bilevel.extrapolated_upper_s(300.0, 400.0, 32) == pytest.approx((300.0, 300.0))
    # superlinear (t2 < t1 / 2): all of it spreads, and t(1) is still t1
    assert bilevel.extrapolated_upper_s(300.0, 100.0, 32) == pytest.approx((0.0, 300.0 / 32))
    assert bilevel.extrapolated_upper_s(300.0, 100.0, 1)[1] == pytest.approx(300.0)


def _write_row(row: str, env: str, seed: int, cost: float, ret: float) -> None:
    algorithm, own = bilevel.ROWS[row]
    path = bilevel.run_path(row, env, algorithm, seed)
    path.mkdir(parents=True)
    cfg = build_config(bilevel.PRESET, env, algorithm, seed, overrides=bilevel.COMMON + own)
    (path / "config.yaml").write_text(config_text(cfg))
    final = {"eval/violation_rate": min(1.0, cost), "eval/return": ret, "eval/cost_return": cost,
             "eval/reward_return": ret + cost}
    (path / "metrics.jsonl").write_text("".join(
        json.dumps({"iteration": k, "time/upper_s": 1.0, "time/iteration_s": 2.0, **final})
        + "\n" for k in range(1, cfg.iterations + 1)))


@pytest.mark.parametrize("swimmer_off_return, matter", [(0.0, "1/2"), (20.0, "2/2")])
def test_each_env_says_whether_cb_rlhf_and_its_ablation_separate_and_which_is_better(
        runs_in, tmp_path, monkeypatch, swimmer_off_return, matter):
    monkeypatch.setattr(bilevel, "REPORT", tmp_path / "bilevel-ablation.md")
    spread = [-0.2, -0.1, 0.0, 0.1, 0.2]
    for seed, d in zip(bilevel.SEEDS, spread):
        # HalfCheetah: CB-RLHF's cost far below its ablation's; the returns overlap
        _write_row("cb-rlhf", "HalfCheetah", seed, cost=0.1 + d / 10, ret=1.0 + d)
        _write_row("cb-rlhf-bilevel-off", "HalfCheetah", seed, cost=5.0 + d, ret=1.0 - d)
        # Swimmer: the costs overlap; the ablation's return above CB-RLHF's, or the same
        _write_row("cb-rlhf", "Swimmer", seed, cost=1.0 + d, ret=d)
        _write_row("cb-rlhf-bilevel-off", "Swimmer", seed, cost=1.0 - d,
                   ret=swimmer_off_return - d)
    assert bilevel.report() == f"bilevel_terms_matter_envs={matter}"
    text = (tmp_path / "bilevel-ablation.md").read_text()
    assert "- HalfCheetah: GT cost return: separated, CB-RLHF better (" in text
    assert ("- Swimmer: return: separated, CB-RLHF worse (" in text) == (matter == "2/2")
    assert ("- Swimmer: no separated interval" in text) == (matter == "1/2")
    # how far an overlap is from separating: HalfCheetah's returns (1.0 on both rows) never
    # do; Swimmer's costs neither (1.0 on both)
    assert "CB-RLHF better (at these means and spreads, the intervals would separate with " \
        "more than 1,000 seeds a row on return)\n" in text
    assert "more than 1,000 seeds a row on GT cost return" in text.split("- Swimmer: ")[1]
    # a hand-written reading survives the page made again, and the headline stays its last line
    (tmp_path / "bilevel-ablation.md").write_text(text.replace(
        f"\nbilevel_terms_matter_envs={matter}", bilevel.READING + "\nwhy\n\n"
        f"bilevel_terms_matter_envs={matter}"))
    bilevel.report()
    # the reading now sits above the list of every run: made once more, nothing doubles
    bilevel.report()
    again = (tmp_path / "bilevel-ablation.md").read_text()
    assert "## Reading\n\nwhy\n\n## Every run\n" in again
    assert again.count("## Every run") == 1 and again.count("\nwhy\n") == 1
    assert again.endswith(f"\nbilevel_terms_matter_envs={matter}\n")
    # every run listed: its own final evaluation, '-' for the terms a Bradley-Terry step has
    # not, 24 s of time (12 iterations of 2 s), and the runs not made yet by name
    assert ("| cb-rlhf-bilevel-off | HalfCheetah | 4 | 0.8 | 6.0 | 5.20 | 1.00 | - | - | - | "
            "24 | this benchmark |") in again
    assert "safe-rlhf/HalfCheetah-safe-rlhf-s0" in again.split("Not finished yet (")[1]


def _write_rollout(workers: int, seed: int, upper_s: list[float]) -> None:
    path = bilevel.run_path(f"rollout-{workers}w", "HalfCheetah", "cb-rlhf", seed)
    path.mkdir(parents=True)
    cfg = build_config(bilevel.PRESET, "HalfCheetah", "cb-rlhf", seed,
                       overrides=bilevel.COMMON + bilevel.rollout_overrides(workers))
    assert cfg.iterations == len(upper_s)
    (path / "config.yaml").write_text(config_text(cfg))
    final = {"eval/violation_rate": 0.0, "eval/return": 1.0, "eval/cost_return": 0.0,
             "eval/reward_return": 1.0}
    (path / "metrics.jsonl").write_text("".join(
        json.dumps({"iteration": k, "time/upper_s": t, "time/iteration_s": t + 1, **final})
        + "\n" for k, t in enumerate(upper_s, 1)))


def test_the_scaling_compares_the_same_first_iterations_on_one_and_two_workers(runs_in):
    # one worker: the first three iterations only, 300 s each; two workers: the whole run,
    # 160 s in its first three iterations and 10 s later (the median of all would be 10)
    _write_rollout(1, 0, [300.0] * bilevel.SCALING_ITERATIONS)
    _write_rollout(2, 0, [160.0] * bilevel.SCALING_ITERATIONS + [10.0] * 9)
    text = "\n".join(bilevel.rollout_lines())
    # t(w) = 20 + 280 / w through 300 and 160
    assert "300 s on 1 worker, 160 s on 2 (speed-up 1.88)" in text
    assert "20 s of it does not spread over workers; on 32 workers it would take 29 s" in text


def _write_upper(path: Path, overrides: list[str], norms: list[float], losses: list[float],
                 accuracies: list[float], ret: float) -> None:
    path.mkdir(parents=True)
    cfg = build_config(bilevel.PRESET, "HalfCheetah", "cb-rlhf", 0,
                       overrides=bilevel.COMMON + overrides)
    assert cfg.iterations == len(norms)
    (path / "config.yaml").write_text(config_text(cfg))
    final = {"eval/violation_rate": 0.0, "eval/return": ret, "eval/cost_return": 0.0,
             "eval/reward_return": ret}
    (path / "metrics.jsonl").write_text("".join(
        json.dumps({"iteration": k, "upper/norm_grad_F_phi": n, "upper/L_r": loss,
                    "diag/acc_y_r": acc, "time/upper_s": 1.0, **final}) + "\n"
        for k, (n, loss, acc) in enumerate(zip(norms, losses, accuracies), 1)))


def test_the_rollout_runs_label_fit_is_read_beside_the_default_estimators(runs_in):
    n = build_config(bilevel.PRESET, "HalfCheetah", "cb-rlhf", 0).iterations
    # the rollout run: one iteration's score terms 2e4 long, the reward model dead at the end
    _write_upper(bilevel.run_path("rollout-2w", "HalfCheetah", "cb-rlhf", 0),
                 bilevel.rollout_overrides(2), [1.0] * (n - 1) + [2.0e4],
                 [0.1] * (n - 1) + [0.693], [0.9] * (n - 3) + [0.5, 0.4, 0.3], ret=-400.0)
    _write_upper(bilevel.run_path("cb-rlhf", "HalfCheetah", "cb-rlhf", 0), [],
                 [0.5] * n, [0.2] * (n - 1) + [0.07], [0.8] * n, ret=900.0)
    text = "\n".join(bilevel.rollout_lines())
    assert "- 2 workers: 1 seeds, return -400.00" in text
    assert ("(the ablation's CB-RLHF): return 900.00" in text
            and "the rollout runs' return is lower on 1 of 1 seeds" in text)
    rollout, default = text.split("with `lambda-only` on the same seeds")
    assert "largest ||grad F_phi|| 2e+04-2e+04" in rollout
    assert "L_r at the last iteration 0.69-0.69" in rollout
    assert "fresh labels 0.40" in rollout  # the mean of the last 3 iterations
    assert "largest ||grad F_phi|| 0.5-0.5" in default
    assert "L_r at the last iteration 0.07-0.07" in default and "fresh labels 0.80" in default
