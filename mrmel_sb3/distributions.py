"""The MRMEL action distribution: Gaussian residual × categorical expert choice (or a soft gate).

Flat actions follow :class:`~mrmel_sb3.spaces.MRMELActionSpace`: ``[residual (d) | expert part (K)]``.

Hard gating (the paper)
    ``log π(a|s) = log N(a_res; μ, σ) + log Cat(argmax a_exp; softmax(z))``;
    ``H = w_res · H_N + w_exp · H_Cat``. Samples and modes carry a one-hot expert part.

Soft gating (the paper names it, did not build it)
    gate weights ``w = softmax(z)``; the Gaussian is over the *final* action, centred on
    ``Σ_k w_k · nominal_k + μ`` (nominal actions come from the observation), so the policy gradient
    reaches the gate through the mean. ``log π`` is the Gaussian log-prob of the action head only (the
    weights tail is a deterministic function of the state, stored for logging);
    ``H = w_res · H_N + w_exp · H(w)``, the second term being an optional regulariser on the gate.

The entropy weights ``w_res`` and ``w_exp`` multiply SB3's ``ent_coef``: the effective coefficient of the
residual entropy is ``ent_coef · w_res`` and that of the expert choice ``ent_coef · w_exp``.

A residual per expert (``residual_per_expert=True``; our variant, not the paper's)
    The head emits K residual means, one per expert, instead of one: the residual then depends on the
    chosen expert, so "expert k plus its correction" are K distinct behaviours and choosing between
    them matters (a shared residual must compensate for every expert at once). Hard gating:
    ``log π(a|s) = log N(a_res; μ_k, σ) + log Cat(k; softmax(z))`` with ``k`` the chosen expert;
    soft gating: the Gaussian is centred on ``Σ_k w_k · (nominal_k + μ_k)``. σ is shared by the experts,
    so the entropy is that of the shared residual.

KL divergence (for TRPO)
    ``MRMELDistribution.distribution`` is a :class:`MRMELTorchDistribution`, a torch distribution with a
    KL registered through ``torch.distributions.kl.register_kl``, so SB3's ``kl_divergence(p, q)`` (which
    sb3-contrib's TRPO calls) works unchanged. Hard gating: residual and choice are independent, so
    ``KL = Σ_d KL(N_p ‖ N_q) + KL(Cat_p ‖ Cat_q)`` (a residual per expert: ``KL(Cat_p ‖ Cat_q) +
    Σ_k p_k Σ_d KL(N_pk ‖ N_qk)``, the KL of the joint over expert and residual). Soft gating: the action is the Gaussian head alone
    (the weights are a function of the state), so ``KL = Σ_d KL(N_p ‖ N_q)`` with the gated means.
"""

from __future__ import annotations

import math
from typing import Self

import torch as th
from stable_baselines3.common.distributions import Distribution
from torch import nn
from torch.distributions import Categorical, Normal
from torch.distributions import Distribution as TorchDistribution
from torch.distributions.kl import kl_divergence as torch_kl_divergence
from torch.distributions.kl import register_kl

from mrmel_sb3.spaces import GATINGS, Gating


def masked_logits(logits: th.Tensor, mask: th.Tensor | None) -> th.Tensor:
    """Give masked experts (mask False) a logit of ``finfo.min``, i.e. zero probability.

    Rows where no expert is available are left unmasked, so the distribution stays defined
    (this happens on empty slots of many-agent envs, whose samples are not trained on).

    :param logits: raw logits, shape ``(n, K)``
    :param mask: availability, bool or {0, 1} float, shape ``(n, K)``; ``None`` for no mask
    """
    if mask is None:
        return logits
    mask = mask > 0.5 if mask.dtype != th.bool else mask
    mask = mask | ~mask.any(dim=-1, keepdim=True)
    return logits.masked_fill(~mask, th.finfo(logits.dtype).min)


