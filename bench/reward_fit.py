"""How well r_phi learns a task's reward from N oracle labels, offline (no policy learning).

Ground-truth SAC runs for --steps env steps (seed 100, outside the reported seeds) and its
replay buffer -- random, flailing and running behaviour -- is the pool of 50-step clips. For each
label count N and each model variant, r_phi is fitted to N uniformly drawn labelled pairs and
scored on 500 held-out pairs (ranking accuracy) and on every stored step (Pearson correlation of
r_phi with the true per-step reward, which is what the policy optimises).

    python bench/reward_fit.py [--env HalfCheetah --steps 20000 --labels 150 600]

Writes bench/results/reward_fit.json; the last line is `reward_fit_corr_<N>=<value>` for the
default model at the largest N.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import machine  # bench/machine.py, beside this script
import numpy as np
import torch

from cbrlhf_core.config import build_config
from cbrlhf_core.data.trajectory import TrajectoryPair
from cbrlhf_core.feedback import SyntheticOracle
from cbrlhf_core.losses import log_likelihood
from cbrlhf_core.models.networks import StateActionModel
from cbrlhf_core.queries import pairs_to_batch
from cbrlhf_core.trainer import Trainer

ROOT = Path(__file__).resolve().parents[1]
CLIP = 50
# (name, normalise observations, ensemble members)
VARIANTS = [("raw", False, 1), ("normalised", True, 1), ("normalised, ensemble 3", True, 3)]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="HalfCheetah")
    parser.add_argument("--steps", type=int, default=20_000)
    parser.add_argument("--labels", type=int, nargs="+", default=[150, 600])
    parser.add_argument("--fit-steps", type=int, default=400)
    args = parser.parse_args()
    torch.set_num_threads(1)

    cfg = build_config("paper", args.env, "sac", 100, steps=args.steps,
                       steps_per_iter=args.steps, overrides=["sac.target_update_every=1",
                                                             "eval.episodes=1"])
    trainer = Trainer(cfg, SyntheticOracle())
    trainer.run()
    buf = trainer.buffer
    n = len(buf)
    obs, act, r_gt = buf.data["obs"][:n], buf.data["act"][:n], buf.data["r_gt"][:n].numpy()
    rng = np.random.default_rng(0)
    oracle = SyntheticOracle()

    def batch(k: int, tag: str):
        clips = buf.segments(2 * k, CLIP, rng, cfg.env)
        pairs = [TrajectoryPair(clips[2 * i], clips[2 * i + 1], 0, f"{tag}-{i}") for i in range(k)]
        return pairs_to_batch(pairs, oracle.label(pairs, 0), CLIP, torch.device("cpu"))

    held_out = batch(500, "held-out")
    mean, std = buf.obs_stats()
    rows = []
    for labels in args.labels:
        train = batch(labels, f"train{labels}")
        for name, normalise, members in VARIANTS:
            torch.manual_seed(0)
            model = StateActionModel(obs.shape[1], act.shape[1], (256, 256), members)
            if normalise:
                model.set_normalization(mean, std)
            opt = torch.optim.Adam(model.parameters(), lr=1e-3)
            for _ in range(args.fit_steps):
                idx = torch.randint(0, labels, (min(64, labels),))
                f, _ = log_likelihood(train.index(idx), model, None, cfg.sac.gamma)
                opt.zero_grad()
                (-f.mean()).backward()
                opt.step()
            with torch.no_grad():
                _, parts = log_likelihood(held_out, model, None, 1.0)
                decided = held_out.y_r != 0.5
                right = (parts["j_r1"] > parts["j_r0"]) == (held_out.y_r == 1)
                accuracy = float(right[decided].float().mean())
                corr = float(np.corrcoef(model(obs, act).numpy(), r_gt)[0, 1])
            rows.append({"labels": labels, "model": name, "held_out_accuracy": accuracy,
                         "per_step_correlation": corr})
            print(f"{labels:5d} labels  {name:<24} held-out accuracy {accuracy:.3f}  "
                  f"per-step correlation {corr:.3f}", flush=True)
    trainer.close()
    out = {"machine": machine.describe(), "env": args.env, "steps": args.steps, "rows": rows}
    (ROOT / "bench/results/reward_fit.json").write_text(json.dumps(out, indent=1))
    best = [r for r in rows if r["labels"] == max(args.labels) and r["model"] == "normalised"]
    print(f"reward_fit_corr_{max(args.labels)}={best[0]['per_step_correlation']:.3f}")


if __name__ == "__main__":
    main()
