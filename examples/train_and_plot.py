"""Train CB-RLHF on a task with the synthetic oracle and plot its curves.

    python examples/train_and_plot.py --env Swimmer --preset demo --out runs/example
"""

import argparse

from cbrlhf_core.config import build_config
from cbrlhf_core.feedback import SyntheticOracle
from cbrlhf_core.reporting import write_plots
from cbrlhf_core.trainer import Trainer

parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("--env", default="Swimmer")
parser.add_argument("--preset", default="demo")
parser.add_argument("--seed", type=int, default=0)
parser.add_argument("--out", default="runs/example")
args = parser.parse_args()

cfg = build_config(args.preset, env=args.env, algo="cb-rlhf", seed=args.seed)
trainer = Trainer(cfg, SyntheticOracle(cfg.feedback.teacher, seed=cfg.seed), out_dir=args.out)
history = trainer.run()  # one dict of metrics per outer iteration, as in metrics.jsonl
trainer.close()
for m in history:
    if "eval/return" in m:
        print(f"iteration {m['iteration']}: return {m['eval/return']:.1f}, "
              f"violation rate {m['eval/violation_rate']:.2f}, lambda {m['lagrange/lambda']:.2f}")
print("curves:", write_plots(history, args.out, title=f"cb-rlhf on {args.env}"))
