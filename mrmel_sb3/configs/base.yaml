# The paper's settings (its hyperparameters on IntersectionZoo's eco-driving task). Every packaged config inherits
# from this file (`base: base`, or `base: mrmel` for the recipe) and overrides only what its method changes.
# Not a method by itself: it names no `method`.
controller: null
experts: [glosa, idm, const_acc, const_dec, zero]
gating: hard
env:
  dataset: salt-lake-city      # the 282 real intersections built in (or an IntersectionZoo city folder; or dataset: null, profile: <synthetic profile>)
  profile: null
  tasks: approach              # IntersectionZoo's tasks: intersection x approach, inflow on that approach only
  eval_split: test             # held-out tasks from the test split (validation: for choosing settings)
  n_train_scenarios: 64        # tasks drawn from the train split
  n_test_scenarios: 8          # held-out tasks (other intersections) for evaluation
  scenario_seed: 0
  penetration: [0.3, 1.0]      # AV penetration rates; one is drawn per episode (penetration is a context feature)
  horizon: 1000.0              # s, including warm-up (IntersectionZoo)
  warmup: 25.0                 # s without control, excluded from metrics
  n_sims: 2                    # SUMO simulations in worker processes (one per core)
  slots_per_sim: 128           # AV slots per simulation, the same in evaluation (a reached cap shows as env/uncontrolled_av_share)
  reward:                      # r = (v - v_lim) - w_emission*e - w_stop*s - w_accel*|a| (the paper's form, travel-time-consistent speed term)
    w_emission: 30.0
    w_stop: 15.0
    w_accel: 10.0
    p_shared: 0.2              # probability per vehicle and step of the fleet reward
    speed_term: deficit        # v - v_lim (sums to a travel-time cost); 'speed' is the paper's literal v
    fleet: lane                # IntersectionZoo: mean over the vehicle's lane, humans included; 'simulation': over all AVs
    stop_penalty: event        # s = 1 when a vehicle comes to a stop ("penalty for vehicle stops"); 'step': every stopped step
policy:
  net_arch: [256, 256, 256, 256]   # actor and critic (the paper)
  activation: tanh
  log_std_init: -1.0           # initial residual std exp(-1) = 0.37 m/s²: start near the nominal (our choice)
  residual_entropy_weight: 1.0
  expert_entropy_weight: 1.0
ppo:
  learning_rate: 1.0e-4        # the paper
  n_steps: 128                 # per slot; rollout = n_steps * n_sims * slots_per_sim
  batch_size: 1024
  n_epochs: 10
  gamma: 0.99
  gae_lambda: 0.95
  clip_range: 0.2
  ent_coef: 0.0
  vf_coef: 0.5
  max_grad_norm: 0.5
  normalize_reward: true       # VecNormalize(norm_obs=False, norm_reward=True): the env normalises observations
train:
  av_decisions: 200000        # training budget in AV decisions (active slot-steps)
  seed: 0
  checkpoint_freq: 20000        # AV decisions
  eval_freq: 50000             # AV decisions between held-out evaluations (eval_curve.csv); 0 disables
  eval_episodes: 1
  output_dir: runs
  torch_threads: 1             # learner threads; the SUMO workers need the other cores (2 threads: 4.2x slower here)
evaluate:
  seeds: [0, 1, 2]
  episodes: 1
  penetration: [0.3, 1.0]
