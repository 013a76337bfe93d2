"""Rollout buffers that train only on the samples of active agents.

Many-vehicle envs expose one VecEnv slot per vehicle; a slot without a vehicle returns a dummy
transition (observation with ``active = 0``, reward 0, ``done``). SB3 has no per-sample mask, but
``PPO(..., rollout_buffer_class=ActiveAgentRolloutBuffer, rollout_buffer_kwargs={...})`` is public: this
buffer computes returns and advantages as usual (the dummies are their own one-step episodes, so they
do not leak into real ones) and then yields minibatches drawn from the active samples only.

A rollout without a single active sample raises ``ValueError`` (there is nothing to learn from, and
SB3's ``train()`` needs a minibatch): size ``n_steps`` so that every rollout holds agents.

Keep the active flag out of observation normalisation (``VecNormalize(norm_obs=False)`` for envs that
normalise themselves, or a Dict observation with ``norm_obs_keys``), since the flag is read from the
stored observation with a 0.5 threshold.
"""

from __future__ import annotations

import warnings
from collections.abc import Generator
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import DictRolloutBuffer, RolloutBuffer
from stable_baselines3.common.type_aliases import DictRolloutBufferSamples, RolloutBufferSamples


class _ActiveSamplesMixin:
    """Shared logic: find the active samples and draw minibatches among them only."""

    active_index: int | None
    active_key: str | None
    buffer_size: int
    n_envs: int
    generator_ready: bool
    observations: Any

    def _setup_active(self, observation_space: spaces.Space, active_index: int | None, active_key: str | None) -> None:
        #: fraction of active samples in the last rollout (for logging)
        self.active_fraction = float("nan")
        if active_index is None:  # every sample is an agent's (single-agent envs): only the indexed batches
            self.active_index, self.active_key = None, active_key
            return
        if isinstance(observation_space, spaces.Dict):
            if active_key is None or active_key not in observation_space.spaces:
                raise ValueError(
                    f"ActiveAgentRolloutBuffer: active_key={active_key!r} is not a key of "
                    f"{list(observation_space.spaces)};"
                    " name the Dict key that holds the active flag"
                )
            space = observation_space.spaces[active_key]
        else:
            space = observation_space
        if not isinstance(space, spaces.Box) or len(space.shape) != 1:
            raise ValueError(f"ActiveAgentRolloutBuffer: the active flag must live in a flat Box; got {space}")
        size = space.shape[0]
        if not -size <= active_index < size:
            raise ValueError(
                f"ActiveAgentRolloutBuffer: active_index={active_index} is out of range for an observation of {size} "
                "entries"
            )
        self.active_index = active_index
        self.active_key = active_key

    def _flat_active_mask(self) -> np.ndarray:
        # Called after swap_and_flatten: observations are (buffer_size * n_envs, ...).
        if self.active_index is None:
            return np.ones(self.buffer_size * self.n_envs, dtype=bool)
        obs = self.observations[self.active_key] if self.active_key is not None else self.observations
        return obs[:, self.active_index] > 0.5

    def _active_indices(self) -> np.ndarray:
        mask = self._flat_active_mask()
        self.active_fraction = float(mask.mean()) if len(mask) else float("nan")
        if not mask.any():
            # No agent acted in this rollout (e.g. every simulation empty for its whole length). SB3's train()
            # needs at least one minibatch, so yield one neutral sample: zero advantage and its return equal to
            # its value give zero policy and value losses (only an entropy bonus, ent_coef > 0, acts on it).
            warnings.warn(
                f"ActiveAgentRolloutBuffer: no active sample in this rollout of {len(mask)} samples (flag at "
                f"index {self.active_index}); the update is neutral (longer rollouts or more slots avoid this)",
                RuntimeWarning,
                stacklevel=3,
            )
            self.advantages[0] = 0.0  # type: ignore[attr-defined]
            self.returns[0] = self.values[0]  # type: ignore[attr-defined]
            return np.zeros(1, dtype=np.int64)
        return np.random.permutation(np.flatnonzero(mask))

    def _active_batches(self, batch_size: int | None) -> Generator[Any, None, None]:
        for _, samples in self.get_indexed(batch_size):
            yield samples

    def get_indexed(self, batch_size: int | None = None) -> Generator[tuple[np.ndarray, Any], None, None]:
        """Like ``get()``, with each minibatch's flat sample indices (stable across epochs of one rollout).

        An algorithm that keeps per-sample quantities of its own across epochs (e.g. the old
        log-probability of each part of the action) indexes them with these.

        :param batch_size: minibatch size (``None``: one batch of every active sample)
        :return: pairs ``(indices, samples)``
        """
        # SB3's get(), restricted to the active samples.
        assert self.full, "the rollout buffer must be full before sampling"  # type: ignore[attr-defined]
        if not self.generator_ready:
            if isinstance(self.observations, dict):
                for key, obs in self.observations.items():
                    self.observations[key] = self.swap_and_flatten(obs)  # type: ignore[attr-defined]
            else:
                self.observations = self.swap_and_flatten(self.observations)  # type: ignore[attr-defined]
            for name in ("actions", "values", "log_probs", "advantages", "returns"):
                self.__dict__[name] = self.swap_and_flatten(self.__dict__[name])  # type: ignore[attr-defined]
            self.generator_ready = True
        indices = self._active_indices()
        if batch_size is None:
            batch_size = len(indices)
        for start in range(0, len(indices), max(batch_size, 1)):
            batch = indices[start : start + batch_size]
            yield batch, self._get_samples(batch)  # type: ignore[attr-defined]


