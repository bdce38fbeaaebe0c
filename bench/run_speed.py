"""Where a `medium` run's time goes, piece by piece, on one thread: the per-env-step work of
the inner loop, an iteration's clips of the current policy, an evaluation, and one outer
iteration's upper level for each algorithm. The figures behind docs/benchmarks.md's
"one medium run"; run it at two commits to measure a change.

    python bench/run_speed.py [--env HalfCheetah] [--out bench/results/run_speed.json]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.machine import describe  # noqa: E402
from cbrlhf.sweep import code_commit  # noqa: E402
from cbrlhf_core.config import build_config  # noqa: E402
from cbrlhf_core.feedback.oracle import SyntheticOracle  # noqa: E402
from cbrlhf_core.trainer import Trainer  # noqa: E402


def per_call(fn, calls: int, warmup: int = 10) -> float:
    """Seconds per call."""
    for _ in range(warmup):
        fn()
    t0 = time.perf_counter()
    for _ in range(calls):
        fn()
    return (time.perf_counter() - t0) / calls


def trainer_for(env: str, algo: str, **changes) -> Trainer:
    cfg = build_config("medium", env, algo, seed=100, overrides=["torch_threads=1"])
    for key, value in changes.items():
        setattr(cfg, key, value)
    return Trainer(cfg.validate(), SyntheticOracle(seed=100))


def inner_pieces(env_name: str) -> dict[str, float]:
    """Microseconds per call of each piece of one env step (cb-rlhf: both models, the dual step)."""
    trainer = trainer_for(env_name, "cb-rlhf")
    env, buf = trainer.env, trainer.buffer
    obs, _ = env.reset(seed=0)
    for i in range(5_000):  # a replay of random transitions to sample from
        action = env.action_space.sample()
        q, v = env.get_state()
        next_obs, reward, terminated, truncated, info = env.step(action)
        buf.add(obs=obs, act=action, next_obs=next_obs, done=float(terminated), r_gt=reward,
                c_gt=info["cost"], r_hat=0.0, c_hat=0.0, qpos=q, qvel=v, episode=0, step=i)
        obs = next_obs if not (terminated or truncated) else env.reset()[0]
    action = env.action_space.sample()
    q, v = env.get_state()
    batch = buf.sample(trainer.cfg.sac.batch_size)

    def env_step():
        if env.step(action)[2]:
            env.reset()

    # the dual step's window first: the buffer_add timing below stores one step many times
    out = {"j_c_hat": per_call(trainer._j_c_hat, 100) / trainer.cfg.lagrange.every}
    out.update({
        "act": per_call(lambda: trainer.sac.act(obs), 2000),
        "step_values": per_call(lambda: trainer._step_values(obs, action, 0.0, 0.0), 2000),
        "env_step": per_call(env_step, 2000),
        "buffer_add": per_call(lambda: buf.add(obs=obs, act=action, next_obs=obs, done=0.0,
                                               r_gt=0.0, c_gt=0.0, r_hat=0.0, c_hat=0.0,
                                               qpos=q, qvel=v, episode=0, step=1), 2000),
        "buffer_sample": per_call(lambda: buf.sample(trainer.cfg.sac.batch_size), 2000),
        "sac_update": per_call(lambda: trainer.sac.update(batch), 500),
    })
    trainer.close()
    # PEBBLE's and PARL's SAC: no constraint (before: a cost critic nobody read)
    unconstrained = trainer_for(env_name, "parl")
    out["sac_update_unconstrained"] = per_call(lambda: unconstrained.sac.update(batch), 500)
    unconstrained.close()
    return {k: v * 1e6 for k, v in out.items()}


def clips_and_evaluation(env_name: str) -> dict[str, float]:
    trainer = trainer_for(env_name, "cb-rlhf")
    fb = trainer.cfg.feedback
    weights = trainer.sac.actor.state_dict()
    seeds = list(range(2 * fb.pairs_per_iter))
    trainer.rollout(weights, 1, seeds)  # simulators made on first use
    t0 = time.perf_counter()
    clips = trainer.rollout(weights, 1, seeds)
    t_clips = time.perf_counter() - t0
    steps = sum(len(c) + c.start_step for c in clips)
    trainer._evaluate(1)
    t0 = time.perf_counter()
    trainer._evaluate(1)
    t_eval = time.perf_counter() - t0
    trainer.close()
    return {"clips_s": t_clips, "clip_env_steps": steps, "evaluation_s": t_eval,
            "evaluation_episodes": trainer.cfg.eval.episodes}


def upper_level(env_name: str, algo: str) -> float:
    """Seconds of one outer iteration's upper level (labels of 1,100 env steps)."""
    trainer = trainer_for(env_name, algo, steps_per_iter=1_100)
    metrics = trainer.outer_iteration(1)
    trainer.close()
    return metrics["time/upper_s"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="HalfCheetah")
    parser.add_argument("--out", default=str(ROOT / "bench/results/run_speed.json"))
    args = parser.parse_args()
    torch.set_num_threads(1)
    commit = code_commit()
    result = {"meta": {**describe(), "env": args.env, "commit": commit,
                       "torch": torch.__version__, "threads": 1},
              "per_env_step_us": inner_pieces(args.env), **clips_and_evaluation(args.env),
              "upper_s": {a: upper_level(args.env, a)
                          for a in ("pebble", "safe-rlhf", "parl", "cb-rlhf")}}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result, indent=2))
    step = result["per_env_step_us"]
    one_step = sum(v for k, v in step.items() if k != "sac_update_unconstrained")
    print(f"inner loop per env step (cb-rlhf): {one_step:.0f} us "
          f"(SAC update {step['sac_update']:.0f}); clips {result['clips_s']:.1f} s "
          f"({result['clip_env_steps']} env steps); evaluation {result['evaluation_s']:.1f} s; "
          f"upper {', '.join(f'{a} {t:.1f} s' for a, t in result['upper_s'].items())}")


if __name__ == "__main__":
    main()
