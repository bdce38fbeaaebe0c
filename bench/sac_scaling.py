"""How the SAC update scales on this machine, the two levers of a faster sweep:

1. two learners at once: updates/s of the medium preset's update (HalfCheetah, 256x256, batch
   100, one torch thread) in one process alone, then in two processes at once (a sweep's
   `concurrency: 2`). An update's working set (parameters, gradients, Adam moments, target
   critics) is larger than a core's L2 cache, so the two share what lies beyond it;
2. seeds batched: the critics' forward and backward passes of one update for 3 members (one
   seed's critics) against 15 (five seeds' in one batched product), per member.

    python bench/sac_scaling.py [--seconds 20]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def updates_per_second(seconds: float, cost_critic: bool, out) -> None:
    import numpy as np
    import torch

    from cbrlhf_core.config import LagrangeConfig, SACConfig
    from cbrlhf_core.data.replay import SACBatch
    from cbrlhf_core.lower.sac import LagrangianSAC

    torch.set_num_threads(1)
    torch.manual_seed(0)
    obs_dim, act_dim, n = 17, 6, 100
    sac = LagrangianSAC(obs_dim, act_dim, SACConfig(), LagrangeConfig(init=0.5),
                        -np.ones(act_dim), np.ones(act_dim), cost_critic=cost_critic)
    batch = SACBatch(obs=torch.randn(n, obs_dim), act=torch.rand(n, act_dim) * 2 - 1,
                     rew=torch.randn(n), cost=torch.rand(n), next_obs=torch.randn(n, obs_dim),
                     done=torch.zeros(n))
    for _ in range(50):
        sac.update(batch)
    count, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        sac.update(batch)
        count += 1
    out.put(count / (time.perf_counter() - t0))


def run(processes: int, seconds: float, cost_critic: bool) -> list[float]:
    queue = mp.get_context("spawn").Queue()
    procs = [mp.get_context("spawn").Process(target=updates_per_second,
                                             args=(seconds, cost_critic, queue))
             for _ in range(processes)]
    for p in procs:
        p.start()
    rates = [queue.get() for _ in procs]
    for p in procs:
        p.join()
    return rates


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--out", default=str(ROOT / "bench/results/sac_scaling.json"))
    args = ap.parse_args()
    from bench.machine import describe

    result = {"meta": describe(), "seconds": args.seconds}
    for name, cost_critic in (("with_cost_critic", True), ("reward_critics_only", False)):
        alone = run(1, args.seconds, cost_critic)
        together = run(2, args.seconds, cost_critic)
        result[name] = {"alone": alone[0], "two_at_once": together,
                        "slowdown": alone[0] / (sum(together) / 2),
                        "machine_speedup": sum(together) / alone[0]}
        print(f"{name}: alone {alone[0]:.0f} updates/s; two at once "
              f"{' + '.join(f'{r:.0f}' for r in together)} updates/s; each "
              f"{result[name]['slowdown']:.2f}x slower, the machine "
              f"{result[name]['machine_speedup']:.2f}x one process")
    result["critic_ms_per_member"] = {str(e): critic_ms_per_member(e) for e in (3, 15)}
    print("critic passes per member: " + ", ".join(
        f"{e} members {ms:.3f} ms" for e, ms in result["critic_ms_per_member"].items()))
    Path(args.out).write_text(json.dumps(result, indent=2) + "\n")


def critic_ms_per_member(members: int, batch: int = 100, calls: int = 300) -> float:
    """One update's critic work (forward and backward with weights, forward and backward to the
    input) for `members` critics of 256x256 on (17 + 6)-dim inputs, in ms per member."""
    import torch

    from cbrlhf_core.lower.sac import _ensemble_backward, _ensemble_forward
    from cbrlhf_core.models.networks import EnsembleMLP

    torch.set_num_threads(1)
    net = EnsembleMLP(members, 23, (256, 256), 1)
    x, g = torch.randn(batch, 23), torch.randn(members, batch, 1)

    @torch.no_grad()
    def step():
        _ensemble_backward(net, _ensemble_forward(net, x), g, weights=True)
        _ensemble_backward(net, _ensemble_forward(net, x), g, weights=False)

    for _ in range(20):
        step()
    t0 = time.perf_counter()
    for _ in range(calls):
        step()
    return (time.perf_counter() - t0) / calls / members * 1e3


if __name__ == "__main__":
    main()
