from sb3_contrib import TRPO, RecurrentPPO
from stable_baselines3.common.env_util import make_vec_env

from mrmel_sb3 import MRMELPolicy, MRMELVecEnv
from mrmel_sb3.experts_pendulum import make_pendulum_experts
from mrmel_sb3.recurrent import MRMELLstmPolicy

env = MRMELVecEnv(make_vec_env("Pendulum-v1", n_envs=4, seed=0), make_pendulum_experts())

# TRPO: the MRMEL distribution has a registered KL (Gaussian KL + categorical KL).
TRPO(MRMELPolicy, env, n_steps=64, batch_size=64, seed=0).learn(256)

# RecurrentPPO: the same head after sb3-contrib's LSTM.
RecurrentPPO(MRMELLstmPolicy, env, n_steps=64, batch_size=64, seed=0, policy_kwargs={"lstm_hidden_size": 32}).learn(256)
