"""MRMELPolicy(expert_prior=...): the gate starts at the given probabilities, survives save/load."""

from __future__ import annotations

import numpy as np
import pytest
import torch as th
from helpers_envs import PointMassEnv
from stable_baselines3 import PPO
from stable_baselines3.common.vec_env import DummyVecEnv

from mrmel_sb3 import ConstantExpert, MRMELPolicy, MRMELVecEnv, ZeroExpert


def _env() -> MRMELVecEnv:
    experts = [ConstantExpert(0.5, name="up"), ZeroExpert(), ConstantExpert(-0.5, name="down")]
    return MRMELVecEnv(DummyVecEnv([lambda: PointMassEnv(dim=1)] * 3), experts)


def _probs(model: PPO, obs: np.ndarray) -> np.ndarray:
    dist = model.policy.get_distribution(th.as_tensor(obs))
    return dist.categorical.probs.detach().numpy()


@pytest.mark.parametrize("gating", ["hard"])
def test_gate_starts_at_the_prior_and_round_trips(tmp_path, gating):
    env = _env()
    model = PPO(MRMELPolicy, env, policy_kwargs={"expert_prior": [7, 2, 1]}, device="cpu", seed=0)
    obs = env.reset()
    np.testing.assert_allclose(_probs(model, obs), [[0.7, 0.2, 0.1]] * 3, atol=0.01)
    # without a prior the gate starts uniform
    uniform = PPO(MRMELPolicy, _env(), device="cpu", seed=0)
    np.testing.assert_allclose(_probs(uniform, obs), np.full((3, 3), 1 / 3), atol=0.01)
    model.save(tmp_path / "m.zip")
    loaded = PPO.load(tmp_path / "m.zip", device="cpu")
    assert loaded.policy.expert_prior == pytest.approx([0.7, 0.2, 0.1])
    np.testing.assert_allclose(_probs(loaded, obs), _probs(model, obs), atol=1e-6)


@pytest.mark.parametrize("prior", [[1, 1], [1, 0, 1], [1, float("nan"), 1]])
def test_bad_prior_is_refused(prior):
    with pytest.raises(ValueError, match=r"expert_prior=.* is invalid; need 3 positive numbers"):
        PPO(MRMELPolicy, _env(), policy_kwargs={"expert_prior": prior}, device="cpu")
