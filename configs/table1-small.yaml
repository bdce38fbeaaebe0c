# Table 1 on a budget that a 2-core machine finishes in under an hour: the paper's grid (four
# algorithms, four tasks) with 3 seeds, 12,000 env steps per run in 3 outer iterations of
# 4,000 steps and 40 labelled pairs each (120 labels per run), evaluated on 10 episodes.
# `make bench-table1` runs it and writes docs/results/table1.md beside the paper's numbers.
name: table1-small
preset: demo
algorithms: [pebble, safe-rlhf, parl, cb-rlhf]
envs: [Walker2d, HalfCheetah, Hopper, Swimmer]
seeds: [0, 1, 2]
steps: 12000
steps_per_iter: 4000
pairs_per_iter: 40
# the lower level these runs were reported on, Algorithm 1's dual ascent (the default
# lower level changed since: docs/results/lower-level-tuning.md)
overrides: ["lagrange.kind=dual-ascent", "eval.episodes=10"]
concurrency: 2
pipeline:
  workers: 1
  cpus_per_worker: 0.5
  clips: false
