import os
import tempfile

from stable_baselines3 import PPO
from stable_baselines3.common.env_util import make_vec_env

from mrmel_sb3 import MRMELPolicy, MRMELVecEnv
from mrmel_sb3.experts_pendulum import make_pendulum_experts

env = MRMELVecEnv(make_vec_env("Pendulum-v1", n_envs=4, seed=0), make_pendulum_experts())
model = PPO(MRMELPolicy, env, n_steps=64, batch_size=64, seed=0).learn(256)

path = os.path.join(tempfile.mkdtemp(), "mrmel_pendulum.zip")
model.save(path)
# The action space (and so the expert pool) is saved with the model: PPO.load refuses an env whose
# pool differs (other experts, or the same ones in another order).
model = PPO.load(path, env=env)

obs = env.reset()
action, _ = model.predict(obs, deterministic=True)  # mean residual and most likely expert
print(action.shape)  # (4, 5): [residual | one-hot expert] per env
parts = env.action_space.to_dict(action)
print(parts["residual"].shape, parts["expert"])  # (4, 1) and the index of the chosen expert per env
