# MRMEL with a task-level gate (ours): per task and penetration, a context gate fit on the train tasks' fleet
# outcomes picks GLOSA (with the PPO residual, trained as MRTL's) or SUMO's own driver of the AV (no residual).
# The paper's MRMEL chooses per vehicle and step with the PPO actor's categorical head (configs/mrmel.yaml).
method: mrmel_taskgate
controller: null
experts: [glosa]
gating: hard
env:
  dataset: salt-lake-city      # the 282 real intersections built in (or an IntersectionZoo city folder; or dataset: null, profile: <synthetic profile>)
  profile: null
  tasks: approach              # IntersectionZoo's tasks: intersection x approach, inflow on that approach only
  eval_split: test             # held-out tasks from the test split (validation: for choosing settings)
  n_train_scenarios: 2000      # tasks drawn from the train split (the paper trains on thousands)
  n_test_scenarios: 8          # held-out tasks (other intersections) for evaluation
  scenario_seed: 0
  penetration: [0.3, 1.0]      # AV penetration rates; one is drawn per episode (penetration is a context feature)
  horizon: 1000.0              # s, including warm-up (IntersectionZoo)
  warmup: 25.0                 # s without control, excluded from metrics
  n_sims: 2                    # SUMO simulations in worker processes (one per core)
  slots_per_sim: 128           # AV slots per simulation, the same in evaluation (a reached cap shows as env/uncontrolled_av_share)
  reward:                      # r = (v - v_lim) - w_emission*e - w_stop*s - w_accel*|a| (the paper's form, travel-time-consistent speed term)
    w_emission: 300.0          # chosen on validation (results/sweep-validation): with 30 (the paper) MRMEL collapsed by 0.3 M decisions, with 100 it lost 8 points at 100 % AVs by 0.6 M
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
  learning_rate: 3.0e-4        # the paper: 1.0e-4 (configs/mrmel_paper.yaml); 3e-4 throughout the validation sweep (1e-4 not compared there yet)
  n_steps: 256                 # per slot: 128 s of driving per rollout, so a vehicle's trip mostly lies in one rollout; rollout = n_steps * n_sims * slots_per_sim
  batch_size: 4096             # minibatch of AV decisions (a rollout holds about 3,000-8,000)
  n_epochs: 10
  gamma: 0.995                 # a 100 s horizon at 0.5 s steps: a red light is 60-120 steps away (0.99 looks 50 s ahead)
  gae_lambda: 0.95
  clip_range: 0.2
  ent_coef: 0.0
  vf_coef: 0.5
  max_grad_norm: 0.5
  normalize_reward: true       # VecNormalize(norm_obs=False, norm_reward=True): the env normalises observations
train:
  av_decisions: 400000         # training budget in AV decisions (active slot-steps)
  seed: 0
  checkpoint_freq: 100000      # AV decisions
  eval_freq: 200000            # AV decisions between held-out evaluations (eval_curve.csv); 0 disables
  eval_episodes: 1
  output_dir: runs
  torch_threads: 1             # learner threads; the SUMO workers need the other cores (2 threads: 4.2x slower here)
evaluate:
  seeds: [0, 1, 2]
  episodes: 1
  penetration: [0.3, 1.0]
task_gate:
  experts: [glosa, sumo]       # the gate's choice per task; 'glosa' tasks are the trained policy's (experts: [glosa])
  fit_tasks: 256               # first train-split tasks each expert drives alone (validation: 256 best; all 733 kept GLOSA at 30 %)
  seeds: [0]                   # traffic seeds of those measurements
  l2: 0.1                      # weight penalty of the linear gate (validation: 0.03 and 0.3 worse at 100 % / 30 %)
  hidden: 0                    # linear gate (a 16-unit hidden layer was no better on validation)
