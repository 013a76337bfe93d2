"""``MRMELPolicy``: an SB3 actor-critic whose actor outputs a Gaussian residual and a choice of expert.

Use it with plain ``stable_baselines3.PPO`` or ``A2C`` (or sb3-contrib's ``TRPO``; for ``RecurrentPPO``
see :class:`mrmel_sb3.recurrent.MRMELLstmPolicy`) on an env wrapped by
:class:`~mrmel_sb3.MRMELVecEnv`; the policy reads the residual dimension d, the number of experts K and
the gating mode from the :class:`~mrmel_sb3.spaces.MRMELActionSpace` it is given, so no
``policy_kwargs`` are needed. Feature extractor, ``net_arch``, activation, orthogonal init, optimiser
and save/load are SB3's. MRMEL is on-policy: off-policy algorithms (SAC, TD3, DDPG, DQN) are refused
with a one-line error.

Paper defaults (not SB3's, which this policy keeps unless told): actor and critic MLPs of 4 hidden
layers × 256 (:data:`PAPER_POLICY_KWARGS`) and a learning rate of 1e-4 (:data:`PAPER_PPO_KWARGS`).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import ActorCriticPolicy
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor, CombinedExtractor, FlattenExtractor
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule
from torch import nn

from mrmel_sb3.distributions import MRMELDistribution
from mrmel_sb3.spaces import MRMELActionSpace

#: Observation keys written by :class:`~mrmel_sb3.MRMELVecEnv` when it appends information.
NOMINAL_KEY = "nominal_actions"
MASK_KEY = "expert_mask"

#: The paper's network: 4 hidden layers of 256 for actor and critic.
PAPER_POLICY_KWARGS: dict[str, Any] = {"net_arch": {"pi": [256, 256, 256, 256], "vf": [256, 256, 256, 256]}}
#: The paper's PPO learning rate.
PAPER_PPO_KWARGS: dict[str, Any] = {"learning_rate": 1e-4}

#: Networks off-policy algorithms take from their policy (SAC, TD3, DDPG, DQN, QR-DQN, TQC aliases).
_OFF_POLICY_ATTRIBUTES = frozenset(
    {"actor", "actor_target", "critic", "critic_target", "q_net", "q_net_target", "quantile_net", "quantile_net_target"}
)


def _off_policy_error(who: str, what: str) -> AttributeError:
    return AttributeError(
        f"{who} {what}: MRMEL is on-policy; use PPO, A2C or sb3-contrib's TRPO / RecurrentPPO "
        "(MRMELLstmPolicy), not an off-policy algorithm (SAC, TD3, DDPG, DQN)"
    )


class MRMELActorCriticBase(ActorCriticPolicy):
    """What :class:`MRMELPolicy` and :class:`~mrmel_sb3.recurrent.MRMELLstmPolicy` share: the MRMEL head,
    masks and nominal actions read from the observation, constructor checks, the on-policy guard and the
    entropy statistics. Not used directly; it defines no ``forward``, so the recurrent variant keeps
    sb3-contrib's signatures.
    """

    residual_dim: int
    n_experts: int
    action_dist: MRMELDistribution

    # Construction helpers ---------------------------------------------------------------------------
    def _setup_mrmel(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        use_sde: bool,
        squash_output: bool,
        features_extractor_class: type[BaseFeaturesExtractor] | None,
        residual_entropy_weight: float,
        expert_entropy_weight: float,
        expert_mask_key: str | None,
        nominal_key: str,
        expert_prior: Sequence[float] | None = None,
    ) -> tuple[type[BaseFeaturesExtractor], MRMELDistribution]:
        """Check the arguments and read d, K and the gating from the action space (before SB3's ``__init__``).

        :return: the features extractor class to use and the MRMEL distribution
        """
        who = type(self).__name__
        if not isinstance(action_space, MRMELActionSpace):
            raise ValueError(
                f"{who}: action space {action_space} is not an MRMELActionSpace; "
                "wrap your VecEnv with mrmel_sb3.MRMELVecEnv(venv, experts)"
            )
        if use_sde:
            raise ValueError(f"{who}: use_sde=True is not supported; gSDE would corrupt the expert choice")
        if squash_output:
            raise ValueError(f"{who}: squash_output=True is not supported; tanh would corrupt the expert one-hot")
        if features_extractor_class is None:
            is_dict = isinstance(observation_space, spaces.Dict)
            features_extractor_class = CombinedExtractor if is_dict else FlattenExtractor
        self.residual_dim = action_space.residual_dim
        self.n_experts = action_space.n_experts
        self.gating = action_space.gating
        self.residual_entropy_weight = residual_entropy_weight
        self.expert_entropy_weight = expert_entropy_weight
        self.nominal_key = nominal_key
        self.expert_prior = self._check_prior(expert_prior)
        self.expert_mask_key = self._resolve_mask_key(observation_space, expert_mask_key)
        if self.gating == "soft":
            self._check_nominal_space(observation_space)
        # Built first so bad weights fail before any network is made.
        mrmel_dist = MRMELDistribution(
            self.residual_dim, self.n_experts, self.gating, residual_entropy_weight, expert_entropy_weight
        )
        self._entropy_sums = np.zeros(2)  # residual, expert: summed minibatch means since the last read
        self._entropy_batches = 0
        return features_extractor_class, mrmel_dist

    def _check_prior(self, prior: Sequence[float] | None) -> list[float] | None:
        if prior is None:
            return None
        values = [float(p) for p in prior]
        if len(values) != self.n_experts or not all(np.isfinite(values)) or min(values) <= 0:
            raise ValueError(
                f"{type(self).__name__}: expert_prior={list(prior)!r} is invalid; need {self.n_experts} positive "
                "numbers, one per expert in the pool's order"
            )
        total = sum(values)
        return [v / total for v in values]

    def _resolve_mask_key(self, observation_space: spaces.Space, key: str | None) -> str | None:
        if key is None:
            return None
        if key == "auto":
            return (
                MASK_KEY
                if isinstance(observation_space, spaces.Dict) and MASK_KEY in observation_space.spaces
                else None
            )
        who = type(self).__name__
        if not isinstance(observation_space, spaces.Dict) or key not in observation_space.spaces:
            raise ValueError(
                f"{who}: expert_mask_key={key!r} is not a key of the observation space {observation_space}; "
                "use MRMELVecEnv(..., append_expert_mask=True) or pass expert_mask_key=None"
            )
        shape = observation_space.spaces[key].shape
        if shape != (self.n_experts,):
            raise ValueError(
                f"{who}: observation[{key!r}] has shape {shape}; an expert mask needs shape ({self.n_experts},)"
            )
        return key

    def _check_nominal_space(self, observation_space: spaces.Space) -> None:
        who = type(self).__name__
        expected = (self.n_experts * self.residual_dim,)
        if not isinstance(observation_space, spaces.Dict) or self.nominal_key not in observation_space.spaces:
            raise ValueError(
                f"{who}: soft gating needs the nominal actions in observation[{self.nominal_key!r}]; "
                "use MRMELVecEnv(..., gating='soft') which appends them"
            )
        shape = observation_space.spaces[self.nominal_key].shape
        if shape != expected:
            raise ValueError(
                f"{who}: observation[{self.nominal_key!r}] has shape {shape}; soft gating needs {expected} (K×d)"
            )

    def _build(self, lr_schedule: Schedule) -> None:
        # SB3 builds the MLPs, a (d + K)-wide linear head (our [mean | logits], orthogonally initialised
        # with gain 0.01, so the expert choice starts uniform) and a log-std for all d + K outputs.
        super()._build(lr_schedule)
        # Only the residual has a std: keep d entries and rebuild the optimiser over the new parameter.
        self.log_std = nn.Parameter(self.log_std.data[: self.residual_dim].clone(), requires_grad=True)
        if self.expert_prior is not None:
            # the gate starts at the prior: the head's weights are ~0 (gain 0.01), its bias sets the logits
            head = self.action_net
            assert isinstance(head, nn.Linear)
            bias = head.bias.data
            bias[self.residual_dim :] = th.log(th.as_tensor(self.expert_prior, dtype=bias.dtype))
        self.optimizer = self.optimizer_class(self.parameters(), lr=lr_schedule(1), **self.optimizer_kwargs)  # type: ignore[call-arg]

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        for key in ("use_sde", "squash_output", "full_std", "use_expln"):
            data.pop(key, None)
        data.update(
            residual_entropy_weight=self.residual_entropy_weight,
            expert_entropy_weight=self.expert_entropy_weight,
            expert_mask_key=self.expert_mask_key,
            nominal_key=self.nominal_key,
            expert_prior=self.expert_prior,
        )
        return data

    def __getattr__(self, name: str) -> th.Tensor | nn.Module:
        # Off-policy algorithms read their networks from the policy right after building it: say why
        # there are none instead of a bare AttributeError.
        if name in _OFF_POLICY_ATTRIBUTES:
            raise _off_policy_error(type(self).__name__, f"has no {name!r}")
        return super().__getattr__(name)

    # Distribution -----------------------------------------------------------------------------------
    def _obs_extras(self, obs: PyTorchObs) -> tuple[th.Tensor | None, th.Tensor | None]:
        """Nominal actions ``(n, K, d)`` (soft gating) and expert mask ``(n, K)`` read from the observation."""
        nominal = mask = None
        if isinstance(obs, dict):
            if self.gating == "soft":
                nominal = obs[self.nominal_key].float().reshape(-1, self.n_experts, self.residual_dim)
            if self.expert_mask_key is not None:
                mask = obs[self.expert_mask_key]
        return nominal, mask

    def _get_mrmel_distribution(self, latent_pi: th.Tensor, obs: PyTorchObs) -> MRMELDistribution:
        nominal, mask = self._obs_extras(obs)
        return self.action_dist.proba_distribution(self.action_net(latent_pi), self.log_std, nominal, mask)

    # Entropy statistics ------------------------------------------------------------------------------
    def _record_entropies(self, distribution: MRMELDistribution) -> None:
        """Accumulate the unweighted residual and expert entropies of a training minibatch."""
        with th.no_grad():
            self._entropy_sums += (
                float(distribution.residual_entropy().mean()),
                float(distribution.expert_entropy().mean()),
            )
        self._entropy_batches += 1

    def pop_entropy_stats(self) -> dict[str, float]:
        """Mean residual and expert entropies over the minibatches evaluated since the last call.

        Filled by ``evaluate_actions`` (the loss of PPO, A2C, RecurrentPPO), so after an update it holds
        that update's values; :class:`~mrmel_sb3.ExpertUsageCallback` logs them as
        ``mrmel/residual_entropy`` and ``mrmel/expert_entropy``.

        :return: ``{"residual_entropy", "expert_entropy"}``, or ``{}`` when nothing was evaluated
        """
        if self._entropy_batches == 0:
            return {}
        residual, expert = self._entropy_sums / self._entropy_batches
        self._entropy_sums[:] = 0.0
        self._entropy_batches = 0
        return {"residual_entropy": float(residual), "expert_entropy": float(expert)}


class MRMELPolicy(MRMELActorCriticBase):
    """Actor-critic policy for MRMEL (hard gating, the paper) or its soft-gating variant.

    All arguments of :class:`stable_baselines3.common.policies.ActorCriticPolicy` are accepted, except
    that ``use_sde=True`` and ``squash_output=True`` are refused (they would corrupt the expert part).
    Every argument documented below is supported; the policy has no experimental options.

    :param observation_space: observation space (Box, or Dict when the wrapper appends nominal actions or
        an expert mask)
    :param action_space: an :class:`~mrmel_sb3.spaces.MRMELActionSpace`
    :param lr_schedule: learning-rate schedule
    :param features_extractor_class: default ``FlattenExtractor`` for Box observations and
        ``CombinedExtractor`` for Dict observations
    :param residual_entropy_weight: weight of the residual (Gaussian) entropy; effective coefficient is
        ``ent_coef × residual_entropy_weight``
    :param expert_entropy_weight: weight of the expert-choice entropy; effective coefficient is
        ``ent_coef × expert_entropy_weight``
    :param expert_mask_key: Dict-observation key holding K availability bits (1 = may be chosen); masked
        experts get zero probability. ``"auto"`` uses ``"expert_mask"`` when present; ``None`` disables.
    :param nominal_key: Dict-observation key holding the K×d nominal actions (needed for soft gating)
    :param expert_prior: initial expert-choice probabilities (K positive numbers in the pool's order,
        normalised): the gate starts there instead of uniform. A uniform gate re-drawn every step mixes
        every expert, and its argmax (deterministic evaluation) is an arbitrary expert per state
    :param active_index: many-agent envs with empty slots (the eco-driving env): index of the ``active``
        flag in the (flat, or ``active_key`` entry of the Dict) observation. Rollout-time inference
        (``forward``, ``predict``) then runs the networks on the active rows only; an inactive row gets
        residual 0, the first expert (hard) or a uniform gate (soft), value 0 and log-probability 0, which
        an active-agent buffer (:class:`~mrmel_sb3.ActiveAgentRolloutBuffer`) never trains on. With 5 %
        of 256 slots occupied this skips 95 % of the rollout's matrix products
    :param active_key: Dict observations: the key whose Box holds the flag (default ``"observation"``)
    :param n_critics: refused; off-policy algorithms (DDPG) pass it, and MRMEL is on-policy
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
        residual_entropy_weight: float = 1.0,
        expert_entropy_weight: float = 1.0,
        expert_mask_key: str | None = "auto",
        nominal_key: str = NOMINAL_KEY,
        expert_prior: Sequence[float] | None = None,
        active_index: int | None = None,
        active_key: str | None = None,
        n_critics: int | None = None,
    ) -> None:
        if n_critics is not None:  # DDPG passes it: refuse with the on-policy message, not a TypeError
            raise _off_policy_error(type(self).__name__, "does not take 'n_critics'")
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
        )
        self.action_dist = mrmel_dist
        self.active_index, self.active_key = self._check_active(observation_space, active_index, active_key)

    def _check_active(
        self, observation_space: spaces.Space, index: int | None, key: str | None
    ) -> tuple[int | None, str | None]:
        if index is None:
            return None, None
        box = observation_space
        if isinstance(observation_space, spaces.Dict):
            key = key or "observation"
            if key not in observation_space.spaces:
                raise ValueError(
                    f"{type(self).__name__}: active_key={key!r} is not a key of {list(observation_space.spaces)}"
                )
            box = observation_space.spaces[key]
        shape = box.shape
        if shape is None or len(shape) != 1 or not -shape[0] <= int(index) < shape[0]:
            raise ValueError(
                f"{type(self).__name__}: active_index={index!r} is invalid for an observation of shape {shape}"
            )
        return int(index), key if isinstance(observation_space, spaces.Dict) else None

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(active_index=self.active_index, active_key=self.active_key)
        return data

    def _active_rows(self, obs: PyTorchObs) -> th.Tensor | None:
        """Indices of the active rows, or ``None`` to run every row (no flag configured, or all active)."""
        if self.active_index is None:
            return None
        flags = obs[self.active_key] if isinstance(obs, dict) else obs  # type: ignore[index]
        active = flags[:, self.active_index] > 0.5
        if bool(active.all()):
            return None
        return th.nonzero(active, as_tuple=True)[0]

    @staticmethod
    def _rows(obs: PyTorchObs, rows: th.Tensor) -> PyTorchObs:
        """These rows of an observation batch (flat or Dict)."""
        return {k: v[rows] for k, v in obs.items()} if isinstance(obs, dict) else obs[rows]

    def _inactive_actions(self, obs: PyTorchObs) -> th.Tensor:
        """What every row would emit if inactive: residual 0 and a valid expert part (ignored by the env)."""
        like = next(iter(obs.values())) if isinstance(obs, dict) else obs
        out = th.zeros((len(like), self.residual_dim + self.n_experts), dtype=th.float32, device=like.device)
        if self.gating == "hard":
            out[:, self.residual_dim] = 1.0
        else:
            out[:, self.residual_dim :] = 1.0 / self.n_experts
        return out

    def _latents(self, obs: PyTorchObs) -> tuple[th.Tensor, th.Tensor]:
        features = self.extract_features(obs)
        if self.share_features_extractor:
            return self.mlp_extractor(features)
        pi_features, vf_features = features
        return self.mlp_extractor.forward_actor(pi_features), self.mlp_extractor.forward_critic(vf_features)

    def forward(self, obs: PyTorchObs, deterministic: bool = False) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
        rows = self._active_rows(obs)
        if rows is None:
            return self._forward_all(obs, deterministic)
        actions = self._inactive_actions(obs)
        values = th.zeros((len(actions), 1), dtype=actions.dtype, device=actions.device)
        log_prob = th.zeros(len(actions), dtype=actions.dtype, device=actions.device)
        if len(rows):
            a, v, lp = self._forward_all(self._rows(obs, rows), deterministic)
            actions[rows], values[rows], log_prob[rows] = a.reshape(len(rows), -1), v, lp
        return actions.reshape((-1, *self.action_space.shape)), values, log_prob  # type: ignore[misc]

    def _forward_all(self, obs: PyTorchObs, deterministic: bool) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
        latent_pi, latent_vf = self._latents(obs)
        distribution = self._get_mrmel_distribution(latent_pi, obs)
        actions = distribution.get_actions(deterministic=deterministic)
        log_prob = distribution.log_prob(actions)
        return actions.reshape((-1, *self.action_space.shape)), self.value_net(latent_vf), log_prob  # type: ignore[misc]

    def evaluate_actions(self, obs: PyTorchObs, actions: th.Tensor) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
        latent_pi, latent_vf = self._latents(obs)
        distribution = self._get_mrmel_distribution(latent_pi, obs)
        self._record_entropies(distribution)
        return self.value_net(latent_vf), distribution.log_prob(actions), distribution.entropy()

    def _predict(self, observation: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        rows = self._active_rows(observation)
        if rows is None:
            return self.get_distribution(observation).get_actions(deterministic=deterministic)
        actions = self._inactive_actions(observation)
        if len(rows):
            chosen = self.get_distribution(self._rows(observation, rows)).get_actions(deterministic=deterministic)
            actions[rows] = chosen.reshape(len(rows), -1)
        return actions

    def get_distribution(self, obs: PyTorchObs) -> MRMELDistribution:
        features = super(ActorCriticPolicy, self).extract_features(obs, self.pi_features_extractor)
        return self._get_mrmel_distribution(self.mlp_extractor.forward_actor(features), obs)

    def expert_probabilities(self, obs: PyTorchObs) -> th.Tensor:
        """Probability of each expert (hard) or gate weights (soft), shape ``(n, K)``, for analysis.

        :param obs: observation batch, already a tensor (see ``obs_to_tensor``)
        """
        with th.no_grad():
            dist = self.get_distribution(obs)
        assert dist.categorical is not None
        return dist.categorical.probs
