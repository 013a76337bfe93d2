"""The gate learns to pick the clearly better expert with the library's defaults (plain PPO, no eco-driving).

A guard of the generic plugin: on a point mass that must reach a target, one expert drives towards it, one
pushes away and one does nothing. With SB3's PPO defaults but a short budget, the deterministic policy of
every seed must choose the P-controller on nearly every step and reach its return. The MountainCar study of
the research log and ``benchmarks/generic_tasks.py`` measure the harder case (experts that coincide on half
the states); this test checks what must never break: credit reaching the gate.
"""

from __future__ import annotations

import numpy as np
import pytest
from helpers_envs import PointMassEnv, RecordingExpert
from stable_baselines3 import PPO
from stable_baselines3.common.vec_env import DummyVecEnv

from mrmel_sb3 import ConstantExpert, MRMELPolicy, MRMELVecEnv, ZeroExpert

SEEDS = (0, 1, 2)
BUDGET = 6_144
N_EVAL_EPISODES = 8


def make_env(seed: int) -> MRMELVecEnv:
    venv = DummyVecEnv([lambda: PointMassEnv(dim=1, max_steps=10) for _ in range(4)])
    venv.seed(seed)
    experts = [RecordingExpert("p_ctrl", dim=1, gain=0.8), ConstantExpert(-1.0, name="away"), ZeroExpert(name="zero")]
    return MRMELVecEnv(venv, experts)


def deterministic_rollout(model: PPO | None, env: MRMELVecEnv, expert: int | None = None) -> tuple[float, np.ndarray]:
    """Mean episode return and the share of steps on each expert, over ``N_EVAL_EPISODES`` per env.

    :param model: the trained model (``None``: always ``expert`` with no residual)
    :param env: the wrapped env
    :param expert: the expert of the reference rollout
    """
    obs = env.reset()
    returns = np.zeros(env.num_envs)
    done_returns: list[float] = []
    counts = np.zeros(3)
    while len(done_returns) < N_EVAL_EPISODES * env.num_envs:
        if model is None:
            action = np.zeros((env.num_envs, 1 + 3), dtype=np.float32)
            action[:, 1 + expert] = 1.0
        else:
            action, _ = model.predict(obs, deterministic=True)
        counts += action[:, 1:].sum(axis=0)
        obs, rewards, dones, _ = env.step(action)
        returns += rewards
        for k in np.flatnonzero(dones):
            done_returns.append(float(returns[k]))
            returns[k] = 0.0
    return float(np.mean(done_returns)), counts / counts.sum()


@pytest.mark.parametrize("seed", SEEDS)
def test_the_gate_learns_the_better_expert(seed: int) -> None:
    env = make_env(seed)
    model = PPO(MRMELPolicy, env, n_steps=64, batch_size=64, seed=seed, device="cpu")
    model.learn(BUDGET)
    ret, shares = deterministic_rollout(model, make_env(100 + seed))
    p_ctrl, _ = deterministic_rollout(None, make_env(100 + seed), expert=0)
    zero, _ = deterministic_rollout(None, make_env(100 + seed), expert=2)
    assert shares[0] > 0.9, {"shares (p_ctrl, away, zero)": shares.round(3).tolist(), "return": ret}
    # the P-controller's return, give or take a residual still learning; far from doing nothing
    assert ret > p_ctrl - 0.25 * abs(zero - p_ctrl), {"return": ret, "p_ctrl alone": p_ctrl, "zero alone": zero}
