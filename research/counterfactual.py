"""``CounterfactualGatePPO``: PPO whose expert choice is credited against the other experts' actions.

In plain PPO both parts of an MRMEL action share one advantage: the return of the whole step, noise of
the residual and of every later step included. With hard gating the expert choice of one 0.5 s step
changes the applied acceleration by the difference of two nominal actions (0.1 m/s² between the constant
experts), while the residual's exploration noise is larger (std 0.37 m/s² in the eco-driving recipe), so
the choice's credit is mostly noise.

This algorithm splits the PPO surrogate into its two factors, ``π(k | s) · N(r | s)``:

- the **residual** keeps PPO's GAE advantage;
- the **expert choice** is credited against ``b(s, r) = Σ_j π(j | s) Q(s, a_j)``, with
  ``a_j = nominal_j(s) + r`` the action that expert j would have applied with the same residual r. ``Q``
  is an action-value head of the policy (:class:`GateCriticPolicy`, an :class:`~mrmel_sb3.MRMELPolicy`),
  regressed on the rollout's λ-returns of the applied action. Two credits (``credit``):

  - ``"counterfactual"``: ``A_k = Q(s, a_k) − b(s, r)``, as COMA credits one agent's action (Foerster et
    al., 2018). Low variance, but biased wherever ``Q`` is wrong, and ``Q`` is least accurate for the
    experts the gate rarely takes;
  - ``"baseline"``: ``A_k = G_λ − b(s, r)``, the λ-return of the step against the counterfactual
    baseline. ``b`` does not depend on k, and r is drawn independently of k, so the gate's expected
    gradient is unbiased whatever ``Q`` is (an action-dependent baseline of a factorised policy, Wu et al.,
    2018); ``Q`` only removes the residual's share of the return's noise.

  Either is scaled by the GAE advantages' standard deviation, so that both parts' credits stay in the
  same units (a flat, untrained ``Q`` then moves the gate little in ``counterfactual`` mode).

Each part has its own clipped ratio. The rest is SB3's PPO (value loss, entropy, KL early stop, logging);
``train/gate_advantage_std`` and ``train/action_value_loss`` are logged as well.

Needs the nominal actions in the observation (``MRMELVecEnv(..., append_nominal_actions=True)``) and a
rollout buffer with indexed minibatches (:class:`~mrmel_sb3.ActiveAgentRolloutBuffer`; the default here,
with every sample active unless ``rollout_buffer_kwargs`` names the active flag).
"""

from __future__ import annotations

from collections.abc import Sequence
from functools import partial
from typing import Any, NamedTuple

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3 import PPO
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule
from stable_baselines3.common.utils import explained_variance
from torch import nn
from torch.nn import functional as F

from mrmel_sb3.buffers import ActiveAgentRolloutBuffer
from mrmel_sb3.policies import MRMELPolicy

#: the expert choice's advantage (see the module docstring)
CREDITS = ("counterfactual", "baseline")


class GateCreditEvaluation(NamedTuple):
    """One minibatch as :meth:`GateCriticPolicy.evaluate_gate_credit` evaluates it (rows = samples)."""

    values: th.Tensor  #: V(s), shape (n, 1)
    gate_log_prob: th.Tensor  #: log π(k | s) of the chosen expert, (n,)
    residual_log_prob: th.Tensor  #: log N(residual | s), (n,)
    entropy: th.Tensor  #: weighted entropy of both parts, (n,)
    expert: th.Tensor  #: chosen expert index, (n,)
    probs: th.Tensor  #: gate probabilities, (n, K)
    action_values: th.Tensor  #: Q(s, nominal_j + residual) for every expert j, (n, K)


