"""The successor critic's cost: per SAC update and per outer iteration, at HalfCheetah sizes.

    python bench/successor_cost.py

One thread, random minibatches (the cost does not depend on the data): a SAC update of the
`medium` preset alone, the two successor critics' TD steps (reward and cost model) that
`upper.score_estimator=successor` adds to every SAC update, and their score sums for the 50
fresh pairs of an upper update. `lambda-only` and `mc` add nothing to the inner loop. The last
line is `successor_inner_overhead=<added seconds per outer iteration of 5,000 updates>`.
"""

from __future__ import annotations

import time

import numpy as np
import torch

from cbrlhf_core.config import preset
from cbrlhf_core.data.replay import SACBatch
from cbrlhf_core.lower.sac import LagrangianSAC
from cbrlhf_core.models.networks import StateActionModel
from cbrlhf_core.upper.successor import SuccessorCritic

OBS, ACT, UPDATES, PAIRS, CLIP = 17, 6, 500, 50, 50


def main() -> None:
    torch.set_num_threads(1)
    cfg = preset("medium")
    sac = LagrangianSAC(OBS, ACT, cfg.sac, cfg.lagrange, -np.ones(ACT), np.ones(ACT))
    critics = [SuccessorCritic(StateActionModel(OBS, ACT), sac.actor, cfg.sac.gamma,
                               cfg.upper.successor_hidden, cfg.upper.successor_lr, cfg.sac.tau,
                               torch.device("cpu")) for _ in ("reward", "cost")]
    n = cfg.sac.batch_size

    def batch() -> SACBatch:
        return SACBatch(torch.randn(n, OBS), torch.rand(n, ACT) * 2 - 1, torch.randn(n),
                        torch.randn(n), torch.randn(n, OBS), torch.zeros(n))

    for _ in range(50):  # warm-up
        sac.update(batch())
    t = time.perf_counter()
    for _ in range(UPDATES):
        sac.update(batch())
    per_sac = (time.perf_counter() - t) / UPDATES
    t = time.perf_counter()
    for _ in range(UPDATES):
        b = batch()
        for critic in critics:
            critic.update(b)
    per_successor = (time.perf_counter() - t) / UPDATES
    obs, act = torch.randn(PAIRS, CLIP, OBS), torch.rand(PAIRS, CLIP, ACT) * 2 - 1
    t = time.perf_counter()
    for critic in critics:
        for _ in range(2):  # both clips of every pair
            critic.score_sums(obs, act, torch.ones(PAIRS, CLIP), cfg.upper.action_samples)
    prepare = time.perf_counter() - t
    steps = cfg.steps_per_iter * cfg.sac.updates_per_step
    print(f"SAC update {per_sac * 1e3:.2f} ms; the successor critics add {per_successor * 1e3:.2f} "
          f"ms per update: {per_successor * steps:.0f} s per outer iteration of {steps} updates "
          f"on top of SAC's {per_sac * steps:.0f} s; score sums of {PAIRS} pairs: {prepare:.2f} s")
    print(f"successor_inner_overhead={per_successor * steps:.1f}")


if __name__ == "__main__":
    main()
