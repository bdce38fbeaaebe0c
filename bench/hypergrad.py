"""Outer-iteration cost: one hypergradient step against the number of labelled pairs and the
size of the reward and cost networks, and the upper level's share of an outer iteration.

CB-RLHF on HalfCheetah (the `demo` preset, SAC 64x64), two outer iterations of 1,000 env steps
each; iteration 2 is timed: its n fresh pairs (clips of 50 steps) enter the hypergradient
(cost advantages under the current policy, score-function terms, the Proposition 1 branch)
for each of 20 upper steps, beside a batch of 64 stored pairs for the direct term.

    python bench/hypergrad.py [--pairs 10 40 160 --hidden 64 256]

Writes bench/results/hypergrad.json, prints a Markdown table; the last line is the headline.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

import machine  # bench/machine.py, beside this script
import torch

from cbrlhf_core.config import build_config
from cbrlhf_core.feedback import SyntheticOracle
from cbrlhf_core.trainer import Trainer

UPPER_STEPS = 20


def measure(pairs: int, hidden: int, seed: int = 0) -> dict:
    cfg = build_config("demo", "HalfCheetah", "cb-rlhf", seed, steps=2000, steps_per_iter=1000,
                       pairs_per_iter=pairs, device="cpu",
                       overrides=[f"reward_model.hidden=[{hidden},{hidden}]",
                                  f"cost_model.hidden=[{hidden},{hidden}]",
                                  f"upper.updates_per_iter={UPPER_STEPS}", "eval.episodes=1",
                                  "eval.max_steps=50", "eval.every=100"])
    trainer = Trainer(cfg, SyntheticOracle(seed=seed))
    try:
        history = trainer.run()
    finally:
        trainer.close()
    last = history[-1]
    upper = last["time/upper_s"]
    return {"pairs": pairs, "hidden": hidden, "upper_steps": UPPER_STEPS,
            "step_ms": 1000 * upper / UPPER_STEPS, "upper_s": upper,
            "inner_s": last["time/inner_s"], "feedback_s": last["time/feedback_s"],
            "iteration_s": last["time/iteration_s"], "share": upper / last["time/iteration_s"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pairs", type=int, nargs="+", default=[10, 40, 160])
    ap.add_argument("--hidden", type=int, nargs="+", default=[64, 256])
    ap.add_argument("--out", default="bench/results/hypergrad.json")
    args = ap.parse_args()
    torch.set_num_threads(1)
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {0})
    rows = []
    for hidden in args.hidden:
        for pairs in args.pairs:
            row = measure(pairs, hidden)
            rows.append(row)
            print(f"pairs {pairs} hidden {hidden}x{hidden}: {row['step_ms']:.1f} ms per step, "
                  f"{100 * row['share']:.0f} % of the iteration", flush=True)
    meta = {**machine.describe(), "torch": torch.__version__, "cores": 1}
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"meta": meta, "results": rows}, indent=2) + "\n")
    print("\n| pairs | networks | ms per hypergradient step | upper level s | inner loop s | "
          "share of the iteration |")
    print("| --- | --- | --- | --- | --- | --- |")
    for r in rows:
        print(f"| {r['pairs']} | {r['hidden']}x{r['hidden']} | {r['step_ms']:.1f} | "
              f"{r['upper_s']:.2f} | {r['inner_s']:.2f} | {100 * r['share']:.0f} % |")
    head = next((r for r in rows if r["pairs"] == 40 and r["hidden"] == 64), rows[0])
    print(f"hypergrad_step_ms_{head['pairs']}pairs_{head['hidden']}={head['step_ms']:.1f}")


if __name__ == "__main__":
    main()
