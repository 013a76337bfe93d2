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

KL divergence (for TRPO)
    ``MRMELDistribution.distribution`` is a :class:`MRMELTorchDistribution`, a torch distribution with a
    KL registered through ``torch.distributions.kl.register_kl``, so SB3's ``kl_divergence(p, q)`` (which
    sb3-contrib's TRPO calls) works unchanged. Hard gating: residual and choice are independent, so
    ``KL = Σ_d KL(N_p ‖ N_q) + KL(Cat_p ‖ Cat_q)``. Soft gating: the action is the Gaussian head alone
    (the weights are a function of the state), so ``KL = Σ_d KL(N_p ‖ N_q)`` with the gated means.
"""

from __future__ import annotations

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
    """

    arg_constraints: dict = {}  # parameters are validated by the two parts

    def __init__(self, gaussian: Normal, categorical: Categorical, gating: Gating) -> None:
        self.gaussian = gaussian
        self.categorical = categorical
        self.gating = gating
        self.residual_dim = int(gaussian.mean.shape[-1])
        n_experts = int(categorical.logits.shape[-1])
        super().__init__(
            batch_shape=categorical.batch_shape,
            event_shape=th.Size([self.residual_dim + n_experts]),
            validate_args=False,
        )

    def log_prob(self, value: th.Tensor) -> th.Tensor:
        log_prob = self.gaussian.log_prob(value[..., : self.residual_dim]).sum(dim=-1)
        if self.gating == "hard":
            log_prob = log_prob + self.categorical.log_prob(value[..., self.residual_dim :].argmax(dim=-1))
        return log_prob

    def entropy(self) -> th.Tensor:
        """Unweighted entropy of the action (hard: Gaussian + choice; soft: Gaussian, the gate being deterministic)."""
        entropy = self.gaussian.entropy().sum(dim=-1)
        if self.gating == "hard":
            entropy = entropy + self.categorical.entropy()
        return entropy


@register_kl(MRMELTorchDistribution, MRMELTorchDistribution)
def _kl_mrmel(p: MRMELTorchDistribution, q: MRMELTorchDistribution) -> th.Tensor:
    """``KL(p ‖ q)`` per row, shape ``(n,)``: closed-form Gaussian KL plus the choice's KL (hard gating)."""
    if p.gating != q.gating or p.residual_dim != q.residual_dim:
        raise ValueError(
            f"MRMEL KL: distributions of gating {p.gating!r}/{q.gating!r} and residual_dim "
            f"{p.residual_dim}/{q.residual_dim} differ; both must come from the same policy"
        )
    kl = torch_kl_divergence(p.gaussian, q.gaussian).sum(dim=-1)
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
        self.residual_dim = residual_dim
        self.n_experts = n_experts
        self.gating = gating
        self.residual_entropy_weight = residual_entropy_weight
        self.expert_entropy_weight = expert_entropy_weight
        self.gaussian: Normal | None = None
        self.categorical: Categorical | None = None
        self.mean: th.Tensor | None = None

    def proba_distribution_net(self, latent_dim: int, log_std_init: float = 0.0) -> tuple[nn.Module, nn.Parameter]:
        """Head producing ``[residual mean (d) | expert logits (K)]`` and the state-independent log-std.

        :param latent_dim: size of the actor's last latent layer
        :param log_std_init: initial log-std of the residual
        """
        action_net = nn.Linear(latent_dim, self.residual_dim + self.n_experts)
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

        :param head_output: ``[residual mean | expert logits]``, shape ``(n, d + K)``
        :param log_std: residual log-std, shape ``(d,)``
        :param nominal_actions: the experts' nominal actions, shape ``(n, K, d)``; needed for soft gating
        :param expert_mask: availability per expert, shape ``(n, K)``, or ``None``
        """
        mean = head_output[..., : self.residual_dim]
        logits = masked_logits(head_output[..., self.residual_dim :], expert_mask)
        # The head's outputs are valid by construction: skip torch's per-call argument validation (hot path).
        self.categorical = Categorical(logits=logits, validate_args=False)
        if self.gating == "soft":
            if nominal_actions is None:
                raise ValueError("MRMELDistribution: soft gating needs nominal_actions of shape (n, K, d); got None")
            # Centre the Gaussian on the gated mixture of nominals: the gradient reaches the gate here.
            mean = mean + th.einsum("nk,nkd->nd", self.categorical.probs, nominal_actions)
        self.mean = mean
        self.gaussian = Normal(mean, th.ones_like(mean) * log_std.exp(), validate_args=False)
        self.distribution = MRMELTorchDistribution(self.gaussian, self.categorical, self.gating)
        return self

    def _expert_part(self, index: th.Tensor) -> th.Tensor:
        return nn.functional.one_hot(index, self.n_experts).to(self.mean.dtype)  # type: ignore[union-attr]

    def log_prob(self, actions: th.Tensor) -> th.Tensor:
        assert self.gaussian is not None and self.categorical is not None
        log_prob = self.gaussian.log_prob(actions[..., : self.residual_dim]).sum(dim=-1)
        if self.gating == "hard":
            log_prob = log_prob + self.categorical.log_prob(actions[..., self.residual_dim :].argmax(dim=-1))
        return log_prob

    def residual_entropy(self) -> th.Tensor:
        """Closed-form entropy of the Gaussian part, summed over its dimensions, shape ``(n,)``."""
        assert self.gaussian is not None
        return self.gaussian.entropy().sum(dim=-1)

    def expert_entropy(self) -> th.Tensor:
        """Entropy of the expert choice (hard) or of the gate weights (soft), shape ``(n,)``."""
        assert self.categorical is not None
        return self.categorical.entropy()

    def entropy(self) -> th.Tensor:
        return (
            self.residual_entropy_weight * self.residual_entropy() + self.expert_entropy_weight * self.expert_entropy()
        )

    def _tail(self, sample: bool) -> th.Tensor:
        assert self.categorical is not None
        if self.gating == "soft":
            return self.categorical.probs
        index = self.categorical.sample() if sample else self.categorical.probs.argmax(dim=-1)
        return self._expert_part(index)

    def sample(self) -> th.Tensor:
        assert self.gaussian is not None
        return th.cat([self.gaussian.rsample(), self._tail(sample=True)], dim=-1)

    def mode(self) -> th.Tensor:
        assert self.mean is not None
        return th.cat([self.mean, self._tail(sample=False)], dim=-1)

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
