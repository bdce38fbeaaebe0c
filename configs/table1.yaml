# The paper's Table 1: four algorithms on the four constrained tasks, 5 seeds, full budget
# (the `paper` preset: 1M env steps per run). For a cluster: each run takes one trainer CPU and
# its rollout workers; `concurrency` runs at a time.
name: table1
preset: paper
algorithms: [pebble, safe-rlhf, parl, cb-rlhf]
envs: [Walker2d, HalfCheetah, Hopper, Swimmer]
seeds: [0, 1, 2, 3, 4]
concurrency: 16
pipeline:             # how each run uses the cluster (services/run_options.py PipelineOptions)
  workers: 2
  cpus_per_worker: 1
  clips: false        # the synthetic oracle reads the ground truth; no one watches the clips
