"""ActiveAgentRolloutBuffer / ActiveAgentDictRolloutBuffer: only active samples are trained on."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from helpers_envs import ActiveFlagEnv, HandoverSlotEnv
from stable_baselines3 import A2C, PPO
from stable_baselines3.common.vec_env import DummyVecEnv

from mrmel_sb3 import (
    ActiveAgentDictRolloutBuffer,
    ActiveAgentRolloutBuffer,
    ConstantExpert,
    ExpertUsageCallback,
    MRMELActionSpace,
    MRMELPolicy,
    MRMELVecEnv,
    ZeroExpert,
)

OBS_SPACE = spaces.Box(-10.0, 10.0, shape=(3,), dtype=np.float32)
ACTION_SPACE = MRMELActionSpace(-1.0, 1.0, 2)


def fill(buffer: Any, active: np.ndarray, rng: np.random.Generator) -> None:
    """Fill a (buffer_size, n_envs) buffer; the obs' last entry (or observation[..., -1]) is ``active``."""
    n_steps, n_envs = active.shape
    for t in range(n_steps):
        obs = rng.normal(size=(n_envs, 3)).astype(np.float32)
        obs[:, -1] = active[t]
        obs[:, 0] = t * n_envs + np.arange(n_envs)  # sample id
        if isinstance(buffer.observation_space, spaces.Dict):
            obs = {"observation": obs, "expert_mask": np.ones((n_envs, 2), dtype=np.float32)}
        actions = np.stack([ACTION_SPACE.sample() for _ in range(n_envs)])
        buffer.add(obs, actions, rng.normal(size=n_envs), np.zeros(n_envs), th.zeros(n_envs), th.zeros(n_envs))
    buffer.compute_returns_and_advantage(th.zeros(n_envs), np.zeros(n_envs))


ACTIVE = np.array([[1, 0, 1], [0, 0, 1], [1, 1, 1], [0, 0, 0], [1, 0, 0], [1, 1, 0]], dtype=np.float32)


@pytest.mark.parametrize("batch_size", [None, 1, 4, 100])
def test_only_active_samples_are_yielded(batch_size: int | None) -> None:
    buffer = ActiveAgentRolloutBuffer(6, OBS_SPACE, ACTION_SPACE, device="cpu", n_envs=3)
    assert type(buffer) is ActiveAgentRolloutBuffer
    fill(buffer, ACTIVE, np.random.default_rng(0))
    ids = []
    for batch in buffer.get(batch_size):
        assert th.all(batch.observations[:, -1] == 1.0)
        if batch_size is not None:
            assert len(batch.observations) <= batch_size
        ids.extend(batch.observations[:, 0].long().tolist())
    expected = sorted(t * 3 + e for t, e in zip(*np.nonzero(ACTIVE)))
    assert sorted(ids) == expected  # every active sample exactly once
    assert len(ids) == int(ACTIVE.sum()) == 9
    assert buffer.active_fraction == pytest.approx(9 / 18)
    # A second epoch yields the same set again, in a fresh order.
    assert sorted(b for batch in buffer.get(batch_size) for b in batch.observations[:, 0].long().tolist()) == expected


