"""A residual per expert: log-prob, sampling, mode, entropy and KL in closed form; PPO trains and round-trips."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch as th
from helpers_envs import PointMassEnv
from stable_baselines3 import PPO
from stable_baselines3.common.distributions import kl_divergence
from stable_baselines3.common.vec_env import DummyVecEnv

from mrmel_sb3 import ConstantExpert, MRMELDistribution, MRMELPolicy, MRMELVecEnv, ZeroExpert

D, K, N = 2, 3, 6


def _head(seed: int) -> tuple[th.Tensor, th.Tensor]:
    gen = th.Generator().manual_seed(seed)
    return th.randn(N, K * D + K, generator=gen), th.randn(D, generator=gen) * 0.5


def _np_log_softmax(z: np.ndarray) -> np.ndarray:
    z = z - z.max(axis=-1, keepdims=True)
    return z - np.log(np.exp(z).sum(axis=-1, keepdims=True))


def _gauss_logpdf(x: np.ndarray, mean: np.ndarray, sigma: np.ndarray) -> np.ndarray:
    return (-0.5 * ((x - mean) / sigma) ** 2 - np.log(sigma) - 0.5 * math.log(2 * math.pi)).sum(axis=-1)


def test_log_prob_uses_the_chosen_experts_residual_mean() -> None:
    head, log_std = _head(0)
    dist = MRMELDistribution(D, K, residual_per_expert=True).proba_distribution(head, log_std)
    assert dist.head_dim == K * D + K
    expert = th.tensor([0, 2, 1, 1, 0, 2])
    residual = th.randn(N, D, generator=th.Generator().manual_seed(1))
    actions = th.cat([residual, th.nn.functional.one_hot(expert, K).float()], dim=1)
    means = head[:, : K * D].double().numpy().reshape(N, K, D)[np.arange(N), expert.numpy()]
    sigma = np.exp(log_std.double().numpy())
    cat = _np_log_softmax(head[:, K * D :].double().numpy())[np.arange(N), expert.numpy()]
    expected = _gauss_logpdf(residual.double().numpy(), means, sigma) + cat
    np.testing.assert_allclose(dist.log_prob(actions).numpy(), expected, rtol=1e-5, atol=1e-5)
    # the torch distribution TRPO reads gives the same log-prob
    np.testing.assert_allclose(dist.distribution.log_prob(actions).numpy(), expected, rtol=1e-5, atol=1e-5)


def test_mode_is_the_most_likely_experts_mean() -> None:
    head, log_std = _head(2)
    dist = MRMELDistribution(D, K, residual_per_expert=True).proba_distribution(head, log_std)
    mode = dist.mode().numpy()
    best = head[:, K * D :].argmax(dim=1).numpy()
    np.testing.assert_allclose(mode[:, :D], head[:, : K * D].numpy().reshape(N, K, D)[np.arange(N), best])
    np.testing.assert_array_equal(mode[:, D:].argmax(axis=1), best)


def test_samples_centre_on_their_experts_mean() -> None:
    # two experts with far-apart residual means: each sample's residual lies near its expert's mean
    head = th.zeros(4000, 2 * 1 + 2)
    head[:, 0], head[:, 1] = -5.0, 5.0
    dist = MRMELDistribution(1, 2, residual_per_expert=True).proba_distribution(head, th.tensor([-2.0]))
    th.manual_seed(0)
    sample = dist.sample()
    chosen = sample[:, 1:].argmax(dim=1)
    np.testing.assert_allclose(sample[chosen == 0, 0].mean().item(), -5.0, atol=0.02)
    np.testing.assert_allclose(sample[chosen == 1, 0].mean().item(), 5.0, atol=0.02)
    assert 0.45 < (chosen == 0).float().mean().item() < 0.55


def test_entropy_and_kl_closed_form() -> None:
    (head_p, std_p), (head_q, std_q) = _head(3), _head(4)
    p = MRMELDistribution(D, K, residual_per_expert=True).proba_distribution(head_p, std_p)
    q = MRMELDistribution(D, K, residual_per_expert=True).proba_distribution(head_q, std_q)
    sp, sq = np.exp(std_p.double().numpy()), np.exp(std_q.double().numpy())
    h_gauss = np.sum(0.5 * np.log(2 * np.pi * np.e * sp**2))
    np.testing.assert_allclose(p.residual_entropy().numpy(), np.full(N, h_gauss), rtol=1e-5)
    # KL of the joint over (expert, residual): KL(Cat) + sum_k p_k KL(N_pk || N_qk)
    lp, lq = _np_log_softmax(head_p[:, K * D :].double().numpy()), _np_log_softmax(head_q[:, K * D :].double().numpy())
    mp = head_p[:, : K * D].double().numpy().reshape(N, K, D)
    mq = head_q[:, : K * D].double().numpy().reshape(N, K, D)
    kl_gauss = (np.log(sq / sp) + (sp**2 + (mp - mq) ** 2) / (2 * sq**2) - 0.5).sum(axis=-1)
    expected = (np.exp(lp) * (lp - lq)).sum(axis=1) + (np.exp(lp) * kl_gauss).sum(axis=1)
    np.testing.assert_allclose(kl_divergence(p, q).numpy(), expected, rtol=1e-5, atol=1e-6)
    shared = MRMELDistribution(D, K).proba_distribution(head_q[:, D * (K - 1) :], std_q)
    with pytest.raises(ValueError, match="shared and a per-expert residual"):
        kl_divergence(p, shared)


def test_soft_gating_mixes_each_experts_nominal_plus_residual() -> None:
    head, log_std = _head(5)
    nominal = th.randn(N, K, D, generator=th.Generator().manual_seed(6))
    dist = MRMELDistribution(D, K, gating="soft", residual_per_expert=True)
    dist.proba_distribution(head, log_std, nominal_actions=nominal)
    w = th.softmax(head[:, K * D :], dim=1)
    expected = th.einsum("nk,nkd->nd", w, nominal + head[:, : K * D].reshape(N, K, D))
    np.testing.assert_allclose(dist.mode()[:, :D].numpy(), expected.numpy(), rtol=1e-5, atol=1e-6)


def _env() -> MRMELVecEnv:
    experts = [ConstantExpert(0.5, name="up"), ZeroExpert(), ConstantExpert(-0.5, name="down")]
    return MRMELVecEnv(DummyVecEnv([lambda: PointMassEnv(dim=1)] * 4), experts)


def test_ppo_trains_and_round_trips_with_a_residual_per_expert(tmp_path) -> None:
    env = _env()
    kwargs = {"residual_per_expert": True, "expert_prior": [0.6, 0.2, 0.2]}
    model = PPO(MRMELPolicy, env, n_steps=32, batch_size=64, n_epochs=2, policy_kwargs=kwargs, device="cpu", seed=0)
    head = model.policy.action_net
    assert head.out_features == 3 * 1 + 3
    obs = env.reset()
    probs = model.policy.expert_probabilities(th.as_tensor(obs)).numpy()
    np.testing.assert_allclose(probs, [[0.6, 0.2, 0.2]] * 4, atol=0.01)  # the prior sets the logits' bias
    before = head.weight.detach().clone()
    model.learn(256)
    assert not th.allclose(before, head.weight)  # PPO's loss reaches the per-expert head
    model.save(tmp_path / "m.zip")
    loaded = PPO.load(tmp_path / "m.zip", device="cpu")
    assert loaded.policy.residual_per_expert
    a, _ = model.predict(obs, deterministic=True)
    b, _ = loaded.predict(obs, deterministic=True)
    np.testing.assert_array_equal(a, b)
