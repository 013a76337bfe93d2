"""Nominal controllers ("experts") that MRMEL mixes.

An expert is anything with a ``name`` and a vectorised ``act(obs)``: it receives the *raw* observation
batch of the wrapped VecEnv (one row per env, or a dict of such arrays) and returns one nominal action
per env. Experts are plain numpy; they are evaluated once per step for all envs at once.

Generic experts here know nothing of any task. Task experts (for example the eco-driving IDM and GLOSA
controllers in :mod:`mrmel_sb3.ecodriving.experts`) read named fields of their task's observation.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any, Protocol, runtime_checkable

import numpy as np
from gymnasium import spaces

ObsBatch = np.ndarray | dict[str, np.ndarray]


@runtime_checkable
class Expert(Protocol):
    """Protocol of a nominal controller.

    Required: ``name`` and ``act``. ``act`` is typed ``obs: Any`` so that an expert written for its task's
    observation (``def act(self, obs: np.ndarray) -> np.ndarray``) satisfies the protocol under mypy.
    Optional (looked up with ``getattr``):

    - ``check_observation_space(space)``: raise ``ValueError`` when the observation space cannot serve
      this expert (called once by :class:`~mrmel_sb3.MRMELVecEnv`);
    - ``available(obs) -> np.ndarray`` of bools, shape ``(n_envs,)``: where the expert may be chosen
      (feeds the expert mask; only used with ``MRMELVecEnv(append_expert_mask=True)``, which the wrapper
      warns about when it is off);
    - ``reset(n_envs)``: called when the wrapper is reset (all envs), for experts with internal state;
    - ``reset_envs(indices)``: called with the indices of the envs that finished an episode at a step
      (SB3 VecEnvs reset those automatically), before the expert sees their first observation;
    - ``hands_over = True``: choosing this expert hands the step to the task's own controller (for
      example SUMO's driver model). The mixer then applies :data:`HAND_OVER` (NaN) to that env, which the
      task must accept as "no command" (see :func:`hands_over` and :class:`~mrmel_sb3.MRMELVecEnv`), and no
      residual. ``act``
      still returns a finite estimate of what that controller will do: the policy sees it as the expert's
      nominal action.
    """

    @property
    def name(self) -> str:
        """Name used in logs, expert shares and saved action spaces (unique within a pool)."""
        ...

    def act(self, obs: Any) -> np.ndarray:
        """Return the nominal actions, shape ``(n_envs, action_dim)`` (or ``(n_envs,)`` when the dim is 1).

        :param obs: raw observation batch of the wrapped VecEnv (an array, or a dict of arrays)
        """
        ...


#: The hand-over action: an env whose action is this (NaN) gives its step to the task's own controller
#: (the eco-driving env: that AV's step goes to SUMO's driver), with no residual. The mixer writes it where
#: the chosen expert :func:`hands_over`; a task that accepts it sets :data:`ACCEPTS_HANDOVER` and tests
#: its actions with :func:`is_hand_over`. It lives in the core because the core's mixer produces it.
HAND_OVER: float = float("nan")
#: attribute a VecEnv sets to ``True`` when it accepts :data:`HAND_OVER` ("the task's own controller acts")
ACCEPTS_HANDOVER = "accepts_handover"


def is_hand_over(actions: np.ndarray) -> np.ndarray:
    """Where an action batch holds :data:`HAND_OVER`, elementwise (any other value, inf included, is not).

    :param actions: actions (any shape)
    :return: booleans of the same shape
    """
    return np.isnan(actions)


def hands_over(expert: Any) -> bool:
    """Whether choosing ``expert`` hands the step to the task's own controller (its ``hands_over`` flag).

    :param expert: an expert
    """
    return bool(getattr(expert, "hands_over", False))


def batch_size(obs: ObsBatch) -> int:
    """Number of envs in an observation batch (array or dict of arrays).

    :param obs: observation batch
    :return: leading dimension
    """
    if isinstance(obs, dict):
        return len(next(iter(obs.values())))
    return len(obs)


class ZeroExpert:
    """Always outputs zero: with it, the residual learns the whole action (RL from scratch).

    :param action_dim: dimension of the action
    :param name: name used in logs
    """

    def __init__(self, action_dim: int = 1, name: str = "zero") -> None:
        if action_dim < 1:
            raise ValueError(f"ZeroExpert: action_dim={action_dim} is invalid; must be >= 1")
        self.action_dim = int(action_dim)
        self.name = name

    def act(self, obs: ObsBatch) -> np.ndarray:
        return np.zeros((batch_size(obs), self.action_dim), dtype=np.float32)

    def __repr__(self) -> str:
        return f"ZeroExpert(action_dim={self.action_dim}, name={self.name!r})"


class ConstantExpert:
    """Always outputs the same action.

    The paper's pool uses constant acceleration (+0.1 m/s²) and constant deceleration (−0.1 m/s²):
    see :meth:`acceleration` and :meth:`deceleration`.

    :param value: the constant action (a scalar for 1-d actions, or a vector)
    :param name: name used in logs; default ``const(<value>)``
    """

    def __init__(self, value: float | Sequence[float] | np.ndarray, name: str | None = None) -> None:
        arr = np.atleast_1d(np.asarray(value, dtype=np.float32))
        if arr.ndim != 1 or not np.all(np.isfinite(arr)):
            raise ValueError(f"ConstantExpert: value={value!r} is invalid; must be a finite scalar or 1-d vector")
        self.value = arr
        self.name = name if name is not None else f"const({','.join(f'{v:g}' for v in arr)})"

    @classmethod
    def acceleration(cls, value: float = 0.1, name: str = "const_acc") -> ConstantExpert:
        """The paper's constant-acceleration expert (+0.1 m/s² by default).

        :param value: acceleration in m/s², must be > 0
        :param name: name used in logs
        """
        if not value > 0:
            raise ValueError(f"ConstantExpert.acceleration: value={value} is invalid; must be > 0")
        return cls(value, name=name)

    @classmethod
    def deceleration(cls, value: float = 0.1, name: str = "const_dec") -> ConstantExpert:
        """The paper's constant-deceleration expert (−0.1 m/s² by default; give the magnitude).

        :param value: deceleration magnitude in m/s², must be > 0
        :param name: name used in logs
        """
        if not value > 0:
            raise ValueError(f"ConstantExpert.deceleration: value={value} is invalid; must be > 0 (a magnitude)")
        return cls(-value, name=name)

    def act(self, obs: ObsBatch) -> np.ndarray:
        return np.broadcast_to(self.value, (batch_size(obs), len(self.value))).copy()

    def __repr__(self) -> str:
        return f"ConstantExpert(value={self.value.tolist()}, name={self.name!r})"


class FunctionExpert:
    """Wrap a user function ``fn(obs) -> actions`` as an expert.

    :param name: name used in logs and error messages
    :param fn: vectorised function of the raw observation batch
    :param observation_check: optional ``check(space)`` raising ``ValueError`` for unusable spaces
    :param available_fn: optional ``available(obs) -> bool array`` for the expert mask
    """

    def __init__(
        self,
        name: str,
        fn: Callable[[ObsBatch], np.ndarray],
        observation_check: Callable[[spaces.Space], None] | None = None,
        available_fn: Callable[[ObsBatch], np.ndarray] | None = None,
    ) -> None:
        if not callable(fn):
            raise TypeError(f"FunctionExpert {name!r}: fn={fn!r} is not callable")
        self.name = name
        self.fn = fn
        self._observation_check = observation_check
        if available_fn is not None:
            self.available = available_fn

    def act(self, obs: ObsBatch) -> np.ndarray:
        return np.asarray(self.fn(obs), dtype=np.float32)

    def check_observation_space(self, space: spaces.Space) -> None:
        if self._observation_check is not None:
            self._observation_check(space)

    def __repr__(self) -> str:
        return f"FunctionExpert(name={self.name!r}, fn={getattr(self.fn, '__name__', self.fn)!r})"


def paper_generic_experts(action_dim: int = 1) -> list[Any]:
    """The task-independent part of the paper's pool: constant +0.1, constant −0.1 and zero.

    :param action_dim: dimension of the action
    """
    return [ConstantExpert.acceleration(), ConstantExpert.deceleration(), ZeroExpert(action_dim)]


def require_box_observation(name: str, space: spaces.Space, min_dim: int) -> None:
    """Helper for ``check_observation_space``: refuse anything but a flat Box with at least ``min_dim`` entries.

    :param name: expert name, for the message
    :param space: the observation space to check
    :param min_dim: minimum number of entries needed
    """
    if not isinstance(space, spaces.Box) or len(space.shape) != 1 or space.shape[0] < min_dim:
        raise ValueError(
            f"expert {name!r} cannot read observation space {space}; needs a flat Box with at least {min_dim} entries"
        )
