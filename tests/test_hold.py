"""Expert hold: a chosen expert kept for k steps, as a valid PPO policy (masked choice on held steps)."""

from __future__ import annotations

import numpy as np
import pytest
import torch as th
from helpers_envs import PointMassEnv
from stable_baselines3 import PPO
from stable_baselines3.common.vec_env import DummyVecEnv

from mrmel_sb3 import ConstantExpert, ExpertHold, ExpertMixer, MRMELController, MRMELPolicy, MRMELVecEnv, ZeroExpert
from mrmel_sb3.mixer import MASK_KEY


def pool() -> list:
    return [ConstantExpert([0.5], name="up"), ConstantExpert([-0.5], name="down"), ZeroExpert(1)]


def test_hold_keeps_the_choice_for_k_steps_and_releases() -> None:
    hold = ExpertHold(n_envs=3, n_experts=4, steps=3)
    free = np.ones((3, 4), dtype=bool)
    assert hold.mask(free).all()  # nothing held yet
    hold.update(np.array([1, 2, 3]))
    np.testing.assert_array_equal(hold.mask(free), np.eye(4, dtype=bool)[[1, 2, 3]])
    hold.update(np.array([1, 2, 0]), active=np.array([True, True, False]))  # row 2 lost its agent
    np.testing.assert_array_equal(hold.mask(free)[:2], np.eye(4, dtype=bool)[[1, 2]])
    assert hold.mask(free)[2].all()
    hold.release(np.array([1]))
    hold.update(np.array([1, 0, 0]))  # third step of row 0's hold; rows 1 and 2 choose anew
    assert hold.mask(free)[0].all()  # row 0 chooses again after its 3 steps
    np.testing.assert_array_equal(hold.mask(free)[1:], np.eye(4, dtype=bool)[[0, 0]])


def test_a_held_expert_that_becomes_unavailable_ends_the_hold() -> None:
    hold = ExpertHold(n_envs=2, n_experts=3, steps=5)
    hold.update(np.array([0, 1]))
    available = np.array([[False, True, True], [True, True, True]])
    mask = hold.mask(available)
    np.testing.assert_array_equal(mask[0], available[0])  # expert 0 is gone: choose among the others
    np.testing.assert_array_equal(mask[1], [False, True, False])


@pytest.mark.parametrize("steps", [0, -1, 1.5, True])
def test_bad_hold_steps_are_refused(steps: object) -> None:
    with pytest.raises(ValueError, match=r"hold_steps=.* is invalid; must be an integer >= 1"):
        ExpertHold(2, 3, steps)  # type: ignore[arg-type]


def test_hold_needs_hard_gating() -> None:
    inner = DummyVecEnv([lambda: PointMassEnv(dim=1)])
    with pytest.raises(ValueError, match=r"hold_steps=3 needs gating='hard'"):
        MRMELVecEnv(inner, pool(), gating="soft", hold_steps=3)


def _model(env: MRMELVecEnv) -> PPO:
    return PPO(MRMELPolicy, env, n_steps=16, batch_size=16, n_epochs=1, seed=0, device="cpu",
               policy_kwargs={"net_arch": [16]})  # fmt: skip


def test_policy_under_a_hold_uses_each_choice_for_k_steps_and_its_log_prob_is_the_choice_only() -> None:
    k, n_envs = 3, 4
    inner = DummyVecEnv([lambda: PointMassEnv(dim=1, max_steps=1000)] * n_envs)
    env = MRMELVecEnv(inner, pool(), hold_steps=k)
    assert MASK_KEY in env.observation_space.spaces  # the hold reaches the policy through the mask
    model = _model(env)
    obs = env.reset()
    used, held_logp = [], []
    for t in range(30):
        obs_t = model.policy.obs_to_tensor(obs)[0]
        actions, _ = model.predict(obs, deterministic=False)
        if t % k:  # a held step: the choice is certain, so it adds nothing to the log-probability
            with th.no_grad():
                probs = model.policy.expert_probabilities(obs_t)
            held_logp.append(float(th.log(probs.max(dim=1).values).abs().max()))
        obs, _, dones, _ = env.step(actions)
        assert not dones.any()
        used.append(env.last_expert.copy())
    blocks = np.array(used).reshape(-1, k, n_envs)
    assert (blocks == blocks[:, :1]).all()  # constant within every block of k steps
    assert len(np.unique(blocks[:, 0])) > 1  # and a uniform gate does choose different experts
    assert max(held_logp) < 1e-6


def test_episode_end_releases_the_hold() -> None:
    inner = DummyVecEnv([lambda: PointMassEnv(dim=1, max_steps=4)])
    env = MRMELVecEnv(inner, pool(), hold_steps=10)
    model = _model(env)
    obs = env.reset()
    for t in range(4):
        obs, _, dones, _ = env.step(model.predict(obs, deterministic=False)[0])
        assert bool(dones[0]) == (t == 3)
        assert obs[MASK_KEY].sum() == (3 if t == 3 else 1)  # free again in the new episode


def test_controller_under_a_hold_applies_what_the_vec_env_applies() -> None:
    k = 4
    inner = DummyVecEnv([lambda: PointMassEnv(dim=1, max_steps=1000)] * 3)
    inner.seed(1)
    env = MRMELVecEnv(inner, pool(), hold_steps=k)
    model = _model(env)
    with th.no_grad():  # a most likely expert that varies with the observation
        model.policy.action_net.weight.normal_(0.0, 1.0, generator=th.Generator().manual_seed(0))
    mixer = ExpertMixer(pool(), inner.action_space, inner.observation_space, append_expert_mask=True)
    controller = MRMELController(model, mixer, deterministic=True, hold_steps=k)
    obs = env.reset()
    overridden = 0
    for _ in range(24):
        raw = env.raw_observation.copy()
        free = model.predict({**obs, MASK_KEY: np.ones_like(obs[MASK_KEY])}, deterministic=True)[0]
        actions, _ = model.predict(obs, deterministic=True)
        overridden += int((free[:, 1:].argmax(1) != actions[:, 1:].argmax(1)).sum())
        obs, _, _, _ = env.step(actions)
        np.testing.assert_array_equal(controller(raw), env.last_applied_action)
        np.testing.assert_array_equal(controller.last.expert, env.last_expert)
    assert overridden > 0  # the hold changed some choices, and the controller followed it


def test_controller_hold_needs_the_mask() -> None:
    inner = DummyVecEnv([lambda: PointMassEnv(dim=1)])
    model = _model(MRMELVecEnv(inner, pool(), hold_steps=2))
    mixer = ExpertMixer(pool(), inner.action_space, inner.observation_space)
    with pytest.raises(ValueError, match="hold_steps=2 needs a mixer with append_expert_mask=True"):
        MRMELController(model, mixer, hold_steps=2)
