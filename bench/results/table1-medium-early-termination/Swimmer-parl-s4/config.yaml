env: Swimmer
algorithm: parl
seed: 4
total_steps: 60000
steps_per_iter: 5000
episode_steps: 1000
unsupervised_steps: -1
reset_critic_after_unsupervised: true
device: auto
torch_threads: 1
plugins: []
cost:
  kind: paper
  threshold: null
  quantity: null
sac:
  hidden: [256, 256]
  lr: 0.001
  betas: [0.9, 0.999]
  batch_size: 100
  gamma: 0.99
  tau: 0.005
  target_update_every: 1
  init_temperature: 0.2
  learn_temperature: true
  buffer_size: 1000000
  learning_starts: 1000
  updates_per_step: 1
  flush_denormal: true
lagrange:
  init: 0.0
  lr: 0.15
  every: 100
  lambda_max: 100.0
  start_states: 256
  estimator: clips-worst
  window_steps: 2000
  kind: early-termination
  margin: 0.0
  threshold_margin: 0.0
  pid_kp: 1.0
  pid_ki: 0.05
  pid_kd: 1.0
  pid_smoothing: 0.9
  cost_critics: 1
  cost_ucb: 0.0
  terminate_on_violation: true
  learned_termination: false
  termination_penalty: 10.0
reward_model:
  hidden: [256, 256]
  ensemble: 0
  output: tanh
  ensemble_fit: members
  normalize_obs: true
cost_model:
  hidden: [256, 256]
  ensemble: 0
  output: tanh
  ensemble_fit: members
  normalize_obs: true
upper:
  reward_lr: 0.001
  cost_lr: 0.001
  optimizer: adam
  updates_per_iter: 100
  batch_pairs: 64
  score_estimator: auto
  successor_hidden: [256, 256]
  successor_lr: 0.0003
  successor_head: full
  rollout_points: 4
  rollout_count: 16
  rollout_horizon: 200
  action_samples: 8
  curvature_floor: 1.0e-06
  indirect_ratio_max: 1.0
  label_window: 0
  bilevel: true
  lambda_path: true
feedback:
  queries: auto
  pairs_per_iter: 50
  clip_length: 50
  clip_start_max: -1
  candidates_factor: 10
  query_ranking: disagreement
  mode: sync
  max_pending: -1
  max_staleness: 1
  wait_first_label: false
  teacher:
    beta: .inf
    mistake: 0.0
    gamma: 1.0
    skip_threshold: 0.0
    equal_threshold: 0.0
    convention: b-pref
eval:
  episodes: 10
  max_steps: 1000
  every: 2
  final_episodes: 100
  sampled: true
