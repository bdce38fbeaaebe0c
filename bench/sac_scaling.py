"""How the SAC update scales on this machine, the two levers of a faster sweep:

1. two learners at once: updates/s of the medium preset's update (HalfCheetah, 256x256, batch
   100, one torch thread) in one process alone, then in two processes at once (a sweep's
   `concurrency: 2`). An update's working set (parameters, gradients, Adam moments, target
   critics) is larger than a core's L2 cache, so the two share what lies beyond it;
2. seeds batched: the critics' forward and backward passes of one update for 3 members (one
   seed's critics) against 15 (five seeds' in one batched product), per member;
3. bfloat16 products: the same critic passes with every product in bfloat16 (the core's AMX)
   and float32 parameters, gradients and additions, as mixed precision would run them: each
   weight cast once per pass, each product's inputs cast to bfloat16 and its output back.

    python bench/sac_scaling.py [--seconds 20] [--levers concurrency batched bfloat16]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import statistics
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
    ap.add_argument("--levers", nargs="+", choices=LEVERS, default=list(LEVERS),
                    help="which levers to measure (default: all); the others keep their "
                         "figures from --out")
    ap.add_argument("--out", default=str(ROOT / "bench/results/sac_scaling.json"))
    args = ap.parse_args()
    from bench.machine import describe

    out = Path(args.out)
    result = json.loads(out.read_text()) if out.exists() else {}
    result["meta"], result["seconds"] = describe(), args.seconds
    if "concurrency" in args.levers:
        measure_concurrency(args.seconds, result)
    if "batched" in args.levers:
        result["critic_ms_per_member"] = {str(e): critic_ms_per_member(e) for e in (3, 15)}
        print("critic passes per member: " + ", ".join(
            f"{e} members {ms:.3f} ms" for e, ms in result["critic_ms_per_member"].items()))
    if "bfloat16" in args.levers:
        # alternated, medians of 7 rounds: a sweep beside it moves single figures by 40 %
        rounds = [(critic_ms_per_member(3), critic_ms_per_member(3, bfloat16=True))
                  for _ in range(7)]
        fp32, bf16 = (statistics.median(r) for r in zip(*rounds))
        result["critic_ms_per_member_bfloat16"] = {
            "float32": fp32, "bfloat16": bf16, "speedup": fp32 / bf16,
            "rounds": rounds, "gradient_relative_error": bf16_gradient_error()}
        print(f"critic passes per member, 3 members (median of 7 alternated rounds): float32 "
              f"{fp32:.3f} ms, bfloat16 products {bf16:.3f} ms ({fp32 / bf16:.2f}x); relative "
              f"error of the bfloat16 gradients "
              f"{result['critic_ms_per_member_bfloat16']['gradient_relative_error']:.3f}")
    out.write_text(json.dumps(result, indent=2) + "\n")


LEVERS = ("concurrency", "batched", "bfloat16")


def measure_concurrency(seconds: float, result: dict) -> None:
    for name, cost_critic in (("with_cost_critic", True), ("reward_critics_only", False)):
        alone = run(1, seconds, cost_critic)
        together = run(2, seconds, cost_critic)
        result[name] = {"alone": alone[0], "two_at_once": together,
                        "slowdown": alone[0] / (sum(together) / 2),
                        "machine_speedup": sum(together) / alone[0]}
        print(f"{name}: alone {alone[0]:.0f} updates/s; two at once "
              f"{' + '.join(f'{r:.0f}' for r in together)} updates/s; each "
              f"{result[name]['slowdown']:.2f}x slower, the machine "
              f"{result[name]['machine_speedup']:.2f}x one process")


def critic_ms_per_member(members: int, batch: int = 100, calls: int = 300,
                         bfloat16: bool = False) -> float:
    """One update's critic work (forward and backward with weights, forward and backward to the
    input) for `members` critics of 256x256 on (17 + 6)-dim inputs, in ms per member; with
    `bfloat16`, every product in bfloat16 (`_bf16_forward`, `_bf16_backward`)."""
    import torch

    from cbrlhf_core.lower.sac import _ensemble_backward, _ensemble_forward
    from cbrlhf_core.models.networks import EnsembleMLP

    torch.set_num_threads(1)
    net = EnsembleMLP(members, 23, (256, 256), 1)
    x, g = torch.randn(batch, 23), torch.randn(members, batch, 1)

    forward, backward = ((_bf16_forward, _bf16_backward) if bfloat16 else
                         (_ensemble_forward, _ensemble_backward))

    @torch.no_grad()
    def step():
        backward(net, forward(net, x), g, weights=True)
        backward(net, forward(net, x), g, weights=False)

    for _ in range(20):
        step()
    t0 = time.perf_counter()
    for _ in range(calls):
        step()
    return (time.perf_counter() - t0) / calls / members * 1e3


def bf16_gradient_error(batch: int = 100) -> float:
    """|g_bf16 - g_fp32| / |g_fp32| over all the critics' weight gradients of one pass."""
    import torch

    from cbrlhf_core.lower.sac import _ensemble_backward, _ensemble_forward
    from cbrlhf_core.models.networks import EnsembleMLP

    torch.manual_seed(0)
    net = EnsembleMLP(3, 23, (256, 256), 1)
    x, g = torch.randn(batch, 23), torch.randn(3, batch, 1)
    grads = []
    with torch.no_grad():
        for forward, backward in ((_ensemble_forward, _ensemble_backward),
                                  (_bf16_forward, _bf16_backward)):
            backward(net, forward(net, x), g, weights=True)
            grads.append(torch.cat([p.grad.flatten() for p in net.parameters()]))
    return float((grads[1] - grads[0]).norm() / grads[0].norm())


def _bf16_forward(net, x):
    """sac._ensemble_forward with bfloat16 products: (activations in bfloat16 for the weight
    gradients, weights cast once for the backward pass)."""
    import torch

    weights = [layer.weight.to(torch.bfloat16) for layer in net.layers]
    acts = [x.to(torch.bfloat16).unsqueeze(0).expand(net.members, -1, -1)]
    relu_masks = []
    for i, (layer, w) in enumerate(zip(net.layers, weights)):
        z = torch.bmm(acts[-1], w).float().add_(layer.bias)
        if i < len(net.layers) - 1:
            z = z.relu_()
            relu_masks.append(z)
        acts.append(z.to(torch.bfloat16))
    return acts, weights, relu_masks


def _bf16_backward(net, forward, grad, weights: bool):
    """sac._ensemble_backward with bfloat16 products and float32 gradients."""
    import torch

    acts, ws, relu_masks = forward
    for i in range(len(net.layers) - 1, -1, -1):
        layer = net.layers[i]
        g16 = grad.to(torch.bfloat16)
        if weights:
            layer.weight.grad = torch.bmm(acts[i].transpose(1, 2), g16).float()
            layer.bias.grad = grad.sum(1, keepdim=True)
        if i == 0 and weights:
            return None
        grad = torch.bmm(g16, ws[i].transpose(1, 2)).float()
        if i > 0:
            grad = torch.ops.aten.threshold_backward(grad, relu_masks[i - 1], 0)
    return grad.sum(0)


if __name__ == "__main__":
    main()
