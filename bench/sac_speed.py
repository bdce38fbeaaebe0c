"""SAC inner loop speed: our Lagrangian SAC against Stable-Baselines3's SAC, same run, same core.

Env-steps/s with one gradient update per env step on HalfCheetah-v5, 256x256 networks, pinned to
one core with one torch thread; the two implementations alternate so that drift of the machine
hits both. Ours carries the extra cost critic (three fused critics instead of two).

    python bench/sac_speed.py [--steps 1500 --batch 100 256 --repeats 2]

Writes bench/results/sac_speed.json and prints a Markdown table.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import gymnasium as gym
import machine  # bench/machine.py, beside this script
import numpy as np
import torch

from cbrlhf_core.config import LagrangeConfig, SACConfig
from cbrlhf_core.data.replay import ReplayBuffer
from cbrlhf_core.lower.sac import LagrangianSAC

ENV = "HalfCheetah-v5"
OBS_DIM, ACT_DIM = 17, 6  # HalfCheetah-v5
WARMUP = 1000  # random steps to fill the buffer before timing (both implementations)


def ours(steps: int, batch: int, seed: int) -> float:
    env = gym.make(ENV)
    cfg = SACConfig(batch_size=batch, hidden=(256, 256), target_update_every=1)
    sac = LagrangianSAC(env.observation_space.shape[0], env.action_space.shape[0], cfg,
                        LagrangeConfig(), env.action_space.low, env.action_space.high)
    nq, nv = env.unwrapped.model.nq, env.unwrapped.model.nv
    buf = ReplayBuffer(WARMUP + steps + 1, env.observation_space.shape[0],
                       env.action_space.shape[0], nq, nv, seed=seed)
    obs, _ = env.reset(seed=seed)
    t0 = 0.0
    for i in range(WARMUP + steps):
        if i == WARMUP:
            t0 = time.perf_counter()
        action = env.action_space.sample() if i < WARMUP else sac.act(obs)
        next_obs, reward, term, trunc, _ = env.step(action)
        buf.add(obs=obs, act=action, next_obs=next_obs, done=float(term), r_hat=reward,
                c_hat=0.0)
        obs = next_obs if not (term or trunc) else env.reset()[0]
        if i >= WARMUP:
            sac.update(buf.sample(batch))
    elapsed = time.perf_counter() - t0
    env.close()
    return steps / elapsed


def sb3(steps: int, batch: int, seed: int, flush_denormal: bool = False) -> float:
    from stable_baselines3 import SAC

    # SB3 as its users run it: subnormals on (ours turns them off for its own runs)
    torch.set_flush_denormal(flush_denormal)

    env = gym.make(ENV)
    model = SAC("MlpPolicy", env, batch_size=batch, learning_starts=WARMUP, train_freq=1,
                gradient_steps=1, policy_kwargs={"net_arch": [256, 256]}, device="cpu",
                seed=seed, verbose=0)
    model.learn(total_timesteps=WARMUP)
    t0 = time.perf_counter()
    model.learn(total_timesteps=steps, reset_num_timesteps=False)
    elapsed = time.perf_counter() - t0
    env.close()
    return steps / elapsed


def update_flops(batch: int, obs: int, act: int, hidden: int = 256, critics: int = 3,
                 critic_weight_grads_in_actor_loss: bool = False) -> float:
    """Multiply-add FLOPs of one SAC update with two hidden layers of `hidden` units.

    Ours: the actor runs once on 2B rows (next states and states), the critic ensemble forward
    on targets, critic loss and actor loss, back-propagated with weight gradients for the critic
    loss and input gradients only for the actor loss. SB3 also forms the critics' weight
    gradients in the actor loss (critic_weight_grads_in_actor_loss=True)."""
    h = hidden
    critic = critics * ((obs + act) * h + h * h + h)
    first = critics * (obs + act) * h
    actor = obs * h + h * h + h * 2 * act
    macs = (2 * batch * actor                      # actor forward, both halves
            + 3 * batch * critic                   # target, critic-loss and actor-loss forwards
            + batch * (2 * critic - first)         # critic loss backward
            + batch * critic                       # actor loss: input gradients through critics
            + batch * (2 * actor - obs * h))       # actor backward
    if critic_weight_grads_in_actor_loss:
        macs += batch * critic
    return 2.0 * macs


def matmul_gflops(batch: int, hidden: int = 256, repeats: int = 300) -> float:
    """One core's GFLOP/s on the update's dominant shape: (batch x hidden) @ (hidden x hidden)."""
    x, w = torch.randn(3, batch, hidden), torch.randn(3, hidden, hidden)
    for _ in range(30):
        torch.bmm(x, w)
    t0 = time.perf_counter()
    for _ in range(repeats):
        torch.bmm(x, w)
    return 2 * 3 * batch * hidden * hidden * repeats / (time.perf_counter() - t0) / 1e9


def profile_update(batch: int, out: Path, updates: int = 100) -> None:
    """Where one update's time goes: torch.profiler's table of our update, by operator."""
    from torch.profiler import ProfilerActivity, profile

    from cbrlhf_core.data.replay import SACBatch

    cfg = SACConfig(batch_size=batch, hidden=(256, 256), target_update_every=1)
    sac = LagrangianSAC(OBS_DIM, ACT_DIM, cfg, LagrangeConfig(init=0.5), -np.ones(ACT_DIM),
                        np.ones(ACT_DIM))
    gen = torch.Generator().manual_seed(0)
    b = SACBatch(torch.randn(batch, OBS_DIM, generator=gen), torch.rand(batch, ACT_DIM) * 2 - 1,
                 torch.randn(batch), torch.rand(batch), torch.randn(batch, OBS_DIM), torch.zeros(batch))
    for _ in range(20):
        sac.update(b)
    t0 = time.perf_counter()
    for _ in range(updates):
        sac.update(b)
    per_update_ms = 1000 * (time.perf_counter() - t0) / updates
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for _ in range(updates):
            sac.update(b)
    table = prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=20)
    out.write_text(f"one update at batch {batch}: {per_update_ms:.2f} ms without the profiler; "
                   f"{update_flops(batch, OBS_DIM, ACT_DIM) / 1e9:.3f} GFLOP\n"
                   f"totals below are for {updates} updates\n{table}\n")
    print(out.read_text())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=1500)
    parser.add_argument("--batch", type=int, nargs="+", default=[100, 256])
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--out", default="bench/results/sac_speed.json")
    parser.add_argument("--profile", action="store_true",
                        help="Only profile one update at the first batch size, by operator.")
    args = parser.parse_args()
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {0})  # taskset -c 0
    torch.set_num_threads(1)
    if args.profile:
        profile_update(args.batch[0], Path(args.out).with_name("sac_profile.txt"))
        return
    results = []
    for batch in args.batch:
        runs = {"cbrlhf": [], "sb3": [], "sb3_flush_denormal": []}
        for r in range(args.repeats):
            for name, fn in (("cbrlhf", ours), ("sb3", sb3),
                             ("sb3_flush_denormal",
                              lambda *a, **k: sb3(*a, **k, flush_denormal=True))):
                sps = fn(args.steps, batch, seed=r)
                runs[name].append(sps)
                print(f"batch {batch} repeat {r} {name}: {sps:.1f} env-steps/s", flush=True)
        mean = {k: float(np.mean(v)) for k, v in runs.items()}
        gflops = matmul_gflops(batch)
        bound = gflops * 1e9 / update_flops(batch, OBS_DIM, ACT_DIM)
        results.append({"batch": batch, "runs": runs, "mean": mean,
                        "ratio": mean["cbrlhf"] / mean["sb3"],
                        "ratio_vs_sb3_flush_denormal": mean["cbrlhf"] / mean["sb3_flush_denormal"],
                        "matmul_gflops": gflops,
                        "update_gflop": update_flops(batch, OBS_DIM, ACT_DIM) / 1e9,
                        "sb3_update_gflop": update_flops(batch, OBS_DIM, ACT_DIM, critics=2,
                                                         critic_weight_grads_in_actor_loss=True) / 1e9,
                        "bound_updates_per_s": bound,
                        "share_of_bound": mean["cbrlhf"] / bound})
    meta = {**machine.describe(), "torch": torch.__version__, "env": ENV, "steps": args.steps,
            "repeats": args.repeats, "cores": 1, "torch_threads": 1}
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"meta": meta, "results": results}, indent=2))
    print("\n| batch | cbrlhf Lagrangian SAC (env-steps/s) | SB3 SAC (env-steps/s) | ratio | "
          "SB3 with subnormals flushed | ratio to it | GFLOP per update (ours / SB3) | "
          "matmul GFLOP/s | bound (updates/s) | share of bound |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for r in results:
        print(f"| {r['batch']} | {r['mean']['cbrlhf']:.1f} | {r['mean']['sb3']:.1f} | "
              f"{r['ratio']:.2f}x | {r['mean']['sb3_flush_denormal']:.1f} | "
              f"{r['ratio_vs_sb3_flush_denormal']:.2f}x | "
              f"{r['update_gflop']:.3f} / {r['sb3_update_gflop']:.3f} | "
              f"{r['matmul_gflops']:.0f} | {r['bound_updates_per_s']:.0f} | "
              f"{100 * r['share_of_bound']:.0f} % |")
    print(f"sac_speedup_vs_sb3={results[0]['ratio']:.2f}")


if __name__ == "__main__":
    main()
