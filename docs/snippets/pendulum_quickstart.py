from stable_baselines3 import PPO
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy

from mrmel_sb3 import ExpertUsageCallback, MRMELPolicy, MRMELVecEnv
from mrmel_sb3.experts_pendulum import make_pendulum_experts

# Experts read the raw observation, so MRMELVecEnv goes directly on the raw VecEnv.
env = MRMELVecEnv(make_vec_env("Pendulum-v1", n_envs=4, seed=0), make_pendulum_experts())
print(env.expert_names)  # ('energy_swingup', 'pd_balance', 'zero', 'const_push')
print(env.action_space)  # MRMELActionSpace(residual_dim=1, n_experts=4, gating='hard', ...)

# d, K and the gating are read from the action space: no policy_kwargs needed.
model = PPO(MRMELPolicy, env, n_steps=128, batch_size=128, seed=0)
# Logs mrmel/expert_share/<name>, mrmel/residual_abs_mean, ... once per rollout.
model.learn(total_timesteps=1024, callback=ExpertUsageCallback())

eval_env = MRMELVecEnv(make_vec_env("Pendulum-v1", n_envs=1, seed=10_000), make_pendulum_experts())
mean_return, std_return = evaluate_policy(model, eval_env, n_eval_episodes=2, deterministic=True)
print(f"return {mean_return:.1f} ± {std_return:.1f}")
# The wrapper counted which expert each evaluation step used.
print(eval_env.expert_usage())  # {'expert_share/energy_swingup': ..., 'residual_abs_mean': ..., ...}