class ActiveAgentRolloutBuffer(_ActiveSamplesMixin, RolloutBuffer):
    """RolloutBuffer yielding only samples whose observation marks the agent active.

    For Dict observation spaces an :class:`ActiveAgentDictRolloutBuffer` is built instead, so one name
    serves both (``rollout_buffer_class=ActiveAgentRolloutBuffer``).

    :param buffer_size: steps per env in a rollout
    :param observation_space: observation space
    :param action_space: action space
    :param device: torch device
    :param gae_lambda: GAE lambda
    :param gamma: discount factor
    :param n_envs: number of envs (slots)
    :param active_index: index of the active flag in the flat observation (default: last entry); ``None``:
        every sample is active (a plain buffer with :meth:`get_indexed`)
    :param active_key: Dict observations only: the key whose Box holds the flag at ``active_index``
    """

    def __new__(cls, *args: Any, **kwargs: Any) -> Any:
        observation_space = kwargs.get("observation_space", args[1] if len(args) > 1 else None)
        if cls is ActiveAgentRolloutBuffer and isinstance(observation_space, spaces.Dict):
            # Python skips __init__ when __new__ returns another class's instance: initialise it here.
            buffer = ActiveAgentDictRolloutBuffer.__new__(ActiveAgentDictRolloutBuffer)
            ActiveAgentDictRolloutBuffer.__init__(buffer, *args, **kwargs)
            return buffer
        return super().__new__(cls)

    def __init__(
        self,
        buffer_size: int,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        device: th.device | str = "auto",
        gae_lambda: float = 1,
        gamma: float = 0.99,
        n_envs: int = 1,
        active_index: int | None = -1,
        active_key: str | None = None,
    ) -> None:
        self._setup_active(observation_space, active_index, active_key)
        super().__init__(buffer_size, observation_space, action_space, device, gae_lambda, gamma, n_envs)

    def get(self, batch_size: int | None = None) -> Generator[RolloutBufferSamples, None, None]:
        yield from self._active_batches(batch_size)


class ActiveAgentDictRolloutBuffer(_ActiveSamplesMixin, DictRolloutBuffer):
    """DictRolloutBuffer yielding only samples whose observation marks the agent active.

    :param buffer_size: steps per env in a rollout
    :param observation_space: Dict observation space
    :param action_space: action space
    :param device: torch device
    :param gae_lambda: GAE lambda
    :param gamma: discount factor
    :param n_envs: number of envs (slots)
    :param active_index: index of the active flag within ``observation[active_key]``; ``None``: every sample
        is active
    :param active_key: the key whose Box holds the flag
    """

    def __init__(
        self,
        buffer_size: int,
        observation_space: spaces.Dict,
        action_space: spaces.Space,
        device: th.device | str = "auto",
        gae_lambda: float = 1,
        gamma: float = 0.99,
        n_envs: int = 1,
        active_index: int | None = -1,
        active_key: str | None = "observation",
    ) -> None:
        self._setup_active(observation_space, active_index, active_key)
        super().__init__(buffer_size, observation_space, action_space, device, gae_lambda, gamma, n_envs)

    def get(self, batch_size: int | None = None) -> Generator[DictRolloutBufferSamples, None, None]:  # type: ignore[override]
        yield from self._active_batches(batch_size)