class MRMELTorchDistribution(TorchDistribution):
    """The MRMEL action distribution as a torch distribution (what SB3 reads as ``.distribution``).

    :param gaussian: the residual (hard) or final-action (soft) Gaussian, batch shape ``(n, d)``
    :param categorical: the expert choice (hard) or gate (soft), batch shape ``(n,)`` over K
    :param gating: ``"hard"`` or ``"soft"``
    :param per_expert: hard gating with a residual per expert: ``gaussian`` has batch shape ``(n, K, d)``
    """

    arg_constraints: dict = {}  # parameters are validated by the two parts

    def __init__(self, gaussian: Normal, categorical: Categorical, gating: Gating, per_expert: bool = False) -> None:
        self.gaussian = gaussian
        self.categorical = categorical
        self.gating = gating
        self.per_expert = per_expert
        self.residual_dim = int(gaussian.mean.shape[-1])
        n_experts = int(categorical.logits.shape[-1])
        super().__init__(
            batch_shape=categorical.batch_shape,
            event_shape=th.Size([self.residual_dim + n_experts]),
            validate_args=False,
        )

    def log_prob(self, value: th.Tensor) -> th.Tensor:
        return _joint_log_prob(self.gaussian, self.categorical, self.gating, self.per_expert, value)

    def entropy(self) -> th.Tensor:
        """Unweighted entropy of the action (hard: Gaussian + choice; soft: Gaussian, the gate being deterministic)."""
        entropy = _residual_entropy(self.gaussian, self.categorical, self.per_expert)
        if self.gating == "hard":
            entropy = entropy + self.categorical.entropy()
        return entropy


def _chosen(gaussian: Normal, index: th.Tensor) -> Normal:
    """The chosen expert's residual Gaussian of a per-expert batch ``(n, K, d)``, batch shape ``(n, d)``."""
    rows = th.arange(len(index), device=index.device)
    return Normal(gaussian.loc[rows, index], gaussian.scale[rows, index], validate_args=False)


def _joint_log_prob(gaussian: Normal, categorical: Categorical, gating: Gating, per_expert: bool,
                    value: th.Tensor) -> th.Tensor:  # fmt: skip
    """``log π`` of flat actions ``[residual | expert part]`` (see the module docstring)."""
    d = int(gaussian.mean.shape[-1])
    residual = value[..., :d]
    if gating == "soft":
        return gaussian.log_prob(residual).sum(dim=-1)
    index = value[..., d:].argmax(dim=-1)
    residual_part = _chosen(gaussian, index) if per_expert else gaussian
    return residual_part.log_prob(residual).sum(dim=-1) + categorical.log_prob(index)


def _residual_entropy(gaussian: Normal, categorical: Categorical, per_expert: bool) -> th.Tensor:
    """Entropy of the residual given the choice, ``Σ_k p_k H(N_k)`` for a residual per expert, shape ``(n,)``."""
    entropy = gaussian.entropy().sum(dim=-1)
    return (categorical.probs * entropy).sum(dim=-1) if per_expert else entropy


@register_kl(MRMELTorchDistribution, MRMELTorchDistribution)
def _kl_mrmel(p: MRMELTorchDistribution, q: MRMELTorchDistribution) -> th.Tensor:
    """``KL(p ‖ q)`` per row, shape ``(n,)``: closed-form Gaussian KL plus the choice's KL (hard gating)."""
    if p.gating != q.gating or p.residual_dim != q.residual_dim:
        raise ValueError(
            f"MRMEL KL: distributions of gating {p.gating!r}/{q.gating!r} and residual_dim "
            f"{p.residual_dim}/{q.residual_dim} differ; both must come from the same policy"
        )
    if p.per_expert != q.per_expert:
        raise ValueError("MRMEL KL: a shared and a per-expert residual differ; both must come from the same policy")
    kl = torch_kl_divergence(p.gaussian, q.gaussian).sum(dim=-1)
    if p.per_expert:  # joint over (expert, residual): the residual KL weighted by p's choice
        kl = (p.categorical.probs * kl).sum(dim=-1)
    if p.gating == "hard":
        kl = kl + torch_kl_divergence(p.categorical, q.categorical)
    return kl


