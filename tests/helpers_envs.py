"""Small gymnasium envs and experts for the core-plugin tests, and a loader for the scripts the tests read.

Kept in an importable module (not in conftest) so that ``SubprocVecEnv`` children started with
``spawn`` / ``forkserver`` can unpickle the env factories.
"""

from __future__ import annotations

from pathlib import Path
from types import ModuleType
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces


class PointMassEnv(gym.Env):
    """d-dimensional point mass that should reach a target.

    Observation ``[position (d) | target (d)]``; action: a velocity in the action bounds. The episode is
    truncated after ``max_steps`` steps (``TimeLimit.truncated`` path of SB3). Every info carries the
    action actually received (``applied_action``) and the raw observation it produced (``raw_obs``).

    :param dim: dimension d
    :param action_low: lower action bound (scalar or d-vector)
    :param action_high: upper action bound (scalar or d-vector)
    :param max_steps: episode length
    """

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(
        self,
        dim: int = 1,
        action_low: float | np.ndarray = -1.0,
        action_high: float | np.ndarray = 1.0,
        max_steps: int = 10,
    ) -> None:
        super().__init__()
        self.dim = dim
        low = np.broadcast_to(np.asarray(action_low, dtype=np.float32), (dim,)).copy()
        high = np.broadcast_to(np.asarray(action_high, dtype=np.float32), (dim,)).copy()
        self.action_space = spaces.Box(low, high, dtype=np.float32)
        self.observation_space = spaces.Box(-10.0, 10.0, shape=(2 * dim,), dtype=np.float32)
        self.max_steps = max_steps
        self.position = np.zeros(dim, dtype=np.float32)
        self.target = np.zeros(dim, dtype=np.float32)
        self.t = 0
        self.last_action: np.ndarray | None = None

    def _obs(self) -> np.ndarray:
        return np.concatenate([self.position, self.target]).astype(np.float32)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        self.position = self.np_random.uniform(-2.0, 2.0, self.dim).astype(np.float32)
        self.target = self.np_random.uniform(3.0, 6.0, self.dim).astype(np.float32)
        self.t = 0
        return self._obs(), {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        action = np.asarray(action, dtype=np.float32).reshape(self.dim)
        self.last_action = action.copy()
        self.position = np.clip(self.position + action, -10.0, 10.0).astype(np.float32)
        self.t += 1
        obs = self._obs()
        reward = -float(np.abs(self.position - self.target).sum())
        truncated = self.t >= self.max_steps
        return obs, reward, False, truncated, {"applied_action": action.copy(), "raw_obs": obs.copy()}


class DictPointMassEnv(PointMassEnv):
    """:class:`PointMassEnv` with a Dict observation ``{"position", "target"}``."""

    def __init__(self, dim: int = 1, max_steps: int = 10) -> None:
        super().__init__(dim=dim, max_steps=max_steps)
        box = spaces.Box(-10.0, 10.0, shape=(dim,), dtype=np.float32)
        self.observation_space = spaces.Dict([("position", box), ("target", box)])

    def _obs(self) -> dict[str, np.ndarray]:  # type: ignore[override]
        return {"position": self.position.copy(), "target": self.target.copy()}

    def step(self, action: np.ndarray) -> tuple[Any, float, bool, bool, dict]:
        obs, reward, terminated, truncated, info = super().step(action)
        info["raw_obs"] = {k: v.copy() for k, v in obs.items()}
        return obs, reward, terminated, truncated, info


class ActiveFlagEnv(gym.Env):
    """One slot of a many-agent env: observation ``[position, target, active]``.

    Every third episode is a *dummy*: the slot is empty (``active = 0``), the single step gives reward 0
    and terminates. Real episodes last ``episode_length`` steps with ``active = 1``.

    :param episode_length: length of real episodes
    :param offset: shifts the dummy schedule (to desynchronise slots)
    """

    def __init__(self, episode_length: int = 4, offset: int = 0) -> None:
        super().__init__()
        self.observation_space = spaces.Box(-10.0, 10.0, shape=(3,), dtype=np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)
        self.episode_length = episode_length
        self.episode = offset
        self.active = True
        self.position = 0.0
        self.t = 0

    def _obs(self) -> np.ndarray:
        if not self.active:
            return np.zeros(3, dtype=np.float32)
        return np.array([self.position, 3.0, 1.0], dtype=np.float32)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        self.episode += 1
        self.active = self.episode % 3 != 0
        self.position = float(self.np_random.uniform(-1.0, 1.0))
        self.t = 0
        return self._obs(), {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        if not self.active:
            return self._obs(), 0.0, True, False, {}
        self.position = float(np.clip(self.position + float(np.asarray(action).reshape(-1)[0]), -10.0, 10.0))
        self.t += 1
        reward = -abs(self.position - 3.0)
        return self._obs(), reward, self.t >= self.episode_length, False, {}


class DiscreteActionEnv(gym.Env):
    """An env with a Discrete action space (refused by MRMELVecEnv)."""

    def __init__(self) -> None:
        super().__init__()
        self.observation_space = spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
        self.action_space = spaces.Discrete(3)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        return np.zeros(2, dtype=np.float32), {}

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict]:
        return np.zeros(2, dtype=np.float32), 0.0, False, False, {}


class RecordingExpert:
    """Expert ``gain · (target − position)`` (per dimension, Box obs) that records every batch it saw.

    :param name: expert name
    :param dim: action dimension d
    :param gain: proportional gain
    """

    def __init__(self, name: str = "p_ctrl", dim: int = 1, gain: float = 0.5) -> None:
        self.name = name
        self.dim = dim
        self.gain = gain
        self.seen: list[Any] = []

    def act(self, obs: Any) -> np.ndarray:
        if isinstance(obs, dict):
            self.seen.append({k: np.array(v, copy=True) for k, v in obs.items()})
            position, target = obs["position"], obs["target"]
        else:
            self.seen.append(np.array(obs, copy=True))
            position, target = obs[:, : self.dim], obs[:, self.dim : 2 * self.dim]
        return (self.gain * (target - position)).astype(np.float32)


class ThresholdAvailableExpert:
    """Constant expert that is available only where ``obs[:, index] > threshold``.

    :param name: expert name
    :param value: constant nominal action (1-d actions)
    :param index: observation entry tested
    :param threshold: availability threshold
    """

    def __init__(self, name: str, value: float, index: int = 0, threshold: float = 0.0) -> None:
        self.name = name
        self.value = value
        self.index = index
        self.threshold = threshold

    def act(self, obs: np.ndarray) -> np.ndarray:
        return np.full((len(obs), 1), self.value, dtype=np.float32)

    def available(self, obs: np.ndarray) -> np.ndarray:
        return np.asarray(obs)[:, self.index] > self.threshold


class EnvIndexAvailableExpert:
    """Constant expert available only in the envs listed in ``available_envs`` (by batch row).

    :param name: expert name
    :param value: constant nominal action (1-d actions)
    :param available_envs: rows where the expert may be chosen
    """

    def __init__(self, name: str, value: float, available_envs: tuple[int, ...]) -> None:
        self.name = name
        self.value = value
        self.available_envs = available_envs

    def act(self, obs: np.ndarray) -> np.ndarray:
        return np.full((len(obs), 1), self.value, dtype=np.float32)

    def available(self, obs: np.ndarray) -> np.ndarray:
        out = np.zeros(len(obs), dtype=bool)
        out[[i for i in self.available_envs if i < len(obs)]] = True
        return out


def make_point_mass(dim: int = 1, seed: int = 0, **kwargs: Any) -> PointMassEnv:
    """Factory used by the vec-env helpers (picklable by reference)."""
    env = PointMassEnv(dim=dim, **kwargs)
    env.reset(seed=seed)
    return env


class HandoverSlotEnv(gym.Env):
    """One vehicle slot whose vehicles come and go: vehicle ``k`` drives ``length`` steps, then leaves (the
    episode ends, terminated or truncated) and vehicle ``k + 1`` takes the slot at the reset.

    Observation ``[vehicle, t, active = 1]`` (``t``: steps the vehicle has driven); the reward of a step
    is :meth:`reward_of` the observation it was taken from, so a test can recompute it from a rollout.

    :param length: steps each vehicle drives
    :param truncate: the vehicle leaving is a truncation (``TimeLimit.truncated``) instead of a termination
    """

    def __init__(self, length: int = 3, truncate: bool = False) -> None:
        super().__init__()
        self.observation_space = spaces.Box(-100.0, 100.0, shape=(3,), dtype=np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)
        self.length = length
        self.truncate = truncate
        self.vehicle = -1
        self.t = 0

    @staticmethod
    def reward_of(obs: np.ndarray) -> np.ndarray:
        """Reward of the step taken from observation(s) ``obs``: ``1 + vehicle + 0.1·t``."""
        obs = np.asarray(obs, dtype=np.float64)
        return 1.0 + obs[..., 0] + 0.1 * obs[..., 1]

    def _obs(self) -> np.ndarray:
        return np.array([self.vehicle, self.t, 1.0], dtype=np.float32)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        self.vehicle += 1
        self.t = 0
        return self._obs(), {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        reward = float(self.reward_of(self._obs()))
        self.t += 1
        leaves = self.t >= self.length
        return self._obs(), reward, leaves and not self.truncate, leaves and self.truncate, {}


class TargetBanditEnv(gym.Env):
    """One-step episodes with a constant observation: the reward is ``−|a − target|`` for the applied
    action ``a``. Over experts ``ConstantExpert(target)`` and ``ConstantExpert(−target)`` (residuals within
    ±1 cannot close the gap), the first is clearly the better one.

    :param target: the best action, in (0, 1]
    """

    observation_space = spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
    action_space = spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)

    def __init__(self, target: float = 0.8) -> None:
        super().__init__()
        self.target = target

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        return np.array([1.0, -1.0], dtype=np.float32), {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        reward = -abs(float(np.asarray(action).reshape(-1)[0]) - self.target)
        return np.array([1.0, -1.0], dtype=np.float32), reward, True, False, {}


def load_script(path: Path) -> ModuleType:
    """Import a script that is not in a package (``tools/``, ``benchmarks/``) as a module.

    :param path: the script's file
    """
    import importlib.util

    spec = importlib.util.spec_from_file_location(path.stem, path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module