class GateCriticPolicy(MRMELPolicy):
    """:class:`~mrmel_sb3.MRMELPolicy` with an action-value head ``Q(s, a)`` over the critic's features and
    the applied action, for :class:`CounterfactualGatePPO`'s credit of the expert choice (hard gating; needs
    the nominal actions in the observation: ``MRMELVecEnv(..., append_nominal_actions=True)``). Rollouts
    and predictions do not use the head.

    :param args: :class:`~mrmel_sb3.MRMELPolicy`'s arguments
    :param gate_critic_arch: hidden layers of the action-value head
    :param kwargs: :class:`~mrmel_sb3.MRMELPolicy`'s keyword arguments
    """

    def __init__(self, *args: Any, gate_critic_arch: Sequence[int] = (256, 256), **kwargs: Any) -> None:
        self.gate_critic_arch = [int(n) for n in gate_critic_arch]
        super().__init__(*args, **kwargs)

    def _build(self, lr_schedule: Schedule) -> None:
        super()._build(lr_schedule)
        who = type(self).__name__
        if self.gating != "hard":
            raise ValueError(f"{who}: the action-value head needs hard gating; got gating={self.gating!r}")
        if not self.gate_critic_arch or min(self.gate_critic_arch) < 1:
            raise ValueError(
                f"{who}: gate_critic_arch={self.gate_critic_arch!r} is invalid; need positive layer widths"
            )
        space = self.observation_space
        if not isinstance(space, spaces.Dict) or self.nominal_key not in space.spaces:
            raise ValueError(
                f"{who}: the action-value head needs the nominal actions in observation[{self.nominal_key!r}]; "
                "use MRMELVecEnv(..., append_nominal_actions=True)"
            )
        layers: list[nn.Module] = []
        width = self.features_dim + self.residual_dim
        for hidden in self.gate_critic_arch:
            layers += [nn.Linear(width, hidden), self.activation_fn()]
            width = hidden
        layers.append(nn.Linear(width, 1))
        self.action_value_net = nn.Sequential(*layers)
        if self.ortho_init:
            for module, gain in zip(layers[::2], [np.sqrt(2)] * len(self.gate_critic_arch) + [1.0], strict=True):
                module.apply(partial(self.init_weights, gain=gain))
        self.optimizer = self.optimizer_class(self.parameters(), lr=lr_schedule(1), **self.optimizer_kwargs)  # type: ignore[call-arg]

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(gate_critic_arch=self.gate_critic_arch)
        return data

    def _features_and_latents(self, obs: PyTorchObs) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
        """The critic's features (the action-value head reads them) and both latents."""
        features = self.extract_features(obs)
        if self.share_features_extractor:
            latent_pi, latent_vf = self.mlp_extractor(features)
            return features, latent_pi, latent_vf  # type: ignore[return-value]
        pi_features, vf_features = features
        return (
            vf_features,
            self.mlp_extractor.forward_actor(pi_features),
            self.mlp_extractor.forward_critic(vf_features),
        )

    def evaluate_gate_credit(self, obs: PyTorchObs, actions: th.Tensor) -> GateCreditEvaluation:
        """Everything :class:`CounterfactualGatePPO` needs of a minibatch, in one forward pass.

        :param obs: observation batch (a Dict with the nominal actions)
        :param actions: flat actions ``(n, d + K)`` as stored in the rollout
        :return: values, both parts' log-probabilities, the weighted entropy, the chosen experts, the gate's
            probabilities and ``Q(s, nominal_j + residual)`` of every expert j, shape ``(n, K)``
        """
        vf_features, latent_pi, latent_vf = self._features_and_latents(obs)
        dist = self._get_mrmel_distribution(latent_pi, obs)
        self._record_entropies(dist)
        assert dist.gaussian is not None and dist.categorical is not None
        d, k = self.residual_dim, self.n_experts
        residual = actions[:, :d]
        expert = actions[:, d:].argmax(dim=-1)
        # the residual the env applies (clipped to its bounds), on top of each expert's nominal action
        space: Any = self.action_space
        low = th.as_tensor(space.low[:d], dtype=residual.dtype)
        high = th.as_tensor(space.high[:d], dtype=residual.dtype)
        nominal = obs[self.nominal_key].float().reshape(-1, k, d)  # type: ignore[index]
        applied = nominal + th.clamp(residual, low, high).unsqueeze(1)
        q_input = th.cat([vf_features.unsqueeze(1).expand(-1, k, -1), applied], dim=-1)
        return GateCreditEvaluation(
            values=self.value_net(latent_vf),
            gate_log_prob=dist.categorical.log_prob(expert),
            residual_log_prob=dist.gaussian.log_prob(residual).sum(dim=-1),
            entropy=dist.entropy(),
            expert=expert,
            probs=dist.categorical.probs,
            action_values=self.action_value_net(q_input).squeeze(-1),
        )


