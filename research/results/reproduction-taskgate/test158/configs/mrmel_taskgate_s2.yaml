controller: null
env:
  backend: local
  dataset: salt-lake-city
  emission_model: sumo
  eval_split: test
  horizon: 1000.0
  n_sims: 2
  n_test_scenarios: 158
  n_train_scenarios: 2000
  penetration:
  - 0.3
  - 1.0
  profile: null
  ray_address: null
  reward:
    fleet: lane
    p_shared: 0.2
    speed_term: deficit
    stop_penalty: event
    w_accel: 10.0
    w_emission: 300.0
    w_stop: 15.0
  scenario_seed: 0
  slots_per_sim: 128
  tasks: approach
  warmup: 25.0
evaluate:
  episodes: 1
  penetration:
  - 0.3
  - 1.0
  seeds:
  - 0
experts:
- glosa
gating: hard
hold_steps: 1
method: mrmel_taskgate
policy:
  activation: tanh
  expert_entropy_weight: 1.0
  expert_prior: null
  gate_temperature: 1.0
  log_std_init: -1.0
  net_arch:
  - 256
  - 256
  - 256
  - 256
  residual_entropy_weight: 1.0
  residual_per_expert: false
ppo:
  batch_size: 4096
  clip_range: 0.2
  ent_coef: 0.0
  gae_lambda: 0.95
  gamma: 0.995
  gate_credit: joint
  learning_rate: 0.0003
  max_grad_norm: 0.5
  n_epochs: 10
  n_steps: 256
  normalize_reward: true
  vf_coef: 0.5
task_gate:
  experts:
  - glosa
  - sumo
  fit_tasks: 256
  hidden: 0
  l2: 0.1
  seeds:
  - 0
train:
  av_decisions: 400000
  checkpoint_freq: 100000
  eval_episodes: 1
  eval_freq: 200000
  output_dir: runs
  seed: 2
  torch_threads: 1
