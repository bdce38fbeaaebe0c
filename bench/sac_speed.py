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
import platform
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

from cbrlhf_core.config import LagrangeConfig, SACConfig
from cbrlhf_core.data.replay import ReplayBuffer
from cbrlhf_core.lower.sac import LagrangianSAC

ENV = "HalfCheetah-v5"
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


def sb3(steps: int, batch: int, seed: int) -> float:
    from stable_baselines3 import SAC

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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=1500)
    parser.add_argument("--batch", type=int, nargs="+", default=[100, 256])
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--out", default="bench/results/sac_speed.json")
    args = parser.parse_args()
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {0})  # taskset -c 0
    torch.set_num_threads(1)
    results = []
    for batch in args.batch:
        runs = {"cbrlhf": [], "sb3": []}
        for r in range(args.repeats):
            for name, fn in (("cbrlhf", ours), ("sb3", sb3)):
                sps = fn(args.steps, batch, seed=r)
                runs[name].append(sps)
                print(f"batch {batch} repeat {r} {name}: {sps:.1f} env-steps/s", flush=True)
        mean = {k: float(np.mean(v)) for k, v in runs.items()}
        results.append({"batch": batch, "runs": runs, "mean": mean,
                        "ratio": mean["cbrlhf"] / mean["sb3"]})
    meta = {"machine": platform.processor() or platform.machine(), "python": platform.python_version(),
            "torch": torch.__version__, "cpu_count": os.cpu_count(), "env": ENV,
            "steps": args.steps, "repeats": args.repeats, "cores": 1, "torch_threads": 1,
            "date": time.strftime("%Y-%m-%d")}
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"meta": meta, "results": results}, indent=2))
    print("\n| batch | cbrlhf Lagrangian SAC (env-steps/s) | SB3 SAC (env-steps/s) | ratio |")
    print("| --- | --- | --- | --- |")
    for r in results:
        print(f"| {r['batch']} | {r['mean']['cbrlhf']:.1f} | {r['mean']['sb3']:.1f} | "
              f"{r['ratio']:.2f}x |")


if __name__ == "__main__":
    main()
