# Table 1 on a budget that finishes on a 2-core machine in under an hour: the same grid with
# 2 seeds and 3,000 env steps per run (2 outer iterations of 20 labelled pairs), evaluated on
# 10 episodes. It shows the pipeline and the table, not the paper's numbers.
name: table1-small
preset: demo
algorithms: [pebble, safe-rlhf, parl, cb-rlhf]
envs: [Walker2d, HalfCheetah, Hopper, Swimmer]
seeds: [0, 1]
steps: 3000
steps_per_iter: 1500
labels_per_iter: 20
set: ["eval.episodes=10"]
concurrency: 2
workers_per_run: 1
cpus_per_worker: 0.5
clips: false
