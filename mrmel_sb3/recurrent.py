"""``MRMELLstmPolicy``: the MRMEL actor-critic with sb3-contrib's LSTM, for ``RecurrentPPO``.

Needs sb3-contrib (``pip install sb3-contrib``), which the core plugin does not: import this module (or
``mrmel_sb3.MRMELLstmPolicy``) only when you use it::

    from sb3_contrib import RecurrentPPO
    from mrmel_sb3.recurrent import MRMELLstmPolicy

    model = RecurrentPPO(MRMELLstmPolicy, MRMELVecEnv(venv, experts))

The head, masks, soft gating and entropy weights are those of :class:`~mrmel_sb3.MRMELPolicy`; the LSTM
options (``lstm_hidden_size``, ``n_lstm_layers``, ``shared_lstm``, ``enable_critic_lstm``,
``lstm_kwargs``) are sb3-contrib's.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, cast

import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import ActorCriticPolicy
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule
from torch import nn

try:
    from sb3_contrib.common.recurrent.policies import RecurrentActorCriticPolicy
    from sb3_contrib.common.recurrent.type_aliases import RNNStates
except ImportError as err:  # pragma: no cover - exercised without sb3-contrib only
    raise ImportError(
        f"mrmel_sb3.recurrent needs sb3-contrib ({err}); install it with `pip install sb3-contrib`"
    ) from err

from mrmel_sb3.distributions import MRMELDistribution
from mrmel_sb3.policies import NOMINAL_KEY, MRMELActorCriticBase

__all__ = ["MRMELLstmPolicy"]


class MRMELLstmPolicy(MRMELActorCriticBase, RecurrentActorCriticPolicy):
    """Recurrent MRMEL policy (LSTM before the actor and critic MLPs) for sb3-contrib's ``RecurrentPPO``.

    Arguments are those of :class:`sb3_contrib.common.recurrent.policies.RecurrentActorCriticPolicy`
    plus the MRMEL ones of :class:`~mrmel_sb3.MRMELPolicy`; ``use_sde=True`` and ``squash_output=True``
    are refused.

    :param observation_space: observation space (Box, or Dict when the wrapper appends information)
    :param action_space: an :class:`~mrmel_sb3.spaces.MRMELActionSpace`
    :param lr_schedule: learning-rate schedule
    :param features_extractor_class: default ``FlattenExtractor`` (Box) or ``CombinedExtractor`` (Dict)
    :param lstm_hidden_size: hidden units of each LSTM layer
    :param n_lstm_layers: number of LSTM layers
    :param shared_lstm: one LSTM for actor and critic (only the actor's gradient trains it)
    :param enable_critic_lstm: a separate LSTM for the critic
    :param lstm_kwargs: extra arguments of ``nn.LSTM``
    :param residual_entropy_weight: weight of the residual (Gaussian) entropy
    :param expert_entropy_weight: weight of the expert-choice entropy
    :param expert_mask_key: Dict-observation key with K availability bits; ``"auto"`` / ``None`` as in MRMELPolicy
    :param nominal_key: Dict-observation key with the K×d nominal actions (soft gating)
    :param expert_prior: initial expert-choice probabilities, as in MRMELPolicy
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        lr_schedule: Schedule,
        net_arch: list[int] | dict[str, list[int]] | None = None,
        activation_fn: type[nn.Module] = nn.Tanh,
        ortho_init: bool = True,
        use_sde: bool = False,
        log_std_init: float = 0.0,
        full_std: bool = True,
        use_expln: bool = False,
        squash_output: bool = False,
        features_extractor_class: type[BaseFeaturesExtractor] | None = None,
        features_extractor_kwargs: dict[str, Any] | None = None,
        share_features_extractor: bool = True,
        normalize_images: bool = True,
        optimizer_class: type[th.optim.Optimizer] = th.optim.Adam,
        optimizer_kwargs: dict[str, Any] | None = None,
        lstm_hidden_size: int = 256,
        n_lstm_layers: int = 1,
        shared_lstm: bool = False,
        enable_critic_lstm: bool = True,
        lstm_kwargs: dict[str, Any] | None = None,
        residual_entropy_weight: float = 1.0,
        expert_entropy_weight: float = 1.0,
        expert_mask_key: str | None = "auto",
        nominal_key: str = NOMINAL_KEY,
        expert_prior: Sequence[float] | None = None,
    ) -> None:
        features_extractor_class, mrmel_dist = self._setup_mrmel(
            observation_space,
            action_space,
            use_sde,
            squash_output,
            features_extractor_class,
            residual_entropy_weight,
            expert_entropy_weight,
            expert_mask_key,
            nominal_key,
            expert_prior,
        )
        super().__init__(
            observation_space,
            action_space,
            lr_schedule,
            net_arch=net_arch,
            activation_fn=activation_fn,
            ortho_init=ortho_init,
            use_sde=False,
            log_std_init=log_std_init,
            full_std=full_std,
            use_expln=use_expln,
            squash_output=False,
            features_extractor_class=features_extractor_class,
            features_extractor_kwargs=features_extractor_kwargs,
            share_features_extractor=share_features_extractor,
            normalize_images=normalize_images,
            optimizer_class=optimizer_class,
            optimizer_kwargs=optimizer_kwargs,
            lstm_hidden_size=lstm_hidden_size,
            n_lstm_layers=n_lstm_layers,
            shared_lstm=shared_lstm,
            enable_critic_lstm=enable_critic_lstm,
            lstm_kwargs=lstm_kwargs,
        )
        self.action_dist = mrmel_dist

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        # RecurrentActorCriticPolicy does not save its LSTM options; rebuild the same network on load.
        data.update(
            lstm_hidden_size=self.lstm_output_dim,
            n_lstm_layers=self.lstm_actor.num_layers,
            shared_lstm=self.shared_lstm,
            enable_critic_lstm=self.enable_critic_lstm,
            lstm_kwargs=self.lstm_kwargs,
        )
        return data

    def _lstm(
        self, features: th.Tensor, states: tuple[th.Tensor, ...], episode_starts: th.Tensor, lstm: nn.LSTM
    ) -> tuple[th.Tensor, tuple[th.Tensor, th.Tensor]]:
        # sb3-contrib annotates the returned states as one tensor; they are the (hidden, cell) pair.
        output, new_states = self._process_sequence(features, (states[0], states[1]), episode_starts, lstm)
        return output, cast(tuple[th.Tensor, th.Tensor], new_states)

    def _recurrent_latents(
        self, obs: PyTorchObs, lstm_states: RNNStates, episode_starts: th.Tensor
    ) -> tuple[th.Tensor, th.Tensor, RNNStates]:
        """Actor and critic latents after the LSTMs and MLPs, and the new LSTM states (sb3-contrib's forward)."""
        features = self.extract_features(obs)
        if isinstance(features, tuple):  # separate actor and critic features extractors
            pi_features, vf_features = features
        else:
            pi_features = vf_features = features
        latent_pi, states_pi = self._lstm(pi_features, lstm_states.pi, episode_starts, self.lstm_actor)
        if self.lstm_critic is not None:
            latent_vf, states_vf = self._lstm(vf_features, lstm_states.vf, episode_starts, self.lstm_critic)
        elif self.shared_lstm:
            # Re-use the actor's LSTM features without backpropagating the critic loss through them.
            latent_vf = latent_pi.detach()
            states_vf = (states_pi[0].detach(), states_pi[1].detach())
        else:
            assert self.critic is not None
            latent_vf = self.critic(vf_features)
            states_vf = states_pi
        latent_pi = self.mlp_extractor.forward_actor(latent_pi)
        latent_vf = self.mlp_extractor.forward_critic(latent_vf)
        return latent_pi, latent_vf, RNNStates(states_pi, states_vf)

    def forward(  # type: ignore[override]
        self,
        obs: PyTorchObs,
        lstm_states: RNNStates,
        episode_starts: th.Tensor,
        deterministic: bool = False,
    ) -> tuple[th.Tensor, th.Tensor, th.Tensor, RNNStates]:
        latent_pi, latent_vf, states = self._recurrent_latents(obs, lstm_states, episode_starts)
        distribution = self._get_mrmel_distribution(latent_pi, obs)
        actions = distribution.get_actions(deterministic=deterministic)
        log_prob = distribution.log_prob(actions)
        return actions.reshape((-1, *self.action_space.shape)), self.value_net(latent_vf), log_prob, states  # type: ignore[misc]

    def evaluate_actions(  # type: ignore[override]
        self, obs: PyTorchObs, actions: th.Tensor, lstm_states: RNNStates, episode_starts: th.Tensor
    ) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
        latent_pi, latent_vf, _ = self._recurrent_latents(obs, lstm_states, episode_starts)
        distribution = self._get_mrmel_distribution(latent_pi, obs)
        self._record_entropies(distribution)
        return self.value_net(latent_vf), distribution.log_prob(actions), distribution.entropy()

    def get_distribution(  # type: ignore[override]
        self,
        obs: PyTorchObs,
        lstm_states: tuple[th.Tensor, th.Tensor],
        episode_starts: th.Tensor,
    ) -> tuple[MRMELDistribution, tuple[th.Tensor, ...]]:
        features = super(ActorCriticPolicy, self).extract_features(obs, self.pi_features_extractor)
        latent_pi, new_states = self._lstm(features, lstm_states, episode_starts, self.lstm_actor)
        latent_pi = self.mlp_extractor.forward_actor(latent_pi)
        return self._get_mrmel_distribution(latent_pi, obs), new_states
