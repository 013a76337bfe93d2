import numpy as np
from stable_baselines3 import PPO
from stable_baselines3.common.env_util import make_vec_env

from mrmel_sb3 import Expert, FunctionExpert, MRMELPolicy, MRMELVecEnv, ZeroExpert
from mrmel_sb3.experts import require_box_observation
from mrmel_sb3.experts_pendulum import BalanceExpert, EnergySwingUpExpert


class DampingExpert:
    """Torque against the angular velocity (Pendulum-v1 observation: cos θ, sin θ, θ̇)."""

    name = "damping"

    def __init__(self, gain: float = 0.5) -> None:
        self.gain = gain

    def act(self, obs: np.ndarray) -> np.ndarray:
        # one row per env in, one nominal action per env out: shape (n_envs, d)
        return np.clip(-self.gain * obs[:, 2:3], -2.0, 2.0).astype(np.float32)

    # optional hooks
    def check_observation_space(self, space) -> None:
        require_box_observation(self.name, space, 3)

    def reset(self, n_envs: int) -> None:
        pass  # the wrapper was reset: clear any per-env state

    def reset_envs(self, indices: np.ndarray) -> None:
        pass  # these envs finished an episode and were reset automatically


assert isinstance(DampingExpert(), Expert)  # the protocol is runtime-checkable

# An expert that may only be chosen near the top (cos θ > 0.8): its available(obs) feeds the expert mask.
balance = BalanceExpert()
balance_near_top = FunctionExpert("balance_top", balance.act, available_fn=lambda obs: obs[:, 0] > 0.8)

env = MRMELVecEnv(
    make_vec_env("Pendulum-v1", n_envs=4, seed=0),
    [EnergySwingUpExpert(), balance_near_top, DampingExpert(), ZeroExpert()],
    append_expert_mask=True,  # without it, available() is ignored (with a warning)
)
print(env.observation_space)  # Dict('observation': Box(3,), 'expert_mask': Box(4,))
model = PPO(MRMELPolicy, env, n_steps=64, batch_size=64, seed=0).learn(256)  # masked experts get probability 0
