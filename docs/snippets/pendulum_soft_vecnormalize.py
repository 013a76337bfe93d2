from stable_baselines3 import A2C, PPO
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import VecNormalize

from mrmel_sb3 import PAPER_POLICY_KWARGS, PAPER_PPO_KWARGS, ExpertUsageCallback, MRMELPolicy, MRMELVecEnv
from mrmel_sb3.experts_pendulum import make_pendulum_experts

# Soft gating appends every expert's nominal action to the observation, which becomes a Dict
# ("observation", "nominal_actions"): normalise the task's observation only.
env = MRMELVecEnv(make_vec_env("Pendulum-v1", n_envs=4, seed=0), make_pendulum_experts(), gating="soft")
env = VecNormalize(env, norm_obs_keys=["observation"])
model = PPO(MRMELPolicy, env, n_steps=64, batch_size=64, seed=0)  # SB3 picks the CombinedExtractor
model.learn(256, callback=ExpertUsageCallback())  # finds the MRMELVecEnv under VecNormalize

# Policy options: the paper's 4x256 networks and learning rate, entropy weights, a gate prior.
hard = MRMELVecEnv(make_vec_env("Pendulum-v1", n_envs=4, seed=0), make_pendulum_experts())
model = PPO(
    MRMELPolicy,
    hard,
    n_steps=64,
    batch_size=64,
    ent_coef=0.01,
    policy_kwargs={
        **PAPER_POLICY_KWARGS,
        "expert_entropy_weight": 0.5,  # effective coefficient ent_coef × 0.5
        "expert_prior": [0.4, 0.4, 0.1, 0.1],  # the gate starts there instead of uniform
    },
    **PAPER_PPO_KWARGS,
).learn(256)

# A2C takes the same policy.
A2C(MRMELPolicy, hard, n_steps=8, seed=0).learn(256)
