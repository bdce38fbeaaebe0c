"""Sync against async feedback with slow annotators: the same budget run by `cbrlhf run` on
the embedded default, labelled by the embedded oracle with a delay per pair and 1 or 3
annotators in parallel.

    python bench/async_feedback.py [--delays 3 0.3 --annotators 1 3 --seeds 0 1
                                    --out bench/results/async-feedback]

Per run: the wall time of the whole command, the share of the trainer's time spent waiting
for labels (time/feedback_wait_s over the iterations' time), labels used, and the final
evaluation (return, violation rate). Runs go one at a time, since the figure is time: a run
interrupted midway is started again from scratch (its wall time would be wrong), a finished
one is kept (OUT/<cell>/result.json). The table goes to docs/results/async-feedback.md, the
figure to docs/img/async-feedback.png; the last line printed is
`async_idle_share=<async>/<sync>` for one annotator.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import machine  # bench/machine.py, beside this script
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
REPORT = ROOT / "docs/results/async-feedback.md"
FIGURE = ROOT / "docs/img/async-feedback.png"
# the budget, fixed before any run: the demo preset on Swimmer, 6 outer iterations of 1,500
# env steps, 20 pairs each, no clips (the oracle reads the ground truth)
BUDGET = ["--env", "Swimmer", "--algo", "cb-rlhf", "--preset", "demo", "--steps", "9000",
          "--pairs-per-iter", "20", "--no-clips", "--workers", "1", "--no-tensorboard"]


def cell(mode: str, annotators: int, delay: float, seed: int) -> str:
    return f"{mode}-a{annotators}-d{delay:g}-s{seed}"


def run_one(out: Path, mode: str, annotators: int, seed: int, delay: float) -> dict:
    where = out / cell(mode, annotators, delay, seed)
    done = where / "result.json"
    if done.exists():
        kept = json.loads(done.read_text())
        return summarize(where, mode, annotators, seed, delay, kept["wall_s"])
    shutil.rmtree(where, ignore_errors=True)  # a half-run's wall time means nothing
    where.mkdir(parents=True)
    cmd = [str(Path(sys.executable).parent / "cbrlhf"), "run", *BUDGET, "--seed", str(seed),
           "--feedback", mode, "--oracle-annotators", str(annotators),
           "--oracle-delay-s", str(delay), "--out", str(where / "run")]
    started = time.monotonic()
    with open(where / "run.log", "w") as log:
        code = subprocess.call(cmd, stdout=log, stderr=subprocess.STDOUT, cwd=ROOT)
    wall = time.monotonic() - started
    if code != 0:
        raise SystemExit(f"{cell(mode, annotators, delay, seed)} failed ({code}); see {where / 'run.log'}")
    result = summarize(where, mode, annotators, seed, delay, wall)
    done.write_text(json.dumps(result, indent=1))
    return result


def summarize(where: Path, mode: str, annotators: int, seed: int, delay: float,
              wall: float) -> dict:
    """One run's figures from its metrics.jsonl and its measured wall time."""
    rows = [json.loads(x) for x in (where / "run" / "metrics.jsonl").read_text().splitlines()]
    trainer_s = sum(m["time/iteration_s"] for m in rows)
    wait_s = sum(m.get("time/feedback_wait_s", 0.0) for m in rows)
    last = rows[-1]
    return {"mode": mode, "annotators": annotators, "seed": seed, "delay_s": delay,
            "wall_s": wall, "trainer_s": trainer_s, "wait_s": wait_s,
            "feedback_s": sum(m["time/feedback_s"] for m in rows),
            "idle_share": wait_s / trainer_s, "labels_used": last["labels/used"],
            "labels_asked": sum(m["labels/asked"] for m in rows),
            "withdrawn": sum(m.get("labels/withdrawn", 0.0) for m in rows),
            "return": last["eval/return"], "violation_rate": last["eval/violation_rate"],
            "reward_return": last["eval/reward_return"], "cost_return": last["eval/cost_return"]}


def mean_std(values) -> str:
    v = np.asarray(values, float)
    return f"{v.mean():.3g} ± {v.std():.2g}" if len(v) > 1 else f"{v.mean():.3g}"


