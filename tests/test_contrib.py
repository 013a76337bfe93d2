"""sb3-contrib and the SB3 algorithm zoo: TRPO's KL, RecurrentPPO's MRMELLstmPolicy, off-policy refusal,
and the warning for a non-MRMEL policy over an MRMEL env."""

from __future__ import annotations

import copy
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch as th
from helpers_envs import PointMassEnv, RecordingExpert
from stable_baselines3 import A2C, DDPG, DQN, PPO, SAC, TD3
from stable_baselines3.common.distributions import kl_divergence
from stable_baselines3.common.vec_env import DummyVecEnv

from mrmel_sb3 import ConstantExpert, ExpertUsageCallback, MRMELPolicy, MRMELVecEnv, ZeroExpert
from mrmel_sb3.distributions import MRMELDistribution

sb3_contrib = pytest.importorskip("sb3_contrib", reason="sb3-contrib is not installed (tests extra)")
from sb3_contrib import TRPO, RecurrentPPO  # noqa: E402

from mrmel_sb3.recurrent import MRMELLstmPolicy  # noqa: E402


def point_env(n_envs: int = 2, seed: int = 0, **kwargs: Any) -> MRMELVecEnv:
    venv = DummyVecEnv([lambda: PointMassEnv(dim=1, max_steps=10) for _ in range(n_envs)])
    venv.seed(seed)
    experts = [RecordingExpert("p_ctrl", dim=1, gain=0.8), ConstantExpert(-1.0, name="away"), ZeroExpert(name="zero")]
    return MRMELVecEnv(venv, experts, **kwargs)


# KL divergence (TRPO's trust region) --------------------------------------------------------------------
def gaussian_kl(mu_p: np.ndarray, s_p: np.ndarray, mu_q: np.ndarray, s_q: np.ndarray) -> np.ndarray:
    return (np.log(s_q / s_p) + (s_p**2 + (mu_p - mu_q) ** 2) / (2 * s_q**2) - 0.5).sum(axis=-1)


