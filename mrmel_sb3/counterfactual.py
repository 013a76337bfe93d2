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
  is an action-value head of the policy (:class:`~mrmel_sb3.MRMELPolicy` with ``gate_critic=True``),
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

from typing import Any

import numpy as np
import torch as th
from stable_baselines3 import PPO
from stable_baselines3.common.utils import explained_variance
from torch.nn import functional as F

from mrmel_sb3.buffers import ActiveAgentRolloutBuffer
from mrmel_sb3.policies import GateCreditEvaluation, MRMELPolicy

#: the expert choice's advantage (see the module docstring)
CREDITS = ("counterfactual", "baseline")


class CounterfactualGatePPO(PPO):
    """PPO with a counterfactual advantage for MRMEL's expert choice (see the module docstring).

    Takes every argument of :class:`stable_baselines3.PPO`. The policy must be an
    :class:`~mrmel_sb3.MRMELPolicy` (or its name ``"MRMELPolicy"``); ``gate_critic=True`` is added to its
    ``policy_kwargs``.

    :param policy: ``MRMELPolicy`` (class or registered name)
    :param env: an :class:`~mrmel_sb3.MRMELVecEnv` with hard gating and ``append_nominal_actions=True``
    :param args: the rest of PPO's arguments
    :param credit: the expert choice's advantage: ``"counterfactual"`` (``Q(s, a_k) − b(s, r)``) or
        ``"baseline"`` (``G_λ − b(s, r)``, unbiased)
    :param kwargs: the rest of PPO's keyword arguments
    """

    policy: MRMELPolicy

    def __init__(
        self, policy: type[MRMELPolicy] | str, env: Any, *args: Any, credit: str = "counterfactual", **kwargs: Any
    ) -> None:
        if credit not in CREDITS:
            raise ValueError(f"CounterfactualGatePPO: credit={credit!r} is invalid; allowed: {list(CREDITS)}")
        self.credit = credit
        if policy not in (MRMELPolicy, "MRMELPolicy"):
            raise ValueError(
                f"CounterfactualGatePPO: policy={policy!r} is not supported; use MRMELPolicy "
                "(the counterfactual credit needs its action-value head)"
            )
        kwargs["policy_kwargs"] = {**(kwargs.get("policy_kwargs") or {}), "gate_critic": True}
        if kwargs.get("rollout_buffer_class") is None:
            kwargs["rollout_buffer_class"] = ActiveAgentRolloutBuffer
            kwargs["rollout_buffer_kwargs"] = {"active_index": None, **(kwargs.get("rollout_buffer_kwargs") or {})}
        super().__init__(MRMELPolicy, env, *args, **kwargs)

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

        :param evaluation: the minibatch as :meth:`MRMELPolicy.evaluate_gate_credit` evaluated it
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
                residual_loss = -th.min(advantages * ratio_r, advantages * th.clamp(ratio_r, 1 - clip_range, 1 + clip_range)).mean()  # fmt: skip
                gate_loss = -th.min(gate_adv * ratio_g, gate_adv * th.clamp(ratio_g, 1 - clip_range, 1 + clip_range)).mean()  # fmt: skip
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