class CounterfactualGatePPO(PPO):
    """PPO with a counterfactual advantage for MRMEL's expert choice (see the module docstring).

    Takes every argument of :class:`stable_baselines3.PPO`. The policy must be an
    :class:`~mrmel_sb3.MRMELPolicy` (or its name ``"MRMELPolicy"``); it is trained as a
    :class:`GateCriticPolicy` (the same policy with an action-value head).

    :param policy: ``MRMELPolicy`` (class or registered name) or :class:`GateCriticPolicy`
    :param env: an :class:`~mrmel_sb3.MRMELVecEnv` with hard gating and ``append_nominal_actions=True``
    :param args: the rest of PPO's arguments
    :param credit: the expert choice's advantage: ``"counterfactual"`` (``Q(s, a_k) − b(s, r)``) or
        ``"baseline"`` (``G_λ − b(s, r)``, unbiased)
    :param kwargs: the rest of PPO's keyword arguments
    """

    policy: GateCriticPolicy

    def __init__(
        self, policy: type[MRMELPolicy] | str, env: Any, *args: Any, credit: str = "counterfactual", **kwargs: Any
    ) -> None:
        if credit not in CREDITS:
            raise ValueError(f"CounterfactualGatePPO: credit={credit!r} is invalid; allowed: {list(CREDITS)}")
        self.credit = credit
        if policy not in (MRMELPolicy, "MRMELPolicy", GateCriticPolicy):
            raise ValueError(
                f"CounterfactualGatePPO: policy={policy!r} is not supported; use MRMELPolicy "
                "(the counterfactual credit needs its action-value head)"
            )
        if kwargs.get("rollout_buffer_class") is None:
            kwargs["rollout_buffer_class"] = ActiveAgentRolloutBuffer
            kwargs["rollout_buffer_kwargs"] = {"active_index": None, **(kwargs.get("rollout_buffer_kwargs") or {})}
        super().__init__(GateCriticPolicy, env, *args, **kwargs)

    def _setup_model(self) -> None:
        super()._setup_model()
        if not hasattr(self.rollout_buffer, "get_indexed"):
            raise ValueError(
                f"CounterfactualGatePPO: rollout_buffer_class={type(self.rollout_buffer).__name__} has no "
                "get_indexed(); use mrmel_sb3.ActiveAgentRolloutBuffer (active_index=None: every sample active)"
            )

    def _old_gate_log_probs(self) -> th.Tensor | None:
        """``log π_old(k | s)`` of every sample, from the policy that collected the rollout (not yet updated).

        :return: the log-probabilities by flat sample index, or ``None`` when the rollout has no active sample
        """
        buffer: Any = self.rollout_buffer
        old = th.zeros(buffer.buffer_size * buffer.n_envs)
        d = self.policy.residual_dim
        with th.no_grad():  # the actor alone: no critic, no action-value head
            for indices, data in buffer.get_indexed(self.batch_size):
                gate = self.policy.get_distribution(data.observations).categorical
                assert gate is not None
                old[th.as_tensor(indices)] = gate.log_prob(data.actions[:, d:].argmax(dim=-1))
        # the buffer's stand-in sample of an empty rollout is neutral for PPO's loss, not for the gate's
        return None if buffer.active_fraction == 0 else old

    def gate_advantages(self, evaluation: GateCreditEvaluation, returns: th.Tensor) -> th.Tensor:
        """The expert choice's advantages (unscaled, no gradient): the chosen expert's action value
        (``counterfactual``) or the step's λ-return (``baseline``), minus ``Σ_j π(j|s) Q(s, a_j)``.

        :param evaluation: the minibatch as :meth:`GateCriticPolicy.evaluate_gate_credit` evaluated it
        :param returns: the λ-returns of the minibatch, shape ``(n,)``
        """
        with th.no_grad():
            q = evaluation.action_values.detach()
            rows = th.arange(len(evaluation.expert))
            chosen = q[rows, evaluation.expert] if self.credit == "counterfactual" else returns
            return chosen - (evaluation.probs.detach() * q).sum(dim=-1)

    def train(self) -> None:
        """Update the policy on the rollout: each part of the action with its own advantage and ratio."""
        self.policy.set_training_mode(True)
        self._update_learning_rate(self.policy.optimizer)
        clip_range = self.clip_range(self._current_progress_remaining)  # type: ignore[operator]
        clip_range_vf = None
        if self.clip_range_vf is not None:
            clip_range_vf = self.clip_range_vf(self._current_progress_remaining)  # type: ignore[operator]
        old_gate = self._old_gate_log_probs()
        if old_gate is None:
            return  # no agent acted: nothing to learn from (the buffer has warned)
        buffer: Any = self.rollout_buffer

        entropy_losses: list[float] = []
        pg_losses: list[float] = []
        value_losses: list[float] = []
        q_losses: list[float] = []
        clip_fractions: list[float] = []
        gate_stds: list[float] = []
        approx_kl_divs: list[np.ndarray] = []
        q_pred: list[th.Tensor] = []
        q_target: list[th.Tensor] = []
        loss = th.zeros(())
        continue_training = True
        for epoch in range(self.n_epochs):
            approx_kl_divs.clear()
            for indices, data in buffer.get_indexed(self.batch_size):
                ev = self.policy.evaluate_gate_credit(data.observations, data.actions)
                values = ev.values.flatten()
                advantages = data.advantages
                scale = advantages.std() + 1e-8 if len(advantages) > 1 else th.ones(())
                if self.normalize_advantage and len(advantages) > 1:
                    advantages = (advantages - advantages.mean()) / scale
                rows = th.arange(len(ev.expert))
                q_taken = ev.action_values[rows, ev.expert]
                gate_adv = self.gate_advantages(ev, data.returns)
                if self.normalize_advantage:
                    gate_adv = gate_adv / scale
                old_g = old_gate[th.as_tensor(indices)]
                ratio_g = th.exp(ev.gate_log_prob - old_g)
                ratio_r = th.exp(ev.residual_log_prob - (data.old_log_prob - old_g))
                residual_loss = -th.min(
                    advantages * ratio_r, advantages * th.clamp(ratio_r, 1 - clip_range, 1 + clip_range)
                ).mean()
                gate_loss = -th.min(
                    gate_adv * ratio_g, gate_adv * th.clamp(ratio_g, 1 - clip_range, 1 + clip_range)
                ).mean()
                policy_loss = residual_loss + gate_loss
                pg_losses.append(policy_loss.item())
                gate_stds.append(float(gate_adv.std()) if len(gate_adv) > 1 else 0.0)
                clipped = (th.abs(ratio_g - 1) > clip_range).float().mean() + (
                    th.abs(ratio_r - 1) > clip_range
                ).float().mean()
                clip_fractions.append(0.5 * clipped.item())
                values_pred = values
                if clip_range_vf is not None:
                    values_pred = data.old_values + th.clamp(values - data.old_values, -clip_range_vf, clip_range_vf)
                value_loss = F.mse_loss(data.returns, values_pred)
                q_loss = F.mse_loss(data.returns, q_taken)
                value_losses.append(value_loss.item())
                q_losses.append(q_loss.item())
                if epoch == self.n_epochs - 1:
                    q_pred.append(q_taken.detach())
                    q_target.append(data.returns)
                entropy_loss = -th.mean(ev.entropy)
                entropy_losses.append(entropy_loss.item())
                loss = policy_loss + self.ent_coef * entropy_loss + self.vf_coef * (value_loss + q_loss)

                with th.no_grad():
                    log_ratio = ev.gate_log_prob + ev.residual_log_prob - data.old_log_prob
                    approx_kl_div = th.mean((th.exp(log_ratio) - 1) - log_ratio).cpu().numpy()
                    approx_kl_divs.append(approx_kl_div)
                if self.target_kl is not None and approx_kl_div > 1.5 * self.target_kl:
                    continue_training = False
                    if self.verbose >= 1:
                        print(f"Early stopping at step {epoch} due to reaching max kl: {approx_kl_div:.2f}")
                    break

                self.policy.optimizer.zero_grad()
                loss.backward()
                th.nn.utils.clip_grad_norm_(self.policy.parameters(), self.max_grad_norm)
                self.policy.optimizer.step()
            self._n_updates += 1
            if not continue_training:
                break

        explained_var = explained_variance(buffer.values.flatten(), buffer.returns.flatten())
        self.logger.record("train/entropy_loss", np.mean(entropy_losses))
        self.logger.record("train/policy_gradient_loss", np.mean(pg_losses))
        self.logger.record("train/value_loss", np.mean(value_losses))
        self.logger.record("train/action_value_loss", np.mean(q_losses))
        self.logger.record("train/gate_advantage_std", np.mean(gate_stds))
        self.logger.record("train/approx_kl", np.mean(approx_kl_divs))
        self.logger.record("train/clip_fraction", np.mean(clip_fractions))
        self.logger.record("train/loss", loss.item())
        self.logger.record("train/explained_variance", explained_var)
        if q_pred:
            self.logger.record(
                "train/action_value_explained_variance",
                explained_variance(th.cat(q_pred).numpy(), th.cat(q_target).numpy()),
            )
        self.logger.record("train/std", th.exp(self.policy.log_std).mean().item())
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        self.logger.record("train/clip_range", clip_range)
        if clip_range_vf is not None:
            self.logger.record("train/clip_range_vf", clip_range_vf)