def categorical_kl(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    terms = np.where(p > 0, p * (np.log(np.where(p > 0, p, 1.0)) - np.log(q)), 0.0)
    return terms.sum(axis=-1)


def softmax(z: np.ndarray) -> np.ndarray:
    e = np.exp(z - z.max(axis=-1, keepdims=True))
    return e / e.sum(axis=-1, keepdims=True)


@pytest.mark.parametrize("masked", [False, True])
def test_hard_kl_is_gaussian_kl_plus_categorical_kl(masked: bool) -> None:
    rng = np.random.default_rng(0)
    d, k, n = 2, 3, 5
    head_p, head_q = rng.normal(size=(2, n, d + k))
    log_std_p, log_std_q = np.array([0.1, -0.4]), np.array([-0.2, 0.3])
    mask = np.array([[1, 1, 0]] * n, dtype=np.float32) if masked else None
    dist = MRMELDistribution(d, k)
    mask_t = None if mask is None else th.as_tensor(mask)
    p = copy.copy(dist.proba_distribution(th.as_tensor(head_p), th.as_tensor(log_std_p), expert_mask=mask_t))
    q = copy.copy(dist.proba_distribution(th.as_tensor(head_q), th.as_tensor(log_std_q), expert_mask=mask_t))

    kl = kl_divergence(p, q).numpy()  # SB3's function, as TRPO calls it

    logits_p, logits_q = head_p[:, d:], head_q[:, d:]
    if masked:  # a masked expert has probability 0 under both: it adds nothing
        logits_p, logits_q = logits_p[:, :2], logits_q[:, :2]
    expected = gaussian_kl(head_p[:, :d], np.exp(log_std_p), head_q[:, :d], np.exp(log_std_q)) + categorical_kl(
        softmax(logits_p), softmax(logits_q)
    )
    np.testing.assert_allclose(kl, expected, rtol=1e-6)
    np.testing.assert_allclose(kl_divergence(p, p).numpy(), 0.0, atol=1e-9)


def test_soft_kl_is_the_gaussian_kl_around_the_gated_means() -> None:
    rng = np.random.default_rng(1)
    d, k, n = 1, 2, 4
    head_p, head_q = rng.normal(size=(2, n, d + k))
    nominal = rng.normal(size=(n, k, d))
    dist = MRMELDistribution(d, k, gating="soft")
    log_std = th.tensor([-0.5])
    nominal_t = th.as_tensor(nominal)
    p = copy.copy(dist.proba_distribution(th.as_tensor(head_p), log_std, nominal_actions=nominal_t))
    q = copy.copy(dist.proba_distribution(th.as_tensor(head_q), log_std, nominal_actions=nominal_t))

    mean_p = head_p[:, :d] + np.einsum("nk,nkd->nd", softmax(head_p[:, d:]), nominal)
    mean_q = head_q[:, :d] + np.einsum("nk,nkd->nd", softmax(head_q[:, d:]), nominal)
    sigma = np.exp(np.array([-0.5]))
    np.testing.assert_allclose(kl_divergence(p, q).numpy(), gaussian_kl(mean_p, sigma, mean_q, sigma), rtol=1e-6)


def test_kl_is_differentiable_for_trpo() -> None:
    head = th.zeros(3, 4, requires_grad=True)
    dist = MRMELDistribution(1, 3)
    old = copy.copy(dist.proba_distribution(th.randn(3, 4), th.zeros(1)))
    new = dist.proba_distribution(head, th.zeros(1))
    kl_divergence(new, old).mean().backward()
    assert head.grad is not None and th.all(head.grad.abs().sum(dim=0) > 0)


@pytest.mark.parametrize("gating", ["hard", "soft"])
def test_trpo_update_moves_the_policy_within_its_trust_region(gating: str) -> None:
    env = point_env(gating=gating)
    model = TRPO(
        MRMELPolicy,
        env,
        n_steps=32,
        batch_size=32,
        target_kl=0.01,
        seed=0,
        device="cpu",
        policy_kwargs={"net_arch": [8]},
    )
    old_policy = copy.deepcopy(model.policy)
    model.learn(64)  # one rollout of 32 steps × 2 envs, one TRPO update
    assert model.logger.name_to_value["train/is_line_search_success"] == 1.0
    # Measured on the update's own data: the new policy moved, by less than target_kl.
    data = next(model.rollout_buffer.get(batch_size=None))
    with th.no_grad():
        old = copy.copy(old_policy.get_distribution(data.observations))
        kl = float(kl_divergence(model.policy.get_distribution(data.observations), old).mean())
    assert 0.0 < kl < 0.01
    assert kl == pytest.approx(model.logger.name_to_value["train/kl_divergence_loss"], rel=1e-4)


# RecurrentPPO ------------------------------------------------------------------------------------------
def test_recurrent_ppo_learns_the_good_expert_and_round_trips(tmp_path: Path) -> None:
    env = point_env(n_envs=4)
    model = RecurrentPPO(
        MRMELLstmPolicy,
        env,
        n_steps=32,
        batch_size=64,
        n_epochs=4,
        learning_rate=3e-3,
        ent_coef=0.0,
        seed=0,
        device="cpu",
        policy_kwargs={"net_arch": [16], "lstm_hidden_size": 16},
    )
    model.learn(128)
    share_before = env.expert_usage()["expert_share/p_ctrl"]
    model.learn(4096, reset_num_timesteps=False)
    env.reset_expert_usage()
    model.learn(128, reset_num_timesteps=False)
    # "away" pushes from the target: the gate learns to prefer the P-controller over it.
    usage = env.expert_usage()
    assert usage["expert_share/p_ctrl"] > max(share_before, 0.5)
    assert usage["expert_share/away"] < 0.2

    model.save(tmp_path / "rppo")
    loaded = RecurrentPPO.load(tmp_path / "rppo", env=point_env(n_envs=4), device="cpu")
    assert isinstance(loaded.policy, MRMELLstmPolicy)
    obs = env.reset()
    state, state_l = None, None
    starts = np.ones(env.num_envs, dtype=bool)
    for _ in range(5):  # several steps: the LSTM states must match too
        action, state = model.predict(obs, state=state, episode_start=starts, deterministic=True)
        action_l, state_l = loaded.predict(obs, state=state_l, episode_start=starts, deterministic=True)
        np.testing.assert_array_equal(action, action_l)
        np.testing.assert_array_equal(action[:, 1:].sum(axis=1), 1.0)  # exact one-hot tails
        obs, _, dones, _ = env.step(action)
        starts = dones


@pytest.mark.parametrize("kwargs", [{"gating": "soft"}, {"append_expert_mask": True}], ids=["soft", "mask"])
def test_recurrent_ppo_with_dict_observations(kwargs: dict[str, Any]) -> None:
    env = point_env(**kwargs)
    model = RecurrentPPO(
        MRMELLstmPolicy,
        env,
        n_steps=8,
        batch_size=16,
        n_epochs=1,
        seed=0,
        device="cpu",
        policy_kwargs={"net_arch": [8], "lstm_hidden_size": 8},
    )
    model.learn(32)
    assert model.policy.expert_mask_key == ("expert_mask" if "append_expert_mask" in kwargs else None)
    assert model.policy.pop_entropy_stats()["expert_entropy"] > 0


def test_lstm_policy_refuses_what_mrmel_policy_refuses() -> None:
    with pytest.raises(ValueError, match="MRMELLstmPolicy: use_sde=True is not supported"):
        RecurrentPPO(MRMELLstmPolicy, point_env(), use_sde=True, device="cpu")
    plain = DummyVecEnv([lambda: PointMassEnv(dim=1)])
    with pytest.raises(ValueError, match="is not an MRMELActionSpace"):
        RecurrentPPO(MRMELLstmPolicy, plain, device="cpu")


# Off-policy algorithms and non-MRMEL policies -----------------------------------------------------------
@pytest.mark.parametrize("algo", [SAC, TD3, DDPG])
def test_off_policy_algorithms_are_refused_in_one_line(algo: type) -> None:
    with pytest.raises(AttributeError, match="MRMEL is on-policy; use PPO, A2C") as err:
        algo(MRMELPolicy, point_env(), device="cpu")
    assert "\n" not in str(err.value)


def test_dqn_refuses_the_mrmel_action_space() -> None:
    # DQN checks the action space before building any policy; SB3's own one-line message names it.
    with pytest.raises(AssertionError, match=r"only supports .*Discrete.* but MRMELActionSpace"):
        DQN(MRMELPolicy, point_env(), device="cpu")


def test_off_policy_guard_does_not_hide_real_attributes() -> None:
    policy = PPO(MRMELPolicy, point_env(), device="cpu", policy_kwargs={"net_arch": [8]}).policy
    assert not hasattr(policy, "actor")
    assert isinstance(policy.action_net, th.nn.Linear)
    with pytest.raises(AttributeError, match="has no attribute 'nope'"):
        policy.nope  # noqa: B018


@pytest.mark.parametrize(
    ("algo", "kwargs"),
    [(PPO, {"n_steps": 8, "batch_size": 16}), (SAC, {"learning_starts": 0, "buffer_size": 100})],
    ids=["PPO", "SAC"],
)
def test_plain_gaussian_policy_over_mrmel_env_warns(algo: type, kwargs: dict[str, Any]) -> None:
    model = algo("MlpPolicy", point_env(), device="cpu", seed=0, policy_kwargs={"net_arch": [8]}, **kwargs)
    with pytest.warns(UserWarning, match=r"not a one-hot: the policy is probably not mrmel_sb3.MRMELPolicy"):
        model.learn(16)


def test_plain_policy_warns_in_the_callback_too() -> None:
    model = PPO("MlpPolicy", point_env(), n_steps=8, batch_size=16, device="cpu", policy_kwargs={"net_arch": [8]})
    with pytest.warns(UserWarning, match="ExpertUsageCallback: the policy is a ActorCriticPolicy"):
        model.learn(16, callback=ExpertUsageCallback())


@pytest.mark.parametrize("algo", [PPO, A2C, TRPO])
def test_mrmel_policies_never_trigger_the_warning(algo: type) -> None:
    model = algo(MRMELPolicy, point_env(), n_steps=8, device="cpu", seed=0, policy_kwargs={"net_arch": [8]})
    with warnings.catch_warnings():
        warnings.filterwarnings("error", message=".*expert part.*")
        warnings.filterwarnings("error", message=".*ExpertUsageCallback.*")
        model.learn(32, callback=ExpertUsageCallback())
