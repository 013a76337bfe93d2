method: mrmel_taskgate
experts:
- glosa
gating: hard
hold_steps: 1
controller: null
env:
  profile: null
  dataset: salt-lake-city
  tasks: approach
  eval_split: validation
  n_train_scenarios: 2000
  n_test_scenarios: 32
  scenario_seed: 0
  penetration:
  - 0.3
  - 1.0
  horizon: 1000.0
  warmup: 25.0
  n_sims: 2
  slots_per_sim: 128
  emission_model: sumo
  backend: local
  ray_address: null
  reward:
    w_emission: 300.0
    w_stop: 15.0
    w_accel: 10.0
    p_shared: 0.2
    speed_term: deficit
    fleet: lane
    stop_penalty: event
policy:
  net_arch:
  - 256
  - 256
  - 256
  - 256
  activation: tanh
  log_std_init: -1.0
  residual_entropy_weight: 1.0
  expert_entropy_weight: 1.0
  expert_prior: null
  residual_per_expert: false
  gate_temperature: 1.0
ppo:
  learning_rate: 0.0003
  n_steps: 256
  batch_size: 1024
  n_epochs: 10
  gamma: 0.995
  gae_lambda: 0.95
  clip_range: 0.2
  ent_coef: 0.0
  vf_coef: 0.5
  max_grad_norm: 0.5
  normalize_reward: true
  gate_credit: joint
train:
  av_decisions: 400000
  seed: 1
  checkpoint_freq: 100000
  eval_freq: 0
  eval_episodes: 1
  output_dir: runs
  torch_threads: 1
evaluate:
  seeds:
  - 0
  - 1
  - 2
  episodes: 1
  penetration:
  - 0.3
  - 1.0
task_gate:
  experts:
  - glosa
  - sumo
  fit_tasks: 256
  seeds:
  - 0
  l2: 0.1
  hidden: 0
  train_on: own
