"""``MRMELVecEnv``: the expert-mixing VecEnv wrapper.

For every env it takes the chosen expert's nominal action (all experts evaluated at once, vectorised in
numpy, on the *raw* observation of the inner VecEnv), adds the residual, clips to the inner action
bounds and steps the inner VecEnv. Put it directly on the raw env and any ``VecNormalize`` outside it:
experts then see physical observations while the policy sees normalised ones. An SB3 wrapper that changes
observations (``VecNormalize`` with ``norm_obs=True``, ``VecFrameStack``, ``VecTransposeImage``,
``VecExtractDictObs``) inside it is refused at construction.

Observation it exposes:

- the inner observation unchanged, when nothing is appended;
- otherwise a ``Dict`` with the inner observation under ``"observation"`` (or the inner Dict's own keys),
  plus ``"nominal_actions"`` (K×d, raw) and/or ``"expert_mask"`` (K bits). Keep those two out of
  normalisation: ``VecNormalize(env, norm_obs_keys=["observation"])``. Soft gating appends the nominal
  actions always, since the policy centres its Gaussian on them.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from gymnasium import spaces
from stable_baselines3.common.vec_env import (
    VecEnv,
    VecEnvWrapper,
    VecExtractDictObs,
    VecFrameStack,
    VecNormalize,
    VecTransposeImage,
)
from stable_baselines3.common.vec_env.base_vec_env import VecEnvObs, VecEnvStepReturn

from mrmel_sb3.experts import ACCEPTS_HANDOVER, Expert
from mrmel_sb3.mixer import OBS_KEY, ExpertMixer
from mrmel_sb3.registry import ExpertSpec
from mrmel_sb3.spaces import Gating

__all__ = ["OBS_KEY", "ExpertUsageStats", "MRMELVecEnv", "find_mrmel_wrapper"]


class ExpertUsageStats:
    """Running sums over the steps since the last :meth:`reset`, for logging.

    :param expert_names: names of the K experts
    :param action_dim: action dimension d
    """

    def __init__(self, expert_names: Sequence[str], action_dim: int) -> None:
        self.expert_names = tuple(expert_names)
        self.action_dim = action_dim
        self.reset()

    def reset(self) -> None:
        """Start a new accumulation window (for example a new rollout)."""
        k = len(self.expert_names)
        self.weight = np.zeros(k, dtype=np.float64)  # number of uses (hard) or summed gate weights (soft)
        self.nominal_sum = np.zeros(k, dtype=np.float64)  # mean over action dims, summed over active envs
        self.residual_abs_sum = 0.0
        self.samples = 0

    def update(self, weights: np.ndarray, nominal: np.ndarray, residual: np.ndarray) -> None:
        """Add one step.

        :param weights: per-env expert weights (one-hot or gate weights) of active envs, shape ``(n, K)``
        :param nominal: nominal actions of active envs, shape ``(n, K, d)``
        :param residual: applied residuals of active envs, shape ``(n, d)``
        """
        self.weight += weights.sum(axis=0)
        self.nominal_sum += nominal.mean(axis=2).sum(axis=0)
        self.residual_abs_sum += float(np.abs(residual).mean(axis=1).sum())
        self.samples += len(weights)

    def summary(self) -> dict[str, float]:
        """Shares of use per expert, mean ``|residual|`` and mean nominal action per expert (empty if no step)."""
        if self.samples == 0:
            return {}
        out: dict[str, float] = {}
        for name, w, nom in zip(self.expert_names, self.weight, self.nominal_sum):
            out[f"expert_share/{name}"] = float(w / self.samples)
            out[f"nominal_mean/{name}"] = float(nom / self.samples)
        out["residual_abs_mean"] = self.residual_abs_sum / self.samples
        out["samples"] = float(self.samples)
        return out


#: SB3 wrappers that change what the observation is; the experts need the task's own observation
_OBSERVATION_WRAPPERS: dict[type[VecEnvWrapper], str] = {
    VecNormalize: "normalises the observations",
    VecFrameStack: "stacks the observations",
    VecTransposeImage: "transposes the observations",
    VecExtractDictObs: "replaces the observation by one of its keys",
}


def _refuse_observation_wrappers(venv: VecEnv) -> None:
    """Refuse an inner env whose observations an SB3 wrapper changed: the experts would read them silently.

    A :class:`VecNormalize` with ``norm_obs=False`` (rewards only) changes nothing the experts read.

    :param venv: the env :class:`MRMELVecEnv` is asked to wrap
    :raises ValueError: one line naming the wrapper and the fix
    """
    env: Any = venv
    while isinstance(env, VecEnvWrapper):
        for kind, change in _OBSERVATION_WRAPPERS.items():
            if isinstance(env, kind) and not (isinstance(env, VecNormalize) and not env.norm_obs):
                name = type(env).__name__
                raise ValueError(
                    f"MRMELVecEnv: the inner env is wrapped in {name}, which {change}, so the experts would read "
                    f"those instead of the task's; wrap {name} outside MRMELVecEnv: {name}(MRMELVecEnv(venv, experts))"
                )
        env = env.venv


class MRMELVecEnv(VecEnvWrapper):
    """Expert-mixing VecEnv wrapper: the agent's action is ``[residual | one-hot expert]``.

    :param venv: the inner VecEnv; its action space must be a 1-d ``Box`` with finite bounds
    :param experts: the pool of experts, K >= 1: expert objects (``name`` and vectorised ``act(obs)``)
        or specs built by :mod:`mrmel_sb3.registry` — ``"zero"``, ``"const_acc"``, ``"const_dec"``,
        ``"glosa"``, ``"idm"``, ``"package.module:Class"``, or ``{"name": ..., **kwargs}`` — so that
        rl-zoo3's ``vec_env_wrapper`` can name a pool in YAML. An expert with ``hands_over = True`` (e.g.
        the eco-driving ``"sumo"``) gives the step back to the task when chosen: the inner VecEnv then gets
        NaN for that env and must declare ``accepts_handover = True``
    :param residual_bounds: bounds of the residual. ``None``: ±(high − low)/2 of the inner action
        space, i.e. half its range either way; a float ``b``: ±b; or a pair ``(low, high)`` of scalars or
        d-vectors
    :param gating: ``"hard"`` (choose one expert, the paper) or ``"soft"`` (the action is the final action
        sampled around the gated mixture; see :class:`~mrmel_sb3.MRMELPolicy`)
    :param append_nominal_actions: add every expert's nominal action to the observation (``Dict``)
    :param append_expert_mask: add the experts' availability bits (from each expert's optional
        ``available(obs)``; always 1 otherwise) to the observation, for the policy's masking
    :param active_key: where the observation marks an env (slot) as active, for statistics only: an index
        into a flat Box observation, or ``(key, index)`` for a Dict one; ``None`` counts every env
    :param check_finite: check every nominal action for NaN/inf (cheap; names the expert)
    :param experts_on_active_only: with ``active_key``, ask the experts about the active envs only (the
        others get nominal 0): in a slot env with mostly empty slots the experts then cost what the agents
        cost. Leave ``False`` for experts that keep per-env state indexed by the batch row
    """

    def __init__(
        self,
        venv: VecEnv,
        experts: Sequence[ExpertSpec],
        residual_bounds: float | tuple[Any, Any] | None = None,
        gating: Gating = "hard",
        append_nominal_actions: bool = False,
        append_expert_mask: bool = False,
        active_key: int | tuple[str, int] | None = None,
        check_finite: bool = True,
        experts_on_active_only: bool = False,
    ) -> None:
        _refuse_observation_wrappers(venv)
        self.experts_on_active_only = bool(experts_on_active_only)
        self.mixer = ExpertMixer(
            experts,
            venv.action_space,
            venv.observation_space,
            residual_bounds=residual_bounds,
            gating=gating,
            append_nominal_actions=append_nominal_actions,
            append_expert_mask=append_expert_mask,
            check_finite=check_finite,
        )
        if self.mixer.hands_over.any() and not getattr(venv.unwrapped, ACCEPTS_HANDOVER, False):
            raise ValueError(
                f"MRMELVecEnv: experts {self.mixer.handing_over} hand the step over to the task's own controller (a "
                "NaN action), but "
                f"{type(venv.unwrapped).__name__} does not accept that; it must set {ACCEPTS_HANDOVER} = True"
            )
        super().__init__(venv, observation_space=self.mixer.observation_space, action_space=self.mixer.action_space)
        self.active_key = _check_active_key(active_key, venv.observation_space)
        self._raw_obs: Any = None
        self._nominal: np.ndarray | None = None  # (n_envs, K, d) for the current raw observation
        #: index of the expert each env used at the last step (argmax of the weights for soft gating)
        self.last_expert = np.full(self.num_envs, -1, dtype=np.int64)
        #: residual each env applied at the last step, shape (n_envs, d)
        self.last_residual = np.zeros((self.num_envs, self.mixer.action_dim), dtype=np.float32)
        #: final action each env sent to the inner env at the last step, shape (n_envs, d)
        self.last_applied_action = np.zeros((self.num_envs, self.mixer.action_dim), dtype=np.float32)
        self.stats = ExpertUsageStats(self.mixer.expert_names, self.mixer.action_dim)

    # Mixer settings, read-only views ----------------------------------------------------------------
    @property
    def experts(self) -> list[Expert]:
        """The pool of experts, in action order."""
        return self.mixer.experts

    @property
    def expert_names(self) -> tuple[str, ...]:
        """Names of the experts, in action order."""
        return self.mixer.expert_names

    @property
    def n_experts(self) -> int:
        """Number of experts K."""
        return self.mixer.n_experts

    @property
    def gating(self) -> Gating:
        """``"hard"`` or ``"soft"``."""
        return self.mixer.gating

    @property
    def residual_low(self) -> np.ndarray:
        """Lower residual bounds, shape ``(d,)``."""
        return self.mixer.residual_low

    @property
    def residual_high(self) -> np.ndarray:
        """Upper residual bounds, shape ``(d,)``."""
        return self.mixer.residual_high

    # Observations -----------------------------------------------------------------------------------
    def _observe(self, obs: Any) -> Any:
        self._raw_obs = obs
        # experts only see the active slots when asked to (stateless experts: the same answers, less work)
        active = self._active() if self.experts_on_active_only and self.active_key is not None else None
        self._nominal, available = self.mixer.evaluate(obs, active)
        return self.mixer.augment(obs, self._nominal, available)

    def _active(self) -> np.ndarray:
        if self.active_key is None:
            return np.ones(self.num_envs, dtype=bool)
        if isinstance(self.active_key, tuple):
            key, index = self.active_key
            return np.asarray(self._raw_obs[key])[:, index] > 0.5
        return np.asarray(self._raw_obs)[:, self.active_key] > 0.5

    # VecEnv API -------------------------------------------------------------------------------------
    def reset(self) -> VecEnvObs:
        for expert in self.mixer.experts:
            reset = getattr(expert, "reset", None)
            if reset is not None:
                reset(self.num_envs)
        return self._observe(self.venv.reset())

    def step_async(self, actions: np.ndarray | dict[str, np.ndarray]) -> None:
        if self._nominal is None:
            raise RuntimeError("MRMELVecEnv: step_async() called before reset()")
        mixed = self.mixer.combine(actions, self._nominal)
        self.last_expert = mixed.expert
        self.last_residual = mixed.residual
        self.last_applied_action = mixed.applied
        active = self._active()
        self.stats.update(mixed.weights[active], self._nominal[active], mixed.residual[active])
        self.venv.step_async(mixed.applied)

    def step_wait(self) -> VecEnvStepReturn:
        obs, rewards, dones, infos = self.venv.step_wait()
        finished = np.flatnonzero(dones)
        ended = []
        for i, info in enumerate(infos):
            info["mrmel_expert"] = int(self.last_expert[i])
            if self.mixer.augments and info.get("terminal_observation") is not None:
                ended.append(i)
        if ended:
            # SB3 bootstraps truncated episodes from these observations: give them the policy's format, with
            # the experts asked once for all of them (a slot env ends an episode in every empty slot each step)
            terminals = [infos[i]["terminal_observation"] for i in ended]
            if isinstance(terminals[0], dict):
                batch: Any = {k: np.stack([t[k] for t in terminals]) for k in terminals[0]}
            else:
                batch = np.stack(terminals)
            augmented = self.mixer.augment(batch, *self.mixer.evaluate(batch))
            for row, i in enumerate(ended):
                infos[i]["terminal_observation"] = {k: v[row] for k, v in augmented.items()}
        if len(finished):
            # The inner VecEnv auto-reset these envs: stateful experts start their episode afresh
            # before they see its first observation (in _observe below).
            for expert in self.mixer.experts:
                reset_envs = getattr(expert, "reset_envs", None)
                if reset_envs is not None:
                    reset_envs(finished)
        return self._observe(obs), rewards, dones, infos

    # Introspection ----------------------------------------------------------------------------------
    @property
    def nominal_actions(self) -> np.ndarray:
        """Every expert's nominal action for the current raw observation, shape ``(n_envs, K, d)``."""
        if self._nominal is None:
            raise RuntimeError("MRMELVecEnv: no observation yet; call reset() first")
        return self._nominal

    @property
    def raw_observation(self) -> Any:
        """The last raw observation of the inner VecEnv (what the experts saw)."""
        return self._raw_obs

    def expert_usage(self) -> dict[str, float]:
        """Statistics since the last :meth:`reset_expert_usage` (shares, mean ``|residual|``, mean nominals)."""
        return self.stats.summary()

    def reset_expert_usage(self) -> None:
        """Start a new statistics window."""
        self.stats.reset()


