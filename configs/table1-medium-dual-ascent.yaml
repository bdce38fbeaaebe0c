# Table 1 at a budget where policies learn: the paper's four algorithms and the ground-truth
# upper bound (sac-lag: SAC-Lagrangian on the simulator's reward and cost) on the four
# constrained tasks, 5 seeds, the `medium` preset: 60,000 env steps per run in 12 outer
# iterations of 5,000, 50 labelled pairs per iteration (600 labels from the synthetic oracle),
# SAC and the reward and cost models 256x256. Every hyperparameter is the preset's, the same for
# every algorithm but each algorithm's own switches (cbrlhf_core/algorithms), fixed on seed 100
# before any of these seeds ran. Curves from 10 evaluation episodes every 2 iterations; the
# final, reported evaluation takes 100 episodes, as the paper's.
# `make bench-table1-medium-dual-ascent` runs it (resumable) into bench/results/table1-medium
# and writes docs/results/table1-medium.md. The grid again on the lower level that replaced
# Algorithm 1's dual ascent as the default is configs/table1-medium.yaml.
name: table1-medium-dual-ascent
preset: medium
algorithms: [pebble, safe-rlhf, parl, cb-rlhf, sac-lag]
envs: [Walker2d, HalfCheetah, Hopper, Swimmer]
seeds: [0, 1, 2, 3, 4]
# the lower level these runs were reported on, Algorithm 1's dual ascent (the default
# lower level changed since: docs/results/lower-level-tuning.md)
overrides: ["lagrange.kind=dual-ascent", "torch_threads=1", "eval.final_episodes=100"]
concurrency: 2
pipeline:
  workers: 1
  cpus_per_worker: 0.5
  clips: false
