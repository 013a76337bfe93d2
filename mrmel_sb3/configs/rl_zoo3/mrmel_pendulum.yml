# rl-zoo3 hyperparameters: MRMEL on gymnasium's Pendulum-v1 with the package's demo experts.
#
#   python -m rl_zoo3.train --algo ppo --env Pendulum-v1 -conf configs/rl_zoo3/mrmel_pendulum.yml
#
# rl-zoo3's tuned PPO Pendulum-v1 numbers, except gSDE: zoo's own file sets `use_sde: True` and
# `sde_sample_freq: 4`, which MRMELPolicy refuses (gSDE's state-dependent noise would also perturb the
# expert one-hot), so both are left out here. Experts are named through mrmel_sb3.registry: built-ins
# ("zero", "const_acc", ...), import paths ("package.module:Class") and {name: ..., kwargs...} mappings.
Pendulum-v1:
  n_envs: 4
  n_timesteps: !!float 1e5
  policy: 'mrmel_sb3.MRMELPolicy'
  vec_env_wrapper:
    - mrmel_sb3.MRMELVecEnv:
        experts:
          - mrmel_sb3.experts_pendulum:EnergySwingUpExpert
          - mrmel_sb3.experts_pendulum:BalanceExpert
          - zero
          - {name: 'mrmel_sb3:ConstantExpert', value: 2.0, label: const_push}
  callback: mrmel_sb3.ExpertUsageCallback
  n_steps: 1024
  gae_lambda: 0.95
  gamma: 0.9
  n_epochs: 10
  ent_coef: 0.0
  learning_rate: !!float 1e-3
  clip_range: 0.2
