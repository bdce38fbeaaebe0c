# Table 1 at the medium budget, on the default lower level (early termination with a penalty
# and a 3x dual step, chosen on tuning seeds 100-102: docs/results/lower-level-tuning.md): the
# paper's four algorithms and the ground-truth upper bound (sac-lag) on the four constrained
# tasks, 5 seeds, the `medium` preset: 60,000 env steps per run in 12 outer iterations of
# 5,000, 50 labelled pairs per iteration (600 labels from the synthetic oracle), SAC and the
# reward and cost models 256x256. The same budget, tasks, algorithms and seeds as the grid on
# Algorithm 1's dual ascent (configs/table1-medium-dual-ascent.yaml); only the lower level
# differs. Every hyperparameter was fixed on seeds 100+ before any of these seeds ran.
# `make bench-table1-medium` runs it (resumable) and writes
# docs/results/table1-medium-early-termination.md.
name: table1-medium
preset: medium
algorithms: [pebble, safe-rlhf, parl, cb-rlhf, sac-lag]
envs: [Walker2d, HalfCheetah, Hopper, Swimmer]
seeds: [0, 1, 2, 3, 4]
overrides: ["torch_threads=1", "eval.final_episodes=100"]
# the bi-level ablation beside them: CB-RLHF without its hypergradient terms (Safe RLHF's
# losses on CB-RLHF's current-policy queries; docs/results/bilevel-ablation.md)
variants:
  cb-rlhf-bilevel-off: {algorithm: cb-rlhf, overrides: ["upper.bilevel=false"]}
# runs the lower-level and bi-level benchmarks made with the same settings count as cells
# here (one config, one run): the sweep links them in instead of running them again
reuse:
  - ../bench/results/lower-level/default
  - ../bench/results/bilevel/cb-rlhf
  - ../bench/results/bilevel/safe-rlhf
  - ../bench/results/bilevel/cb-rlhf-bilevel-off
concurrency: 2
pipeline:
  workers: 1
  cpus_per_worker: 0.5
  clips: false
