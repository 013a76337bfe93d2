import gymnasium as gym
from stable_baselines3 import PPO
from stable_baselines3.common.env_util import make_vec_env

from mrmel_sb3 import MRMELController, MRMELPolicy, MRMELVecEnv
from mrmel_sb3.experts_pendulum import make_pendulum_experts

env = MRMELVecEnv(make_vec_env("Pendulum-v1", n_envs=4, seed=0), make_pendulum_experts())
model = PPO(MRMELPolicy, env, n_steps=64, batch_size=64, seed=0).learn(256)

# The trained model as a plain function: raw observation batch -> applied action (nominal + residual).
controller = MRMELController(model, env.mixer)  # the mixer the model was trained with
sim = gym.make_vec("Pendulum-v1", num_envs=2, vectorization_mode="sync")  # not an SB3 VecEnv
obs, _ = sim.reset(seed=0)
for _ in range(200):
    obs, reward, terminated, truncated, info = sim.step(controller(obs))
print(controller.expert_shares())  # {'energy_swingup': ..., 'pd_balance': ..., ...}
sim.close()