class MRMELDistribution(Distribution):
    """Distribution over flat MRMEL actions.

    :param residual_dim: dimension d of the residual (or final action, soft gating)
    :param n_experts: number of experts K
    :param gating: ``"hard"`` or ``"soft"``
    :param residual_entropy_weight: weight of the Gaussian entropy in :meth:`entropy`
    :param expert_entropy_weight: weight of the expert-choice (or gate) entropy in :meth:`entropy`
    :param residual_per_expert: one residual mean per expert (the head emits ``K·d + K`` values); the
        residual then depends on the chosen expert
    :param gate_temperature: the expert logits are the head's outputs divided by it; below 1 the same
        parameter step moves the gate further (a sharper, faster-learning gate), above 1 less far
    """

    #: both parts as one torch distribution, set by :meth:`proba_distribution`; SB3's ``kl_divergence``
    #: (TRPO's trust region) reads it
    distribution: MRMELTorchDistribution

    def __init__(
        self,
        residual_dim: int,
        n_experts: int,
        gating: Gating = "hard",
        residual_entropy_weight: float = 1.0,
        expert_entropy_weight: float = 1.0,
        residual_per_expert: bool = False,
        gate_temperature: float = 1.0,
    ) -> None:
        super().__init__()
        if gating not in GATINGS:
            raise ValueError(f"MRMELDistribution: gating={gating!r} is invalid; allowed: {GATINGS}")
        for label, value in (
            ("residual_entropy_weight", residual_entropy_weight),
            ("expert_entropy_weight", expert_entropy_weight),
        ):
            if not value >= 0:
                raise ValueError(f"MRMELDistribution: {label}={value} is invalid; must be >= 0")
        if not (math.isfinite(gate_temperature) and gate_temperature > 0):
            raise ValueError(
                f"MRMELDistribution: gate_temperature={gate_temperature} is invalid; must be finite and > 0"
            )
        self.gate_temperature = float(gate_temperature)
        self.residual_dim = residual_dim
        self.n_experts = n_experts
        self.gating = gating
        self.residual_entropy_weight = residual_entropy_weight
        self.expert_entropy_weight = expert_entropy_weight
        self.residual_per_expert = bool(residual_per_expert)
        self.gaussian: Normal | None = None
        self.means: th.Tensor | None = None  # (n, K, d) per-expert residual means (hard gating)
        self.categorical: Categorical | None = None
        self.mean: th.Tensor | None = None

    @staticmethod
    def head_width(residual_dim: int, n_experts: int, residual_per_expert: bool) -> int:
        """Width of the policy head: ``d + K``, or ``K·d + K`` with a residual per expert.

        :param residual_dim: d
        :param n_experts: K
        :param residual_per_expert: one residual mean per expert
        """
        return residual_dim * (n_experts if residual_per_expert else 1) + n_experts

    @property
    def head_dim(self) -> int:
        """Width of this distribution's policy head (:meth:`head_width`)."""
        return self.head_width(self.residual_dim, self.n_experts, self.residual_per_expert)

    def proba_distribution_net(self, latent_dim: int, log_std_init: float = 0.0) -> tuple[nn.Module, nn.Parameter]:
        """Head producing ``[residual mean(s) | expert logits (K)]`` and the state-independent log-std.

        :param latent_dim: size of the actor's last latent layer
        :param log_std_init: initial log-std of the residual
        """
        action_net = nn.Linear(latent_dim, self.head_dim)
        log_std = nn.Parameter(th.ones(self.residual_dim) * log_std_init, requires_grad=True)
        return action_net, log_std

    def proba_distribution(
        self,
        head_output: th.Tensor,
        log_std: th.Tensor,
        nominal_actions: th.Tensor | None = None,
        expert_mask: th.Tensor | None = None,
    ) -> Self:
        """Set the parameters from the policy head.

        :param head_output: ``[residual mean(s) | expert logits]``, shape ``(n, head_dim)``
        :param log_std: residual log-std, shape ``(d,)``
        :param nominal_actions: the experts' nominal actions, shape ``(n, K, d)``; needed for soft gating
        :param expert_mask: availability per expert, shape ``(n, K)``, or ``None``
        """
        split = self.head_dim - self.n_experts
        mean = head_output[..., :split]
        raw = head_output[..., split:]
        logits = masked_logits(raw if self.gate_temperature == 1.0 else raw / self.gate_temperature, expert_mask)
        # The head's outputs are valid by construction: skip torch's per-call argument validation (hot path).
        self.categorical = Categorical(logits=logits, validate_args=False)
        per_expert = self.residual_per_expert
        if per_expert:
            mean = mean.reshape(-1, self.n_experts, self.residual_dim)
        if self.gating == "soft":
            if nominal_actions is None:
                raise ValueError("MRMELDistribution: soft gating needs nominal_actions of shape (n, K, d); got None")
            # Centre the Gaussian on the gated mixture of nominals (and of the experts' residuals): the
            # gradient reaches the gate here.
            probs = self.categorical.probs
            if per_expert:
                mean = th.einsum("nk,nkd->nd", probs, nominal_actions + mean)
            else:
                mean = mean + th.einsum("nk,nkd->nd", probs, nominal_actions)
            per_expert = False  # one Gaussian over the final action
        self.means = mean if per_expert else None
        self.mean = mean
        self.gaussian = Normal(mean, th.ones_like(mean) * log_std.exp(), validate_args=False)
        self.distribution = MRMELTorchDistribution(self.gaussian, self.categorical, self.gating, per_expert)
        return self

    def _expert_part(self, index: th.Tensor) -> th.Tensor:
        return nn.functional.one_hot(index, self.n_experts).to(self.mean.dtype)  # type: ignore[union-attr]

    def log_prob(self, actions: th.Tensor) -> th.Tensor:
        assert self.gaussian is not None and self.categorical is not None
        return _joint_log_prob(self.gaussian, self.categorical, self.gating, self.means is not None, actions)

    def residual_entropy(self) -> th.Tensor:
        """Closed-form entropy of the Gaussian part, summed over its dimensions, shape ``(n,)``."""
        assert self.gaussian is not None and self.categorical is not None
        return _residual_entropy(self.gaussian, self.categorical, self.means is not None)

    def expert_entropy(self) -> th.Tensor:
        """Entropy of the expert choice (hard) or of the gate weights (soft), shape ``(n,)``."""
        assert self.categorical is not None
        return self.categorical.entropy()

    def entropy(self) -> th.Tensor:
        return (
            self.residual_entropy_weight * self.residual_entropy() + self.expert_entropy_weight * self.expert_entropy()
        )

    def _index(self, sample: bool) -> th.Tensor:
        assert self.categorical is not None
        return self.categorical.sample() if sample else self.categorical.probs.argmax(dim=-1)

    def sample(self) -> th.Tensor:
        assert self.gaussian is not None and self.categorical is not None
        if self.gating == "soft":
            return th.cat([self.gaussian.rsample(), self.categorical.probs], dim=-1)
        index = self._index(sample=True)
        residual = _chosen(self.gaussian, index) if self.means is not None else self.gaussian
        return th.cat([residual.rsample(), self._expert_part(index)], dim=-1)

    def mode(self) -> th.Tensor:
        assert self.mean is not None and self.categorical is not None
        if self.gating == "soft":
            return th.cat([self.mean, self.categorical.probs], dim=-1)
        index = self._index(sample=False)
        mean = self.mean[th.arange(len(index), device=index.device), index] if self.means is not None else self.mean
        return th.cat([mean, self._expert_part(index)], dim=-1)

    def actions_from_params(
        self,
        head_output: th.Tensor,
        log_std: th.Tensor,
        deterministic: bool = False,
        nominal_actions: th.Tensor | None = None,
        expert_mask: th.Tensor | None = None,
    ) -> th.Tensor:
        self.proba_distribution(head_output, log_std, nominal_actions, expert_mask)
        return self.get_actions(deterministic=deterministic)

    def log_prob_from_params(
        self,
        head_output: th.Tensor,
        log_std: th.Tensor,
        nominal_actions: th.Tensor | None = None,
        expert_mask: th.Tensor | None = None,
    ) -> tuple[th.Tensor, th.Tensor]:
        actions = self.actions_from_params(head_output, log_std, False, nominal_actions, expert_mask)
        return actions, self.log_prob(actions)
