from stable_baselines3 import PPO
from stable_baselines3.common.env_util import make_vec_env

from mrmel_sb3 import MRMELPolicy, MRMELVecEnv

# Experts by name (mrmel_sb3.registry): built-ins, import paths and {"name": ..., **kwargs} mappings.
env = MRMELVecEnv(
    make_vec_env("Pendulum-v1", n_envs=4, seed=0),
    [
        "mrmel_sb3.experts_pendulum:EnergySwingUpExpert",
        "mrmel_sb3.experts_pendulum:BalanceExpert",
        "zero",
        {"name": "const_acc", "value": 0.2, "label": "push"},
    ],
)
print(env.expert_names)  # ('energy_swingup', 'pd_balance', 'zero', 'push')
model = PPO(MRMELPolicy, env, n_steps=64, batch_size=64, seed=0).learn(256)
