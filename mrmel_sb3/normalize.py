"""``VecNormalize`` for many-agent envs with empty slots: statistics from active slots only.

SB3's :class:`~stable_baselines3.common.vec_env.VecNormalize` updates its return statistics with every
env's reward. In a slot env most slots can be empty (reward 0, a dummy episode per step), so the reward
scale drifts with the share of empty slots, and with ``norm_obs=True`` the ``active`` flag itself is
normalised, so a buffer comparing it with 0.5 no longer finds the active samples.
:class:`ActiveVecNormalize` fixes both:

- the discounted-return statistics are updated with the returns of the slots that were active for the
  reward (the flag of the observation the action was taken on), and the observation statistics with
  the active rows only;
- the ``active`` column is passed through unnormalised (always 0 or 1), so
  :class:`~mrmel_sb3.buffers.ActiveAgentRolloutBuffer` reads it whatever the normalisation.

.. code-block:: python

    env = ActiveVecNormalize(MRMELVecEnv(raw, experts, active_key=i), active_index=i, norm_obs=False)
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces
from stable_baselines3.common.vec_env import VecEnv, VecNormalize
from stable_baselines3.common.vec_env.base_vec_env import VecEnvStepReturn


class ActiveVecNormalize(VecNormalize):
    """:class:`VecNormalize` whose statistics only see active slots (see the module docstring).

    :param venv: the env to wrap (flat ``Box`` observations with an ``active`` column, or a ``Dict`` whose
        ``active_key`` entry is such a Box, as :class:`~mrmel_sb3.vec_env.MRMELVecEnv` gives with soft gating)
    :param active_index: column of the ``active`` flag in the observation (in ``observation[active_key]``)
    :param active_key: Dict observations only: the key whose Box holds the flag
    :param kwargs: options of :class:`VecNormalize` (``norm_obs``, ``norm_reward``, ``gamma``...)
    """

    def __init__(self, venv: VecEnv, active_index: int, active_key: str = "observation", **kwargs: Any) -> None:
        super().__init__(venv, **kwargs)
        space = self.observation_space
        if isinstance(space, spaces.Dict):
            if active_key not in space.spaces:
                raise ValueError(
                    f"ActiveVecNormalize: active_key={active_key!r} is not a key of {list(space.spaces)}; name the "
                    "Dict key that holds the active flag"
                )
            space = space.spaces[active_key]
            self.active_key: str | None = active_key
        else:
            self.active_key = None
        shape = space.shape
        if shape is None or len(shape) != 1 or not -shape[0] <= int(active_index) < shape[0]:
            raise ValueError(
                f"ActiveVecNormalize: active_index={active_index!r} is invalid; need a column of a flat observation "
                f"of shape {shape}"
            )
        self.active_index = int(active_index)
        self._active = np.zeros(self.num_envs, dtype=bool)

    def _flags(self, obs: Any) -> np.ndarray:
        return np.asarray(obs if self.active_key is None else obs[self.active_key])

    def _active_of(self, obs: Any) -> np.ndarray:
        return self._flags(obs)[:, self.active_index] > 0.5

    def _update_obs_rms(self, obs: Any, rows: np.ndarray) -> None:
        if isinstance(obs, dict) and isinstance(self.obs_rms, dict):
            for key, rms in self.obs_rms.items():
                rms.update(obs[key][rows])
        else:
            self.obs_rms.update(obs[rows])

    def normalize_obs(self, obs: Any) -> Any:
        """Normalise an observation batch (or one observation) but keep the ``active`` column as it is.

        :param obs: raw observation(s)
        """
        out: Any = super().normalize_obs(obs)
        if self.norm_obs:
            raw = self._flags(obs)
            target = out if self.active_key is None else out[self.active_key]
            target[..., self.active_index] = raw[..., self.active_index]
        return out

    def reset(self) -> Any:
        obs: Any = self.venv.reset()
        self.old_obs = obs
        self.returns = np.zeros(self.num_envs)
        self._active = self._active_of(obs)
        if self.training and self.norm_obs and self._active.any():
            self._update_obs_rms(obs, self._active)
        return self.normalize_obs(obs)

    def step_wait(self) -> VecEnvStepReturn:
        obs: Any
        obs, rewards, dones, infos = self.venv.step_wait()
        self.old_obs = obs
        self.old_reward = rewards
        acted = self._active  # slots whose reward this is: active when the action was taken
        now = self._active_of(obs)
        if self.training and self.norm_obs and now.any():
            self._update_obs_rms(obs, now)
        normalized = self.normalize_obs(obs)
        if self.training:
            self.returns = self.returns * self.gamma + rewards
            if acted.any():
                self.ret_rms.update(self.returns[acted])
        out_rewards = self.normalize_reward(rewards)
        # without observation normalisation there is nothing to do (VecNormalize would deep-copy each one:
        # the empty slots of a slot env end an episode at every step)
        for idx in np.flatnonzero(dones) if self.norm_obs else ():
            if "terminal_observation" in infos[idx]:
                infos[idx]["terminal_observation"] = self.normalize_obs(infos[idx]["terminal_observation"])
        self.returns[dones] = 0
        self._active = now
        return normalized, out_rewards, dones, infos

    def __setstate__(self, state: dict[str, Any]) -> None:
        super().__setstate__(state)
        if "_active" not in state:  # pickled before the first step
            self._active = np.zeros(getattr(self, "num_envs", 0), dtype=bool)
        if "active_key" not in state:  # pickled before Dict observations were supported: flat observations
            self.active_key = None
