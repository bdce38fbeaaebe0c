"""Lower-level parity with Stable-Baselines3 on learning: our SAC (the trainer's `sac`
algorithm: lambda = 0, ground-truth reward) and SB3's SAC with identical hyperparameters, on
HalfCheetah and Hopper, 3 seeds each, in one run.

    python bench/sac_learning.py [--steps 20000 --seeds 0 1 2 --envs HalfCheetah Hopper
                                  --jobs 2 --out bench/results/sac_learning]

Hyperparameters (both): 256x256 networks, lr 1e-3, batch 100, gamma 0.99, tau 0.005, target
update every gradient step, initial temperature 0.2 learned towards -|A|, 1,000 random steps
first, one update per env step, episodes of 1,000 steps. Each run is evaluated at its last step
on 10 deterministic episodes of the ground-truth reward (the same seeds for both).

Every finished run is written to OUT/<impl>-<env>-s<seed>.json at once, and a run whose file
exists is not run again: an interrupted benchmark resumes where it stopped. Writes
bench/results/sac_learning.json and prints a Markdown table; the last line is
`sac_learning_ratio=<ours/SB3 mean return>` (the mean over envs of the per-env ratio).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

import machine  # bench/machine.py, beside this script
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
EVAL_EPISODES = 10
EVAL_SEED = 10_000_019  # the trainer's evaluation seeds, for both implementations


def run_ours(env: str, seed: int, steps: int) -> dict:
    from cbrlhf_core.config import build_config
    from cbrlhf_core.feedback import SyntheticOracle
    from cbrlhf_core.trainer import Trainer

    cfg = build_config("paper", env, "sac", seed, steps=steps, steps_per_iter=steps, overrides=[
        "sac.target_update_every=1", f"eval.episodes={EVAL_EPISODES}", "torch_threads=1"])
    trainer = Trainer(cfg, SyntheticOracle(seed=seed))
    history = trainer.run()
    trainer.close()
    return {"return": history[-1]["eval/reward_return"]}


def run_sb3(env: str, seed: int, steps: int) -> dict:
    import gymnasium as gym
    import torch
    from stable_baselines3 import SAC

    torch.set_num_threads(1)
    train_env = gym.make(f"{env}-v5", max_episode_steps=1000)
    model = SAC("MlpPolicy", train_env, learning_rate=1e-3, buffer_size=steps, batch_size=100,
                gamma=0.99, tau=0.005, target_update_interval=1, ent_coef="auto_0.2",
                learning_starts=1000, train_freq=1, gradient_steps=1,
                policy_kwargs={"net_arch": [256, 256]}, device="cpu", seed=seed, verbose=0)
    model.learn(total_timesteps=steps)
    eval_env = gym.make(f"{env}-v5", max_episode_steps=1000)
    returns = []
    for i in range(EVAL_EPISODES):
        obs, _ = eval_env.reset(seed=EVAL_SEED + seed + i)
        total, done = 0.0, False
        while not done:
            action, _ = model.predict(obs, deterministic=True)
            obs, reward, terminated, truncated, _ = eval_env.step(action)
            total += float(reward)
            done = terminated or truncated
        returns.append(total)
    train_env.close()
    eval_env.close()
    return {"return": float(np.mean(returns))}


def one_run(impl: str, env: str, seed: int, steps: int, out: Path) -> dict:
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    t0 = time.perf_counter()
    result = (run_ours if impl == "ours" else run_sb3)(env, seed, steps)
    result.update(impl=impl, env=env, seed=seed, steps=steps,
                  wall_s=round(time.perf_counter() - t0, 1))
    path = out / f"{impl}-{env}-s{seed}.json"
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(result))
    tmp.replace(path)  # a run's file appears whole or not at all
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=20_000)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--envs", nargs="+", default=["HalfCheetah", "Hopper"])
    parser.add_argument("--jobs", type=int, default=2, help="runs at a time (one core each)")
    parser.add_argument("--out", type=Path, default=ROOT / "bench/results/sac_learning")
    args = parser.parse_args()
    if args.steps <= 1000:
        sys.exit("--steps must exceed the 1,000 random steps at the start")
    args.out.mkdir(parents=True, exist_ok=True)

    cells = [(impl, env, seed) for env in args.envs for seed in args.seeds
             for impl in ("ours", "sb3")]
    results = {}
    todo = []
    for impl, env, seed in cells:
        path = args.out / f"{impl}-{env}-s{seed}.json"
        done = json.loads(path.read_text()) if path.exists() else None
        if done is not None and done.get("steps") == args.steps:
            results[(impl, env, seed)] = done
        else:
            todo.append((impl, env, seed))
    print(f"{len(cells)} runs of {args.steps} env steps; {len(results)} already done, "
          f"{len(todo)} to run, {args.jobs} at a time", flush=True)
    with ProcessPoolExecutor(max_workers=args.jobs) as pool:
        futures = {pool.submit(one_run, *cell, args.steps, args.out): cell for cell in todo}
        for future in as_completed(futures):
            r = future.result()
            results[futures[future]] = r
            print(f"[{len(results)}/{len(cells)}] {r['impl']:>4} {r['env']:<12} seed {r['seed']}: "
                  f"return {r['return']:8.1f}  ({r['wall_s']:.0f} s)", flush=True)

    rows, ratios = [], []
    print("\n| env | ours (mean ± std) | SB3 (mean ± std) | ratio |\n| --- | --- | --- | --- |")
    for env in args.envs:
        ours = np.array([results[("ours", env, s)]["return"] for s in args.seeds])
        sb3 = np.array([results[("sb3", env, s)]["return"] for s in args.seeds])
        ratio = float(ours.mean() / sb3.mean()) if sb3.mean() != 0 else float("nan")
        ratios.append(ratio)
        rows.append({"env": env, "ours": ours.tolist(), "sb3": sb3.tolist(), "ratio": ratio,
                     "ours_mean": float(ours.mean()), "ours_std": float(ours.std()),
                     "sb3_mean": float(sb3.mean()), "sb3_std": float(sb3.std())})
        print(f"| {env} | {ours.mean():.0f} ± {ours.std():.0f} | {sb3.mean():.0f} ± "
              f"{sb3.std():.0f} | {ratio:.2f} |")
    summary = {"machine": machine.describe(), "steps": args.steps, "seeds": args.seeds,
               "rows": rows, "ratio": float(np.mean(ratios))}
    (ROOT / "bench/results/sac_learning.json").write_text(json.dumps(summary, indent=1))
    print(f"sac_learning_ratio={summary['ratio']:.3f}")


if __name__ == "__main__":
    main()
