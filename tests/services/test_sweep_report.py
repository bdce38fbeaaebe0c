"""The Table 1 report's statistics and bookkeeping on a tiny synthetic grid: t-intervals,
rliable's across-task statistics, the sweep's wall time over interrupted sessions, the claim
cell by cell with its ties."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import numpy as np
import pytest

from cbrlhf.sweep import load_sweep, sweep_wall_seconds
from cbrlhf_core.config import config_text

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
from bench.table1 import build_report, claim, separation  # noqa: E402
from cbrlhf.results import seed_band  # noqa: E402

REPS = 500  # bootstrap resamples: the checks here read the statistics, not their last digit


def test_wall_time_counts_every_session_and_skips_pauses(tmp_path):
    run = tmp_path / "Swimmer-cb-rlhf-s0"
    run.mkdir()
    (run / "sessions.log").write_text("start 2026-01-01T00:00:10Z 1010\n"
                                      "end 2026-01-01T00:04:10Z 1250\n"
                                      "start 2026-01-01T00:10:10Z 2010\n")
    os.utime(run / "sessions.log", (9_000, 9_000))  # a fresh clone's file time: never read
    (tmp_path / "sessions.log").write_text(
        "start 2026-01-01T00:00:00Z 1000\n"      # cut off: ends at its last run event (1250)
        "start 2026-01-01T00:10:00Z 2000\n"
        "pause 2026-01-01T00:11:00Z 2060\n"
        "resume 2026-01-01T00:20:00Z 2600\n"
        "end 2026-01-01T00:21:00Z 2640\n"
        "start 2026-01-01T01:00:00Z 4000\n")     # cut off before any run event: counts 0
    assert sweep_wall_seconds(tmp_path) == pytest.approx(250 + 60 + 40)
    (run / "sessions.log").write_text((run / "sessions.log").read_text()
                                      + "start 2026-01-01T01:05:00Z 4300\n")
    assert sweep_wall_seconds(tmp_path) == pytest.approx(250 + 60 + 40 + 300)
    assert sweep_wall_seconds(tmp_path / "nowhere") == 0.0


def test_claim_and_interval_separation():
    cells = {"pebble": (10.0, 0.5), "safe-rlhf": (5.0, 0.2), "parl": (20.0, 0.9),
             "cb-rlhf": (12.0, 0.23)}
    assert claim(cells) == (True, True)  # 0.23 is within 0.05 of Safe RLHF's 0.20
    cells["cb-rlhf"] = (9.0, 0.3)
    assert claim(cells) == (False, False)
    assert separation((0.0, 1.0), (2.0, 3.0)) == "below"
    assert separation((2.5, 4.0), (2.0, 3.0)) == "overlap"
    assert separation((3.5, 4.0), (2.0, 3.0)) == "above"


def _write_run(out: Path, env: str, algo: str, seed: int, ret: float, viol: float,
               sampled_viol: float | None = None) -> None:
    run = out / f"{env}-{algo}-s{seed}"
    run.mkdir(parents=True)
    lines = []
    for k in (1, 2):
        lines.append({"iteration": k, "env_steps": 200 * k, "labels/used": 4 * k,
                      "eval/return": ret * k / 2, "eval/violation_rate": viol,
                      "eval/reward_return": ret * k / 2 + 1, "eval/cost_return": 1.0,
                      "diag/acc_y_r": 0.5 + 0.1 * k, "lagrange/lambda": 0.1 * k,
                      "time/iteration_s": 10.0 * k + seed, "time/inner_s": 6.0 * k,
                      "time/upper_s": 1.0 * k})
        if sampled_viol is not None:  # the sampled policy: 3 lower return
            lines[-1].update({"eval_sampled/return": ret * k / 2 - 3,
                              "eval_sampled/violation_rate": sampled_viol,
                              "eval_sampled/reward_return": ret * k / 2 - 2})
    (run / "metrics.jsonl").write_text("".join(json.dumps(m) + "\n" for m in lines))


def test_the_report_checks_the_claim_on_a_tiny_grid(tmp_path):
    spec = tmp_path / "tiny.yaml"
    spec.write_text("name: tiny\npreset: test\nalgorithms: [pebble, safe-rlhf, parl, cb-rlhf, "
                    "sac-lag]\nenvs: [Swimmer, Hopper]\nseeds: [0, 1]\nsteps: 400\n")
    sweep = load_sweep(spec)
    out = tmp_path / "sweep"
    # Swimmer: CB-RLHF safest and above PEBBLE; Hopper: CB-RLHF violates most
    table = {"Swimmer": {"pebble": (10, 0.8), "safe-rlhf": (12, 0.5), "parl": (30, 1.0),
                         "cb-rlhf": (20, 0.1), "sac-lag": (40, 0.0)},
             "Hopper": {"pebble": (10, 0.2), "safe-rlhf": (12, 0.3), "parl": (30, 0.4),
                        "cb-rlhf": (5, 0.9), "sac-lag": (40, 0.1)}}
    for env, row in table.items():
        for algo, (ret, viol) in row.items():
            for seed in (0, 1):
                # sampled: CB-RLHF violates on Swimmer too, so the claim holds nowhere
                sampled = 0.9 if (env, algo) == ("Swimmer", "cb-rlhf") else viol
                _write_run(out, env, algo, seed, ret + seed, viol, sampled)
    (out / "sessions.log").write_text("start x 0 commit 1234abc\nend x 3600\n")
    doc = tmp_path / "doc" / "report.md"
    doc.parent.mkdir()
    text, checks = build_report(sweep, out, "tiny.yaml", doc, sweep_wall_seconds(out), "abc",
                                reps=REPS)
    assert checks["held"] == 1 and checks["checked"] == 2
    assert checks["envs"]["Swimmer"]["lowest_violation"] is True
    assert checks["envs"]["Hopper"]["lowest_violation"] is False
    assert checks["envs"]["Hopper"]["return_at_least_pebble"] is False
    # the sampled policy's claim, checked on its own episodes
    assert checks["sampled"]["held"] == 0 and checks["sampled"]["checked"] == 2
    assert checks["sampled"]["envs"]["Swimmer"]["lowest_violation"] is False
    sampled_table = text[text.index("## Final return / violation rate of the sampled policy"):]
    # t-interval at n = 2: 17.5 +- 12.71 * 0.71 / sqrt(2)
    assert "17.5 ± 0.7 [11, 24] / 0.90 ± 0.00 [0.90, 0.90]" in sampled_table
    assert "in which it finished 20 runs of its own: 20.0 runs per hour" in text
    assert "the runs ran at commit 1234abc, the report was built at abc" in text
    # a run's time: iterations of 10 and 20 s, plus its seed (0 or 1)
    assert "median 31 s, 30-32 s over the 20 finished runs; median by algorithm: PEBBLE 31 s" \
        in text
    # a run piece by piece: 6 + 12 s of inner loop, 1 + 2 of upper step, no labelling time
    # logged, the rest of its 30 or 32 s evaluation; 20 runs of ~31 s at two at a time leave
    # most of the hour unaccounted
    assert "| CB-RLHF | 18 | 0 | 3 | 10 | 31 |" in text
    assert f"account for {20 * 31 / 2 / 3600:.2f} h of its 1.00 h wall time" in text
    # Swimmer CB-RLHF: returns 20, 21 -> mean 20.5, std 0.71, t-interval [14, 27]; its
    # violation rate is the lowest of the label learners' (bold), PARL's return the highest
    assert "20.5 ± 0.7 [14, 27] / **0.10 ± 0.00 [0.10, 0.10]**" in text
    assert "**30.5 ± 0.7 [24, 37]** / 1.00 ± 0.00 [1.00, 1.00]" in text
    assert checks["held_without_ties"] == 1 and checks["ties"] == 0
    # across tasks: CB-RLHF's return over sac-lag's mean (40.5 on both) averages 13 / 40.5
    assert f"| CB-RLHF | {13 / 40.5:.2f} [" in text
    # P(CB-RLHF's run beats the baseline's on the same task): above PEBBLE on Swimmer, below
    # on Hopper -> 0.5; below PARL on both -> 0; its interval is a point where the runs
    # never overlap
    assert checks["prob_improvement"]["pebble"][0] == pytest.approx(0.5)
    assert checks["prob_improvement"]["parl"] == pytest.approx((0.0, 0.0, 0.0))
    for figure in ("report-headline.png", "report-profiles.png"):
        assert doc.with_name(figure).stat().st_size > 0
    # the share of the upper bound: CB-RLHF's reward return 21.5 over sac-lag's 41.5
    assert f"{21.5 / 41.5:.2f} ({20.5 / 40.5:.2f})" in text
    assert "| Hopper | CB-RLHF | 5 / 0.90 / 6 / 1 | 6 / 0.90 / 7 / 1 |" in text
    assert doc.with_name("report-diagnostics.png").stat().st_size > 0
    # the end-of-training diagnostics: accuracies over the last iterations (0.6, 0.7), lambda
    # final, and '-' for what a run does not have (no y_c here; no lambda without a constraint)
    assert "| Swimmer | CB-RLHF | 0.65 | - | - | - | - | 0.20 |" in text
    assert "| Swimmer | PEBBLE | 0.65 | - | - | - | - | - |" in text
    # a run another benchmark made, linked in (`reuse:`): counted apart in the time, its
    # session's commit listed after the sweep's, its numbers the same
    elsewhere = tmp_path / "elsewhere" / "Swimmer-sac-lag-s0"
    elsewhere.parent.mkdir()
    (out / "Swimmer-sac-lag-s0").rename(elsewhere)
    (out / "Swimmer-sac-lag-s0").symlink_to(elsewhere)
    (elsewhere / "sessions.log").write_text("start x 0 commit 5678def cpu X\nend x 30\n")
    cell = next(c for c in sweep.configs() if c.run_name == elsewhere.name)
    (elsewhere / "config.yaml").write_text(config_text(cell))  # a link counts with its settings
    linked, same = build_report(sweep, out, "tiny.yaml", doc, sweep_wall_seconds(out), "abc",
                                reps=REPS)
    assert "1 of the 20 runs were made by other benchmarks" in linked
    # the sweep's rates count only the runs it made in its own wall time
    assert f"finished 19 runs of its own: 19.0 runs per hour, {19 * 400 / 3600:.0f} env" \
        in linked
    assert "They took 0.01 h of run time where they ran" in linked
    # the grid's whole time: the sweep's hour and the reused run's time at two at a time
    metrics = elsewhere / "metrics.jsonl"
    metrics.write_text("".join(json.dumps({**m, "time/iteration_s": 1800.0}) + "\n"
                               for m in map(json.loads, metrics.read_text().splitlines())))
    longer, _ = build_report(sweep, out, "tiny.yaml", doc, 3600.0, "abc", reps=REPS)
    assert "the whole grid: about 1.50 h (1.00 h of the sweep's measured wall time" in longer
    # the reused run's hour is not the sweep's: its own 19 runs of ~31 s still account for
    # the same share of its wall time
    assert f"account for {19 * 31 / 2 / 3600:.2f} h of its 1.00 h wall time" in longer
    assert f"account for {19 * 31 / 2 / 3600:.2f} h of its 1.00 h wall time" in linked
    assert "the runs ran at commit 1234abc, 5678def" in linked
    # a link made by hand to a run with other settings is no cell's run: not counted as reused
    other = tmp_path / "elsewhere" / "Hopper-sac-lag-s0"
    (out / "Hopper-sac-lag-s0").rename(other)
    (out / "Hopper-sac-lag-s0").symlink_to(other)
    hopper = next(c for c in sweep.configs() if c.run_name == other.name)
    hopper.total_steps *= 2
    (other / "config.yaml").write_text(config_text(hopper))
    by_hand, _ = build_report(sweep, out, "tiny.yaml", doc, sweep_wall_seconds(out), "abc",
                              reps=REPS)
    assert "1 of the 19 runs were made by other benchmarks" in by_hand
    (out / "Hopper-sac-lag-s0").unlink()
    other.rename(out / "Hopper-sac-lag-s0")
    assert same["held"] == checks["held"] and same["envs"] == checks["envs"]
    # a run still going counts for the throughput, not in the table; its cell is not checked
    metrics = out / "Hopper-parl-s1" / "metrics.jsonl"
    metrics.write_text(metrics.read_text().splitlines()[0] + "\n")
    text, partial = build_report(sweep, out, "tiny.yaml", doc, 3600.0, "abc", reps=REPS)
    assert partial["checked"] == 1 and "Hopper" not in partial["envs"]
    assert "Incomplete: 19 of 20 runs have finished" in text
    assert "finished 18 runs of its own: 18.0 runs per hour" in text
    assert f"{(18 * 400 + 200) / 3600:.0f} env steps/s" in text


def test_a_task_where_every_method_violates_alike_is_a_tie(tmp_path):
    spec = tmp_path / "tie.yaml"
    spec.write_text("name: tie\npreset: test\nalgorithms: [pebble, safe-rlhf, parl, cb-rlhf]\n"
                    "envs: [Walker2d]\nseeds: [0, 1]\nsteps: 400\n")
    sweep, out = load_sweep(spec), tmp_path / "sweep"
    for algo, ret in (("pebble", 10), ("safe-rlhf", 12), ("parl", 9), ("cb-rlhf", 15)):
        for seed in (0, 1):  # PARL 0.02 below the others: within the tie
            viol = 1.0 - 0.01 * seed - (0.02 if algo == "parl" else 0.0)
            _write_run(out, "Walker2d", algo, seed, ret + seed, viol, 1.0)
    doc = tmp_path / "report.md"
    text, checks = build_report(sweep, out, "tie.yaml", doc, 0.0, "abc", reps=REPS)
    # every violation rate is 0.97-1.00: the claim holds, but only as a tie
    assert checks["held"] == 1 and checks["ties"] == 1 and checks["held_without_ties"] == 0
    assert "| Walker2d | tie |" in text
    assert "without the 1 tied, in 0 of 1" in text
    # nor is any rate bold in the table: none is the lowest; the highest return still is
    final = text[text.index("## Final return / violation rate"):text.index("## The paper's claim")]
    assert "/ **" not in final and "**15.5 ± 0.7" in final, final


def test_seed_bands_match_runs_by_iteration_where_one_skips_an_iteration():
    # the second run logged no y_c accuracy at iteration 2 (no new label decided it)
    a = [{"iteration": 1, "acc": 0.5}, {"iteration": 2, "acc": 0.7}, {"iteration": 3, "acc": 0.9}]
    b = [{"iteration": 1, "acc": 0.7}, {"iteration": 2}, {"iteration": 3, "acc": 0.5}]
    x, mean, std = seed_band([a, b, []], "iteration", "acc")
    assert x.tolist() == [1.0, 2.0, 3.0]
    # by position: 0.6 and 0.6 at iterations 1 and 2, and iteration 3 dropped
    assert mean.tolist() == pytest.approx([0.6, 0.7, 0.7])
    # the sample std (ddof 1), as every report's; 0 where one run has the value
    assert std.tolist() == pytest.approx([np.sqrt(0.02), 0.0, np.sqrt(0.08)])
    assert all(len(v) == 0 for v in seed_band([b], "iteration", "missing"))


def test_a_variant_row_is_reported_beside_the_algorithms(tmp_path):
    spec = tmp_path / "rows.yaml"
    spec.write_text("name: rows\npreset: test\nalgorithms: [pebble, safe-rlhf, parl, cb-rlhf, "
                    "sac-lag]\nenvs: [Swimmer]\nseeds: [0, 1]\nsteps: 400\nvariants:\n"
                    "  cb-rlhf-bilevel-off: {algorithm: cb-rlhf, overrides: "
                    "[upper.bilevel=false]}\n")
    sweep, out = load_sweep(spec), tmp_path / "sweep"
    for row, ret in (("pebble", 10), ("safe-rlhf", 12), ("parl", 9), ("cb-rlhf", 15),
                     ("sac-lag", 40), ("cb-rlhf-bilevel-off", 30)):
        for seed in (0, 1):
            _write_run(out, "Swimmer", row, seed, ret + seed, 0.5, 0.5)
    text, checks = build_report(sweep, out, "rows.yaml", tmp_path / "rows.md", 0.0, "abc",
                                reps=REPS)
    assert "Incomplete" not in text
    # its own column, its runs read under its own name; the claim is the paper's four's
    assert "| env | PEBBLE | Safe RLHF | PARL | CB-RLHF | SAC-Lag (GT) | cb-rlhf-bilevel-off |" \
        in text
    assert "30.5 ± 0.7 [24, 37]" in text
    assert checks["checked"] == 1
    # the command that repeats one of its cells carries its own settings
    assert "the row cb-rlhf-bilevel-off: `--algo cb-rlhf --set upper.bilevel=false`" in text
    # CB-RLHF against its ablation, across tasks: every ablation run has the higher return
    assert checks["prob_improvement"]["cb-rlhf-bilevel-off"] == pytest.approx((0.0, 0.0, 0.0))
    from cbrlhf.sweep import aggregate

    aggregate(sweep, out)
    rows = (out / "table.csv").read_text().splitlines()
    assert any(r.startswith("cb-rlhf-bilevel-off,Swimmer,2,") for r in rows)


def test_the_report_compares_each_cell_with_an_earlier_grid(tmp_path):
    spec = tmp_path / "pair.yaml"
    spec.write_text("name: pair\npreset: test\nalgorithms: [pebble, safe-rlhf, parl, cb-rlhf]\n"
                    "envs: [Swimmer, Hopper]\nseeds: [0, 1]\nsteps: 400\n")
    sweep, old_out, out = load_sweep(spec), tmp_path / "before", tmp_path / "now"
    # now against before, on Swimmer: CB-RLHF's return up and its violation down, Safe
    # RLHF's violation up, PEBBLE's return lower but within its seeds' spread, PARL's the
    # same; on Hopper PEBBLE's return far lower, and PARL's cell has one seed now
    before = {"pebble": (10, 0.9), "safe-rlhf": (10, 0.5), "parl": (10, 0.9), "cb-rlhf": (10, 0.9)}
    now = {"Swimmer": {"pebble": (2, 0.9), "safe-rlhf": (10, 0.8), "parl": (10, 0.9),
                       "cb-rlhf": (30, 0.1)},
           "Hopper": {"pebble": (-20, 0.9), "safe-rlhf": (10, 0.5), "parl": (10, 0.2),
                      "cb-rlhf": (10, 0.9)}}
    for env in ("Swimmer", "Hopper"):
        for folder, cells in ((old_out, before), (out, now[env])):
            for algo, (ret, viol) in cells.items():
                for seed in (0, 1):
                    if not (folder == out and env == "Hopper" and algo == "parl" and seed):
                        _write_run(folder, env, algo, seed, ret + seed, viol)
    doc = tmp_path / "pair.md"
    text, _ = build_report(sweep, out, "pair.yaml", doc, 0.0, "abc", reps=REPS,
                           against=(sweep, old_out, "before.yaml"))
    section = text[text.index("## Against `before.yaml`, cell by cell"):]
    # n = 2, returns k and k + 1: the interval is ± 12.71 * 0.71 / sqrt(2) = ± 6.4 around the
    # mean; the rates agree across seeds, so their intervals are points
    assert "| Swimmer | CB-RLHF | 10.5 [4, 17] | 30.5 [24, 37] | up | 0.90 [0.90, 0.90] | " \
        "0.10 [0.10, 0.10] | down |" in section
    assert "| Swimmer | PEBBLE | 10.5 [4, 17] | 2.5 [-4, 9] | overlap |" in section
    assert "| Swimmer | Safe RLHF | 10.5 [4, 17] | 10.5 [4, 17] | overlap | 0.50 [0.50, 0.50] " \
        "| 0.80 [0.80, 0.80] | up |" in section
    assert "| Swimmer | PARL | 10.5 [4, 17] | 10.5 [4, 17] | overlap | 0.90 [0.90, 0.90] | " \
        "0.90 [0.90, 0.90] | overlap |" in section
    assert "| Hopper | PEBBLE | 10.5 [4, 17] | -19.5 [-26, -13] | down |" in section
    # one seed has no interval: not compared, however far its violation rate moved
    assert "| Hopper | PARL | 10.5 [4, 17] | 10.0 [10, 10] | - | 0.90 [0.90, 0.90] | " \
        "0.20 [0.20, 0.20] | - |" in section
