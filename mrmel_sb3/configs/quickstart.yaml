# Quick start: MRMEL (pool of five, hard gating) on a small budget that finishes in a few minutes on 2 cores.
# Not the paper's network: a 64x64 net with lr 3e-4 learns faster at this budget (configs/mrmel.yaml has the paper's).
# The gate starts on GLOSA (mrmel's expert_prior): measured, a fresh quick start lost 84-97 % throughput without it.
base: mrmel
env:
  n_train_scenarios: 16        # tasks drawn from the train split
  n_test_scenarios: 4          # held-out tasks (other intersections) for evaluation
policy:
  net_arch: [64, 64]           # actor and critic (the paper: [256, 256, 256, 256])
ppo:
  n_steps: 32                  # per slot; rollout = n_steps * n_sims * slots_per_sim
  batch_size: 512
train:
  av_decisions: 65536          # training budget in AV decisions (active slot-steps)
  checkpoint_freq: 8192        # AV decisions
  eval_freq: 0                 # no held-out evaluation during the quick start
  output_dir: runs/quickstart
evaluate:
  seeds: [0]
