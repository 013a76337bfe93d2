"""The counterfactual gate credit on Pendulum (unsupported; run from the repository root, where ``research``
is importable): ``python research/snippets/pendulum_counterfactual.py``."""

from stable_baselines3.common.env_util import make_vec_env

from mrmel_sb3 import ExpertUsageCallback, MRMELPolicy, MRMELVecEnv
from mrmel_sb3.experts_pendulum import make_pendulum_experts
from research.counterfactual import CounterfactualGatePPO

# The counterfactual credit reads every expert's nominal action from the observation (a Dict then).
experts = make_pendulum_experts()
env = MRMELVecEnv(make_vec_env("Pendulum-v1", n_envs=4, seed=0), experts, append_nominal_actions=True)
model = CounterfactualGatePPO(
    MRMELPolicy, env, n_steps=64, batch_size=64, seed=0, policy_kwargs={"gate_critic_arch": [64, 64]}
)
model.learn(512, callback=ExpertUsageCallback())
print({k: round(float(v), 3) for k, v in model.logger.name_to_value.items() if "action_value" in k or "gate" in k})
