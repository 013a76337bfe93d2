"""MRMELDistribution: closed-form log-prob and entropy, sampling, masking and soft gating."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch as th

from mrmel_sb3 import MRMELDistribution
from mrmel_sb3.distributions import masked_logits

D, K, N = 2, 4, 5


def params(seed: int = 0) -> tuple[th.Tensor, th.Tensor]:
    gen = th.Generator().manual_seed(seed)
    head = th.randn(N, D + K, generator=gen)
    log_std = th.randn(D, generator=gen) * 0.5
    return head, log_std


def np_log_softmax(z: np.ndarray) -> np.ndarray:
    z = z - z.max(axis=-1, keepdims=True)
    return z - np.log(np.exp(z).sum(axis=-1, keepdims=True))


@pytest.mark.parametrize(("w_res", "w_exp"), [(1.0, 1.0), (0.3, 2.5), (0.0, 1.0), (1.0, 0.0)])
def test_entropy_closed_form(w_res: float, w_exp: float) -> None:
    head, log_std = params()
    dist = MRMELDistribution(D, K, residual_entropy_weight=w_res, expert_entropy_weight=w_exp)
    dist.proba_distribution(head, log_std)
    sigma = np.exp(log_std.double().numpy())
    h_gauss = np.sum(0.5 * np.log(2 * np.pi * np.e * sigma**2))
    logp = np_log_softmax(head[:, D:].double().numpy())
    h_cat = -(np.exp(logp) * logp).sum(axis=1)
    np.testing.assert_allclose(dist.residual_entropy().numpy(), np.full(N, h_gauss), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(dist.expert_entropy().numpy(), h_cat, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(dist.entropy().numpy(), w_res * h_gauss + w_exp * h_cat, rtol=1e-5, atol=1e-5)


def test_log_prob_closed_form_hard() -> None:
    head, log_std = params(1)
    dist = MRMELDistribution(D, K).proba_distribution(head, log_std)
    gen = th.Generator().manual_seed(3)
    residual = th.randn(N, D, generator=gen)
    expert = th.tensor([0, 3, 1, 2, 3])
    actions = th.cat([residual, th.nn.functional.one_hot(expert, K).float()], dim=1)
    mean, sigma = head[:, :D].double().numpy(), np.exp(log_std.double().numpy())
    r = residual.double().numpy()
    gauss = (-0.5 * ((r - mean) / sigma) ** 2 - np.log(sigma) - 0.5 * math.log(2 * math.pi)).sum(axis=1)
    cat = np_log_softmax(head[:, D:].double().numpy())[np.arange(N), expert.numpy()]
    np.testing.assert_allclose(dist.log_prob(actions).numpy(), gauss + cat, rtol=1e-5, atol=1e-5)


def test_mode_is_mean_and_most_likely_expert() -> None:
    head, log_std = params(2)
    dist = MRMELDistribution(D, K).proba_distribution(head, log_std)
    mode = dist.mode()
    th.testing.assert_close(mode[:, :D], head[:, :D])
    expected = th.nn.functional.one_hot(head[:, D:].argmax(dim=1), K).float()
    th.testing.assert_close(mode[:, D:], expected)
    th.testing.assert_close(dist.get_actions(deterministic=True), mode)


def test_sampled_one_hots_valid_and_frequencies_match_softmax() -> None:
    th.manual_seed(0)
    logits = th.tensor([[1.0, 0.0, -1.0, 0.5]])
    n = 20000
    head = th.cat([th.zeros(n, D), logits.expand(n, K)], dim=1)
    dist = MRMELDistribution(D, K).proba_distribution(head, th.zeros(D))
    samples = dist.sample()
    tail = samples[:, D:]
    assert th.all((tail == 0) | (tail == 1))
    assert th.all(tail.sum(dim=1) == 1)
    counts = tail.sum(dim=0).double().numpy()
    expected = n * th.softmax(logits[0].double(), dim=0).numpy()
    chi2 = float(((counts - expected) ** 2 / expected).sum())
    assert chi2 < 16.27, (counts, expected)  # 99.9 % quantile of chi-square with 3 dof
    # The Gaussian part is N(0, 1) here.
    residual = samples[:, :D]
    assert abs(float(residual.mean())) < 0.03 and abs(float(residual.std()) - 1.0) < 0.03


def test_hard_log_prob_gradient_reaches_mean_and_logits() -> None:
    head, log_std = params(4)
    head.requires_grad_(True)
    log_std.requires_grad_(True)
    dist = MRMELDistribution(D, K).proba_distribution(head, log_std)
    actions = dist.sample().detach()
    dist.log_prob(actions).sum().backward()
    assert head.grad is not None and log_std.grad is not None
    assert th.all(head.grad[:, :D].abs().sum(dim=1) > 0)
    assert th.all(head.grad[:, D:].abs().sum(dim=1) > 0)
    assert float(log_std.grad.abs().sum()) > 0


# Masking -------------------------------------------------------------------------------------------
def test_masked_experts_have_zero_probability_and_are_never_sampled() -> None:
    th.manual_seed(1)
    n = 4000
    mask = th.tensor([[1, 0, 1, 0], [0, 0, 0, 1], [1, 1, 1, 1], [0, 1, 0, 0]], dtype=th.float32).repeat(n // 4, 1)
    head = th.cat([th.zeros(n, D), th.full((n, K), 2.0)], dim=1)
    head[:, D + 1] = 50.0  # expert 1 very attractive unless masked
    dist = MRMELDistribution(D, K).proba_distribution(head, th.zeros(D), expert_mask=mask)
    probs = dist.categorical.probs  # type: ignore[union-attr]
    assert th.all(probs[mask == 0] == 0.0)
    th.testing.assert_close(probs.sum(dim=1), th.ones(n))
    chosen = dist.sample()[:, D:].argmax(dim=1)
    assert th.all(mask[th.arange(n), chosen] == 1.0)
    # Deterministic choice never masked either (expert 1 wins only where available).
    mode_choice = dist.mode()[:, D:].argmax(dim=1)
    assert th.all(mask[th.arange(n), mode_choice] == 1.0)
    assert th.all(th.isfinite(dist.entropy()))
    assert th.all(th.isfinite(dist.log_prob(dist.sample())))


def test_all_masked_row_stays_a_valid_distribution() -> None:
    head, log_std = params(5)
    mask = th.ones(N, K, dtype=th.bool)
    mask[2] = False  # no expert available in row 2
    mask[3, :2] = False
    dist = MRMELDistribution(D, K).proba_distribution(head, log_std, expert_mask=mask)
    probs = dist.categorical.probs  # type: ignore[union-attr]
    th.testing.assert_close(probs.sum(dim=1), th.ones(N))
    th.testing.assert_close(probs[2], th.softmax(head[2, D:], dim=0))  # unmasked, as documented
    assert th.all(probs[3, :2] == 0.0)
    assert th.all(th.isfinite(dist.entropy())) and th.all(th.isfinite(dist.log_prob(dist.sample())))


def test_masked_logits_accepts_bool_and_float_and_none() -> None:
    logits = th.zeros(2, 3)
    assert masked_logits(logits, None) is logits
    as_bool = masked_logits(logits, th.tensor([[True, False, True], [False, False, False]]))
    as_float = masked_logits(logits, th.tensor([[1.0, 0.0, 1.0], [0.0, 0.0, 0.0]]))
    th.testing.assert_close(as_bool, as_float)
    assert float(as_bool[0, 1]) == th.finfo(th.float32).min
    th.testing.assert_close(as_bool[1], th.zeros(3))


def test_masked_log_prob_gradient_is_finite() -> None:
    head, log_std = params(6)
    head.requires_grad_(True)
    mask = th.ones(N, K)
    mask[:, 0] = 0
    dist = MRMELDistribution(D, K).proba_distribution(head, log_std, expert_mask=mask)
    (dist.log_prob(dist.sample().detach()).sum() + dist.entropy().sum()).backward()
    assert head.grad is not None and th.all(th.isfinite(head.grad))
    assert th.all(head.grad[:, D] == 0)  # the masked logit gets no gradient


# Soft gating --------------------------------------------------------------------------------------
def soft_params(seed: int = 7) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
    head, log_std = params(seed)
    nominal = th.randn(N, K, D, generator=th.Generator().manual_seed(seed + 100)) * 2.0
    return head, log_std, nominal


def test_soft_mean_is_gated_mixture_plus_residual_mean() -> None:
    head, log_std, nominal = soft_params()
    dist = MRMELDistribution(D, K, gating="soft").proba_distribution(head, log_std, nominal)
    w = th.softmax(head[:, D:], dim=1)
    expected = head[:, :D] + (w[:, :, None] * nominal).sum(dim=1)
    th.testing.assert_close(dist.mean, expected)
    mode = dist.mode()
    th.testing.assert_close(mode[:, :D], expected)
    th.testing.assert_close(mode[:, D:], w)
    th.testing.assert_close(dist.sample()[:, D:], w)  # the tail is the gate, never sampled


def test_soft_log_prob_ignores_the_weights_tail() -> None:
    head, log_std, nominal = soft_params()
    dist = MRMELDistribution(D, K, gating="soft").proba_distribution(head, log_std, nominal)
    final = th.randn(N, D, generator=th.Generator().manual_seed(0))
    lp_a = dist.log_prob(th.cat([final, th.full((N, K), 1.0 / K)], dim=1))
    lp_b = dist.log_prob(th.cat([final, th.nn.functional.one_hot(th.arange(N) % K, K).float()], dim=1))
    assert th.equal(lp_a, lp_b)
    expected = th.distributions.Normal(dist.mean, log_std.exp()).log_prob(final).sum(dim=1)  # type: ignore[arg-type]
    th.testing.assert_close(lp_a, expected)


def test_soft_log_prob_gradient_reaches_the_gate() -> None:
    head, log_std, nominal = soft_params()
    head.requires_grad_(True)
    dist = MRMELDistribution(D, K, gating="soft").proba_distribution(head, log_std, nominal)
    final = th.randn(N, D, generator=th.Generator().manual_seed(1)) * 3.0
    dist.log_prob(th.cat([final, th.zeros(N, K)], dim=1)).sum().backward()
    assert head.grad is not None
    gate_grad = head.grad[:, D:]
    assert th.all(gate_grad.abs().sum(dim=1) > 1e-6)


def test_soft_entropy_uses_gate_entropy() -> None:
    head, log_std, nominal = soft_params()
    dist = MRMELDistribution(D, K, "soft", residual_entropy_weight=0.5, expert_entropy_weight=0.1)
    dist.proba_distribution(head, log_std, nominal)
    w = th.softmax(head[:, D:].double(), dim=1)
    h_gate = -(w * w.log()).sum(dim=1)
    h_gauss = (0.5 * th.log(2 * math.pi * math.e * th.exp(2 * log_std.double()))).sum()
    th.testing.assert_close(dist.entropy().double(), 0.5 * h_gauss + 0.1 * h_gate, rtol=1e-5, atol=1e-5)


def test_soft_without_nominal_is_refused() -> None:
    head, log_std = params()
    with pytest.raises(ValueError, match="soft gating needs nominal_actions") as err:
        MRMELDistribution(D, K, gating="soft").proba_distribution(head, log_std)
    assert "\n" not in str(err.value)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"gating": "mixed"}, "gating='mixed' is invalid"),
        ({"residual_entropy_weight": -1.0}, "residual_entropy_weight=-1.0 is invalid"),
        ({"expert_entropy_weight": float("nan")}, "expert_entropy_weight=nan is invalid"),
    ],
)
def test_bad_distribution_arguments(kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match) as err:
        MRMELDistribution(D, K, **kwargs)
    assert "\n" not in str(err.value)