def _check_active_key(key: int | tuple[str, int] | None, space: spaces.Space) -> int | tuple[str, int] | None:
    """Refuse an ``active_key`` that cannot address the raw observation, naming it."""
    if key is None:
        return None
    if isinstance(key, tuple):
        if len(key) != 2 or not isinstance(space, spaces.Dict) or key[0] not in space.spaces:
            raise ValueError(
                f"MRMELVecEnv: active_key={key!r} is invalid for observation space {space}; "
                "use (dict_key, index) only with a Dict observation that has that key"
            )
        name, index = key
        box = space.spaces[name]
    else:
        if isinstance(space, spaces.Dict):
            raise ValueError(
                f"MRMELVecEnv: active_key={key!r} is invalid for a Dict observation; use (dict_key, index)"
            )
        index, box = key, space
    if not isinstance(box, spaces.Box) or len(box.shape) != 1 or not isinstance(index, int | np.integer):
        raise ValueError(f"MRMELVecEnv: active_key={key!r} is invalid; it must index a flat Box observation")
    if not -box.shape[0] <= index < box.shape[0]:
        raise ValueError(f"MRMELVecEnv: active_key={key!r} is out of range; the observation has {box.shape[0]} entries")
    return key


def find_mrmel_wrapper(env: VecEnv | None) -> MRMELVecEnv | None:
    """Walk a stack of VecEnv wrappers (VecNormalize, VecMonitor, ...) down to the MRMELVecEnv.

    :param env: outermost VecEnv
    :return: the wrapper, or ``None`` when there is none
    """
    while env is not None:
        if isinstance(env, MRMELVecEnv):
            return env
        env = getattr(env, "venv", None)
    return None