def test_returns_and_advantages_kept_for_active_samples() -> None:
    """Sampling among active samples only must not change what SB3 computed for them."""
    buffer = ActiveAgentRolloutBuffer(6, OBS_SPACE, ACTION_SPACE, device="cpu", n_envs=3)
    fill(buffer, ACTIVE, np.random.default_rng(1))
    advantages = buffer.advantages.copy()  # (n_steps, n_envs), before flattening
    for batch in buffer.get(None):
        ids = batch.observations[:, 0].long().numpy()
        np.testing.assert_allclose(batch.advantages.numpy(), advantages[ids // 3, ids % 3], rtol=1e-6)


def test_dict_dispatch_and_active_key() -> None:
    space = spaces.Dict([("observation", OBS_SPACE), ("expert_mask", spaces.Box(0.0, 1.0, (2,), np.float32))])
    buffer = ActiveAgentRolloutBuffer(6, space, ACTION_SPACE, device="cpu", n_envs=3)
    assert isinstance(buffer, ActiveAgentDictRolloutBuffer)
    assert buffer.active_key == "observation" and buffer.active_index == -1
    by_kw = ActiveAgentRolloutBuffer(buffer_size=6, observation_space=space, action_space=ACTION_SPACE, n_envs=3)
    assert isinstance(by_kw, ActiveAgentDictRolloutBuffer) and by_kw.n_envs == 3
    fill(buffer, ACTIVE, np.random.default_rng(2))
    ids = []
    for batch in buffer.get(2):
        assert th.all(batch.observations["observation"][:, -1] == 1.0)
        assert batch.observations["expert_mask"].shape[1] == 2
        ids.extend(batch.observations["observation"][:, 0].long().tolist())
    assert len(ids) == 9 and len(set(ids)) == 9


def test_bad_active_settings_are_refused() -> None:
    with pytest.raises(ValueError, match="active_index=3 is out of range") as err:
        ActiveAgentRolloutBuffer(4, OBS_SPACE, ACTION_SPACE, active_index=3)
    assert "\n" not in str(err.value)
    space = spaces.Dict([("state", OBS_SPACE)])
    with pytest.raises(ValueError, match="active_key='observation' is not a key") as err:
        ActiveAgentRolloutBuffer(4, space, ACTION_SPACE)
    assert "\n" not in str(err.value)


def _active_env(append_mask: bool = False) -> MRMELVecEnv:
    venv = DummyVecEnv([lambda i=i: ActiveFlagEnv(episode_length=4, offset=i) for i in range(3)])
    venv.seed(0)
    experts = [ConstantExpert(0.5, name="half"), ZeroExpert()]
    return MRMELVecEnv(venv, experts, append_expert_mask=append_mask, active_key=2)  # flag in the raw Box obs


@pytest.mark.parametrize("dict_obs", [False, True])
def test_ppo_trains_on_active_samples_only(dict_obs: bool) -> None:
    env = _active_env(append_mask=dict_obs)
    model = PPO(
        MRMELPolicy,
        env,
        n_steps=12,
        batch_size=6,
        n_epochs=2,
        seed=0,
        device="cpu",
        policy_kwargs={"net_arch": [8]},
        rollout_buffer_class=ActiveAgentRolloutBuffer,
    )
    buffer = model.rollout_buffer
    assert isinstance(buffer, ActiveAgentDictRolloutBuffer if dict_obs else ActiveAgentRolloutBuffer)
    # Collect by hand to count the active samples of the rollout.
    _, callback = model._setup_learn(36, callback=None)
    model.collect_rollouts(model.env, callback, buffer, model.n_steps)
    flags = (buffer.observations["observation"] if dict_obs else buffer.observations)[..., -1]
    n_active = int((flags > 0.5).sum())
    assert 0 < n_active < flags.size
    yielded = 0
    for batch in buffer.get(None):
        obs = batch.observations["observation"] if dict_obs else batch.observations
        assert th.all(obs[:, -1] == 1.0)
        with th.no_grad():
            _, log_prob, _ = model.policy.evaluate_actions(batch.observations, batch.actions)
        th.testing.assert_close(log_prob, batch.old_log_prob, atol=1e-5, rtol=0)
        yielded += len(batch.actions)
    assert yielded == n_active
    assert buffer.active_fraction == pytest.approx(n_active / flags.size)
    # And the full PPO loop trains with it.
    before = th.cat([p.detach().flatten().clone() for p in model.policy.parameters()])
    model.learn(72, callback=ExpertUsageCallback())
    after = th.cat([p.detach().flatten() for p in model.policy.parameters()])
    assert model.num_timesteps == 72
    assert th.all(th.isfinite(after)) and not th.equal(before, after)


def test_a2c_with_active_buffer() -> None:
    model = A2C(
        MRMELPolicy,
        _active_env(),
        n_steps=6,
        seed=0,
        device="cpu",
        policy_kwargs={"net_arch": [8]},
        rollout_buffer_class=ActiveAgentRolloutBuffer,
    )
    model.learn(36)
    assert model.num_timesteps == 36
    assert 0.0 < model.rollout_buffer.active_fraction < 1.0


class EmptySlotEnv(gym.Env):
    """A slot that never holds an agent: every step is a dummy."""

    observation_space = spaces.Box(-1.0, 1.0, (2,), np.float32)
    action_space = spaces.Box(-1.0, 1.0, (1,), np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        return np.zeros(2, np.float32), {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        return np.zeros(2, np.float32), 0.0, True, False, {}


def test_rollout_without_active_samples_is_a_neutral_update() -> None:
    env = MRMELVecEnv(DummyVecEnv([EmptySlotEnv, EmptySlotEnv]), [ZeroExpert()])
    model = PPO(
        MRMELPolicy,
        env,
        n_steps=4,
        batch_size=8,
        device="cpu",
        policy_kwargs={"net_arch": [8]},
        rollout_buffer_class=ActiveAgentRolloutBuffer,
        ent_coef=0.0,
        seed=0,
    )
    before = {k: v.clone() for k, v in model.policy.state_dict().items()}
    with pytest.warns(RuntimeWarning, match="no active sample in this rollout .* the update is neutral"):
        model.learn(8)  # one rollout: a fresh optimiser has no momentum, so nothing may move
    after = model.policy.state_dict()
    assert all(th.equal(before[k], after[k]) for k in before)


# GAE across a slot handover -------------------------------------------------------------------------
def test_gae_does_not_bootstrap_across_a_slot_handover() -> None:
    """Vehicle A holds the slot for steps 0-2 and leaves (done); vehicle B takes the slot at step 3.

    A's last advantage must be ``r − V(s)``: nothing of B's value leaks into A's return. Expected values
    worked out by hand with GAE (γ = 0.9, λ = 0.8): δ_t = r_t + γ·V_{t+1}·(1 − start_{t+1}) − V_t and
    A_t = δ_t + γλ·(1 − start_{t+1})·A_{t+1}, with V_5 = 3 (B is still driving at the end).
    """
    rewards = np.array([1.0, 2.0, 3.0, 4.0, 5.0])
    values = np.array([0.5, 0.25, 2.0, 10.0, -1.0])
    starts = np.array([1.0, 0.0, 0.0, 1.0, 0.0])  # A starts at 0, B at 3 (A was done at step 2)
    # A4 = 5 + 0.9·3 − (−1) = 8.7
    # A3 = 4 + 0.9·(−1) − 10 + 0.72·8.7 = −0.636
    # A2 = 3 − 2 = 1 (A leaves: not 3 + 0.9·10 − 2 + 0.72·A3)
    # A1 = 2 + 0.9·2 − 0.25 + 0.72·1 = 4.27
    # A0 = 1 + 0.9·0.25 − 0.5 + 0.72·4.27 = 3.7994
    expected = np.array([3.7994, 4.27, 1.0, -0.636, 8.7])
    buffer = ActiveAgentRolloutBuffer(5, OBS_SPACE, ACTION_SPACE, device="cpu", gamma=0.9, gae_lambda=0.8, n_envs=1)
    for t in range(5):
        obs = np.array([[t, 0.0, 1.0]], dtype=np.float32)  # sample id, -, active
        action = ACTION_SPACE.sample()[None]
        buffer.add(obs, action, rewards[t : t + 1], starts[t : t + 1], th.tensor([values[t]]), th.zeros(1))
    buffer.compute_returns_and_advantage(last_values=th.tensor([3.0]), dones=np.zeros(1))
    np.testing.assert_allclose(buffer.advantages[:, 0], expected, rtol=1e-5)
    np.testing.assert_allclose(buffer.returns[:, 0], expected + values, rtol=1e-5)
    # What the active-agent sampling yields for A's last sample is that same r − V(s).
    batches = list(buffer.get(None))
    ids = batches[0].observations[:, 0].long().numpy()
    np.testing.assert_allclose(batches[0].advantages.numpy(), expected[ids], rtol=1e-5)


@pytest.mark.parametrize("truncate", [False, True], ids=["terminated", "truncated"])
def test_ppo_rollout_keeps_vehicles_apart_at_a_handover(truncate: bool) -> None:
    """A real PPO rollout through MRMELVecEnv: the leaving vehicle's last advantage is ``r − V(s)``
    (terminated) or ``r + γ·V(its own terminal observation) − V(s)`` (truncated), never from the next vehicle."""
    gamma = 0.9
    venv = DummyVecEnv([lambda: HandoverSlotEnv(length=3, truncate=truncate) for _ in range(2)])
    env = MRMELVecEnv(venv, [ConstantExpert(0.5, name="half"), ZeroExpert()])
    model = PPO(
        MRMELPolicy,
        env,
        n_steps=8,
        batch_size=8,
        n_epochs=1,
        gamma=gamma,
        gae_lambda=0.95,
        seed=0,
        device="cpu",
        policy_kwargs={"net_arch": [8]},
        rollout_buffer_class=ActiveAgentRolloutBuffer,
    )
    buffer = model.rollout_buffer
    _, callback = model._setup_learn(16, callback=None)
    model.collect_rollouts(model.env, callback, buffer, model.n_steps)
    obs, values = buffer.observations, buffer.values  # (n_steps, n_envs, 3), (n_steps, n_envs)
    leaving = np.argwhere(obs[:, :, 1] == 2)  # the last step of a vehicle (t = length − 1)
    assert len(leaving) >= 4
    for step, slot in leaving:
        if step + 1 < buffer.buffer_size:  # the next vehicle took the slot: its first sample starts an episode
            assert buffer.episode_starts[step + 1, slot] == 1.0
            assert obs[step + 1, slot, 0] == obs[step, slot, 0] + 1 and obs[step + 1, slot, 1] == 0
        reward = HandoverSlotEnv.reward_of(obs[step, slot])
        if truncate:
            terminal = th.tensor([[obs[step, slot, 0], 3.0, 1.0]])  # the leaving vehicle's own last observation
            with th.no_grad():
                reward += gamma * float(model.policy.predict_values(terminal)[0, 0])
        assert buffer.advantages[step, slot] == pytest.approx(reward - values[step, slot], rel=1e-5, abs=1e-5)