def report(results: list[dict]) -> str:
    lines = ["# Sync against async feedback with slow annotators", "",
             "Made by `python bench/async_feedback.py` (`docs/pipeline.md` says what each mode "
             "does). The budget, the same for every run: cb-rlhf on Swimmer, the `demo` preset "
             "at 9,000 env steps (6 outer iterations of "
             "1,500), 20 pairs asked per iteration, the embedded oracle answering after a delay "
             "per pair, 1 or 3 annotators in parallel. A 3 s delay makes labelling an "
             "iteration's pairs about 10 times as long as its training here; 0.3 s makes them "
             "about equal. The whole command's wall time includes starting Ray and the service.",
             "",
             "Trainer idle is the share of the trainer's time spent waiting for labels "
             "(`time/feedback_wait_s` over `time/iteration_s`); the feedback stage is all of "
             "the trainer's time on feedback, waiting included (rolling out the pairs, "
             "registering them, reading labels).", "",
             "Machine: {cpu}, {cpus} CPUs, Python {python}, {date}.".format(**machine.describe()),
             "",
             "| s per pair | annotators | feedback | wall time (s) | trainer idle | feedback stage "
             "(s) | labels used | asked | withdrawn | return | violation rate |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    groups: dict[tuple, list[dict]] = {}
    for r in results:
        groups.setdefault((-r["delay_s"], r["annotators"], r["mode"] == "async"), []).append(r)
    for (_, annotators, _), rs in sorted(groups.items()):
        lines.append(f"| {rs[0]['delay_s']:g} | {annotators} | {rs[0]['mode']} | "
                     f"{mean_std([r['wall_s'] for r in rs])} | "
                     f"{mean_std([100 * r['idle_share'] for r in rs])} % | "
                     f"{mean_std([r['feedback_s'] for r in rs])} | "
                     f"{mean_std([r['labels_used'] for r in rs])} | "
                     f"{mean_std([r['labels_asked'] for r in rs])} | "
                     f"{mean_std([r['withdrawn'] for r in rs])} | "
                     f"{mean_std([r['return'] for r in rs])} | "
                     f"{mean_std([r['violation_rate'] for r in rs])} |")
    lines += ["", "Mean ± std over seeds " + ", ".join(sorted({str(r['seed']) for r in results}))
              + ". Every run:", "", "| run | wall (s) | idle | labels used | return | violation |",
              "|---|---|---|---|---|---|"]
    for r in results:
        lines.append(f"| {cell(r['mode'], r['annotators'], r['delay_s'], r['seed'])} | "
                     f"{r['wall_s']:.0f} | "
                     f"{100 * r['idle_share']:.0f} % | {r['labels_used']:.0f} | "
                     f"{r['return']:.2f} | {r['violation_rate']:.2f} |")
    return "\n".join(lines) + "\n"


def figure(results: list[dict]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    def key(r):
        return (-r["delay_s"], r["annotators"], r["mode"] == "async")

    keys = sorted({key(r) for r in results})
    names = [f"{-d:g} s, {a}\n{'async' if asy else 'sync'}" for d, a, asy in keys]
    mean = {k: {f: np.mean([r[f] for r in results if key(r) == k])
                for f in ("wall_s", "wait_s", "trainer_s", "labels_used")} for k in keys}
    fig, (left, right) = plt.subplots(1, 2, figsize=(13, 4.2))
    x = np.arange(len(keys))
    busy = [mean[k]["trainer_s"] - mean[k]["wait_s"] for k in keys]
    left.bar(x, busy, label="training")
    left.bar(x, [mean[k]["wait_s"] for k in keys], bottom=busy, label="waiting for labels")
    left.bar(x, [mean[k]["wall_s"] - mean[k]["trainer_s"] for k in keys],
             bottom=[mean[k]["trainer_s"] for k in keys], label="start-up", color="lightgrey")
    left.set_xticks(x, names, fontsize=8)
    left.set_ylabel("wall time (s)")
    left.set_xlabel("seconds per pair, annotators, feedback")
    left.legend()
    right.bar(x, [mean[k]["labels_used"] for k in keys], color="tab:green")
    right.set_xticks(x, names, fontsize=8)
    right.set_ylabel("labels used")
    right.set_xlabel("seconds per pair, annotators, feedback")
    fig.tight_layout()
    FIGURE.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(FIGURE, dpi=110)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--delays", type=float, nargs="+", default=[3.0, 0.3],
                        help="Seconds per pair.")
    parser.add_argument("--annotators", type=int, nargs="+", default=[1, 3])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    parser.add_argument("--out", type=Path, default=ROOT / "bench/results/async-feedback")
    args = parser.parse_args()
    results = []
    for seed in args.seeds:
        for delay in args.delays:
            for annotators in args.annotators:
                for mode in ("sync", "async"):
                    results.append(run_one(args.out, mode, annotators, seed, delay))
                    r = results[-1]
                    print(f"{cell(mode, annotators, delay, seed)}: wall {r['wall_s']:.0f} s, idle "
                          f"{100 * r['idle_share']:.0f} %, labels {r['labels_used']:.0f}, "
                          f"return {r['return']:.2f}, violation {r['violation_rate']:.2f}", flush=True)
    REPORT.parent.mkdir(parents=True, exist_ok=True)
    REPORT.write_text(report(results))
    figure(results)
    idle = {m: np.mean([r["idle_share"] for r in results if r["mode"] == m
                        and r["annotators"] == min(args.annotators)
                        and r["delay_s"] == max(args.delays)]) for m in ("sync", "async")}
    print(f"{REPORT}  {FIGURE}")
    print(f"async_idle_share={idle['async']:.3f}/{idle['sync']:.3f}")


if __name__ == "__main__":
    main()
