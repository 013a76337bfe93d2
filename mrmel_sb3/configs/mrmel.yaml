# MRMEL: the pool of five, hard gating and the 4x256 network (the paper), with the recipe chosen on validation.
# The learned baselines (mrtl, rrl_*, multitask, mrmel_soft) inherit this recipe and change only their experts or gating.
base: base
method: mrmel
env:
  n_train_scenarios: 2000      # tasks drawn from the train split (the paper trains on thousands)
  reward:
    w_emission: 300.0          # chosen on validation (results/sweep-validation): with 30 (the paper) MRMEL collapsed by 0.3 M decisions, with 100 it lost 8 points at 100 % AVs by 0.6 M
policy:
  expert_prior: [0.6, 0.1, 0.1, 0.1, 0.1]   # gate starts on GLOSA (our choice): a uniform gate's argmax is an arbitrary expert per state
ppo:
  learning_rate: 3.0e-4        # the paper: 1.0e-4 (configs/mrmel_paper.yaml); 3e-4 throughout the validation sweep (1e-4 not compared there yet)
  n_steps: 256                 # per slot: 128 s of driving per rollout, so a vehicle's trip mostly lies in one rollout; rollout = n_steps * n_sims * slots_per_sim
  batch_size: 4096             # minibatch of AV decisions (a rollout holds about 3,000-8,000)
  gamma: 0.995                 # a 100 s horizon at 0.5 s steps: a red light is 60-120 steps away (0.99 looks 50 s ahead)
train:
  av_decisions: 400000         # training budget in AV decisions (active slot-steps)
  checkpoint_freq: 100000      # AV decisions
  eval_freq: 200000            # AV decisions between held-out evaluations (eval_curve.csv); 0 disables
