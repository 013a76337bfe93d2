# Quick start: MRMEL (pool of five, hard gating) on a small budget that finishes in a few minutes on 2 cores.
# Not the paper's network: a 64x64 net with lr 3e-4 learns faster at this budget (configs/mrmel.yaml has the paper's).
method: mrmel
controller: null
experts: [glosa, idm, const_acc, const_dec, zero]
gating: hard
env:
  dataset: salt-lake-city      # the 282 real intersections built in (or an IntersectionZoo city folder; or dataset: null, profile: <synthetic profile>)
  profile: null
  tasks: approach              # IntersectionZoo's tasks: intersection x approach, inflow on that approach only
  eval_split: test             # held-out tasks from the test split (validation: for choosing settings)
  n_train_scenarios: 16        # tasks drawn from the train split
  n_test_scenarios: 4          # held-out tasks (other intersections) for evaluation
  scenario_seed: 0
  penetration: [0.3, 1.0]      # AV penetration rates; one is drawn per episode (penetration is a context feature)
  horizon: 1000.0              # s, including warm-up (IntersectionZoo)
  warmup: 25.0                 # s without control, excluded from metrics
  n_sims: 2                    # SUMO simulations in worker processes (one per core)
  slots_per_sim: 128           # AV slots per simulation, the same in evaluation (a reached cap shows as env/uncontrolled_av_share)
  reward:                      # r = (v - v_lim) - w_emission*e - w_stop*s - w_accel*|a| (the paper's form, travel-time-consistent speed term)
    w_emission: 300.0          # the recipe (configs/mrmel.yaml; chosen on validation)
    w_stop: 15.0
    w_accel: 10.0
    p_shared: 0.2              # probability per vehicle and step of the fleet reward
    speed_term: deficit        # v - v_lim (sums to a travel-time cost); 'speed' is the paper's literal v
    fleet: lane                # IntersectionZoo: mean over the vehicle's lane, humans included; 'simulation': over all AVs
    stop_penalty: event        # s = 1 when a vehicle comes to a stop ("penalty for vehicle stops"); 'step': every stopped step
policy:
  net_arch: [64, 64]           # actor and critic (the paper: [256, 256, 256, 256])
  activation: tanh
  log_std_init: -1.0           # initial residual std exp(-1) = 0.37 m/s²: start near the nominal (our choice)
  residual_entropy_weight: 1.0
  expert_entropy_weight: 1.0
  expert_prior: [0.6, 0.1, 0.1, 0.1, 0.1]   # gate starts on GLOSA: a uniform gate's argmax is an arbitrary expert per state (measured: a fresh quick start lost 84-97 % throughput without it)
ppo:
  learning_rate: 3.0e-4        # the paper: 1.0e-4
  n_steps: 32                  # per slot; rollout = n_steps * n_sims * slots_per_sim
  batch_size: 512
  n_epochs: 10
  gamma: 0.995                 # the recipe
  gae_lambda: 0.95
  clip_range: 0.2
  ent_coef: 0.0
  vf_coef: 0.5
  max_grad_norm: 0.5
  normalize_reward: true       # VecNormalize(norm_obs=False, norm_reward=True): the env normalises observations
train:
  av_decisions: 65536        # training budget in AV decisions (active slot-steps)
  seed: 0
  checkpoint_freq: 8192        # AV decisions
  eval_freq: 0             # AV decisions between held-out evaluations (eval_curve.csv); 0 disables
  eval_episodes: 1
  output_dir: runs/quickstart
  torch_threads: 1             # learner threads; the SUMO workers need the other cores (2 threads: 4.2x slower here)
evaluate:
  seeds: [0]
  episodes: 1
  penetration: [0.3, 1.0]
