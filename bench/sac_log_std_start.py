"""Does our SAC's starting exploration explain its Hopper gap to SB3 (docs/benchmarks.md)?
Our log-std is tanh-squashed into [LOG_STD_MIN, LOG_STD_MAX], so a fresh actor starts near
std 0.22; SB3 clamps instead and starts near std 1. This runs Hopper for 20k steps (the
settings of bench/sac_learning.py) three ways: our SAC as it is, our SAC with the log-std
head's bias set so that it starts at std 1, and SB3; seeds 100-102, not reported seeds.

    python bench/sac_log_std_start.py [--out bench/results/sac_log_std_start]

One JSON per run in OUT, and a run whose file exists is not run again (it resumes).
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing as mp
import statistics
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
VARIANTS = ("ours", "ours-std1", "sb3")
SEEDS = (100, 101, 102)
STEPS = 20_000


def start_at_std_one() -> None:
    """Patch Actor so that a zero pre-activation of its log-std head gives log-std 0."""
    import torch

    from cbrlhf_core.lower import sac

    init = sac.Actor.__init__
    bias = math.atanh(-sac.LOG_STD_MIN / (0.5 * (sac.LOG_STD_MAX - sac.LOG_STD_MIN)) - 1)

    def patched(self, obs_dim, act_dim, *args, **kwargs):
        init(self, obs_dim, act_dim, *args, **kwargs)
        last = [m for m in self.net if isinstance(m, torch.nn.Linear)][-1]
        with torch.no_grad():
            last.bias[act_dim:] = bias

    sac.Actor.__init__ = patched


def run(job: tuple[str, int, str]) -> dict:
    variant, seed, out = job
    path = Path(out) / f"{variant}-s{seed}.json"
    if path.exists():
        return json.loads(path.read_text())
    sys.path[:0] = [str(ROOT / "bench"), str(ROOT)]
    import sac_learning

    if variant == "ours-std1":
        start_at_std_one()
    fn = sac_learning.run_sb3 if variant == "sb3" else sac_learning.run_ours
    result = {"variant": variant, "seed": seed, **fn("Hopper", seed, STEPS)}
    path.write_text(json.dumps(result))
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=ROOT / "bench/results/sac_log_std_start")
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    jobs = [(v, s, str(args.out)) for s in SEEDS for v in VARIANTS]
    # one fresh process per run: the patched Actor must not reach the next run
    with ProcessPoolExecutor(2, mp_context=mp.get_context("spawn"),
                             max_tasks_per_child=1) as pool:
        results = list(pool.map(run, jobs))
    print("| variant | mean ± std | seeds 100, 101, 102 |\n| --- | --- | --- |")
    for v in VARIANTS:
        r = [x["return"] for x in results if x["variant"] == v]
        print(f"| {v} | {statistics.mean(r):.0f} ± {statistics.stdev(r):.0f} | "
              + ", ".join(f"{x:.0f}" for x in r) + " |")


if __name__ == "__main__":
    main()
