"""``MRMELVecEnv``: the expert-mixing VecEnv wrapper.

For every env it takes the chosen expert's nominal action (all experts evaluated at once, vectorised in
numpy, on the *raw* observation of the inner VecEnv), adds the residual, clips to the inner action
bounds and steps the inner VecEnv. Put it directly on the raw env and any ``VecNormalize`` outside it:
experts then see physical observations while the policy sees normalised ones.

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
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper
from stable_baselines3.common.vec_env.base_vec_env import VecEnvObs, VecEnvStepReturn

from mrmel_sb3.experts import Expert
from mrmel_sb3.policies import MASK_KEY, NOMINAL_KEY
from mrmel_sb3.spaces import GATINGS, Gating, MRMELActionSpace

OBS_KEY = "observation"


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
        """Shares of use per expert, mean |residual| and mean nominal action per expert (empty if no step)."""
        if self.samples == 0:
            return {}
        out: dict[str, float] = {}
        for name, w, nom in zip(self.expert_names, self.weight, self.nominal_sum):
            out[f"expert_share/{name}"] = float(w / self.samples)
            out[f"nominal_mean/{name}"] = float(nom / self.samples)
        out["residual_abs_mean"] = self.residual_abs_sum / self.samples
        out["samples"] = float(self.samples)
        return out


class MRMELVecEnv(VecEnvWrapper):
    """Expert-mixing VecEnv wrapper: the agent's action is ``[residual | one-hot expert]``.

    :param venv: the inner VecEnv; its action space must be a 1-d ``Box``
    :param experts: the pool of experts (each with ``name`` and vectorised ``act(obs)``), K >= 1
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
    """

    def __init__(
        self,
        venv: VecEnv,
        experts: Sequence[Expert],
        residual_bounds: float | tuple[Any, Any] | None = None,
        gating: Gating = "hard",
        append_nominal_actions: bool = False,
        append_expert_mask: bool = False,
        active_key: int | tuple[str, int] | None = None,
        check_finite: bool = True,
    ) -> None:
        inner_action = venv.action_space
        if not isinstance(inner_action, spaces.Box) or len(inner_action.shape) != 1:
            raise ValueError(
                f"MRMELVecEnv: inner action space {inner_action} is not supported; need a 1-d gymnasium.spaces.Box"
            )
        if not (np.all(np.isfinite(inner_action.low)) and np.all(np.isfinite(inner_action.high))):
            raise ValueError(
                f"MRMELVecEnv: inner action space {inner_action} has infinite bounds; finite bounds are needed to clip"
            )
        experts = list(experts)
        if not experts:
            raise ValueError("MRMELVecEnv: experts=[] is empty; give at least one expert (e.g. ZeroExpert())")
        names = [getattr(e, "name", None) for e in experts]
        for expert, name in zip(experts, names):
            if not isinstance(name, str) or not callable(getattr(expert, "act", None)):
                raise ValueError(
                    f"MRMELVecEnv: expert {expert!r} is invalid; an expert needs a str `name` and `act(obs)`"
                )
        duplicates = sorted({n for n in names if names.count(n) > 1})
        if duplicates:
            raise ValueError(f"MRMELVecEnv: expert names {duplicates} appear twice; names must be unique")
        if gating not in GATINGS:
            raise ValueError(f"MRMELVecEnv: gating={gating!r} is invalid; allowed: {GATINGS}")
        for expert in experts:
            check = getattr(expert, "check_observation_space", None)
            if check is not None:
                check(venv.observation_space)

        self.experts = experts
        self.expert_names = tuple(names)  # type: ignore[arg-type]
        self.n_experts = len(experts)
        self.action_dim = int(inner_action.shape[0])
        self.inner_low = inner_action.low.astype(np.float32)
        self.inner_high = inner_action.high.astype(np.float32)
        self.gating: Gating = gating
        self.residual_low, self.residual_high = self._residual_bounds(residual_bounds)
        self.append_nominal_actions = append_nominal_actions or gating == "soft"
        self.append_expert_mask = append_expert_mask
        self.active_key = active_key
        self.check_finite = check_finite

        # With soft gating the head of the action is the final action, bounded like the inner one.
        head_low, head_high = (
            (self.inner_low, self.inner_high) if gating == "soft" else (self.residual_low, self.residual_high)
        )
        action_space = MRMELActionSpace(head_low, head_high, self.n_experts, self.expert_names, gating)
        observation_space = self._observation_space(venv.observation_space)
        super().__init__(venv, observation_space=observation_space, action_space=action_space)

        self._raw_obs: Any = None
        self._nominal: np.ndarray | None = None  # (n_envs, K, d) for the current raw observation
        self._available: np.ndarray | None = None  # (n_envs, K) bool
        self._actions: np.ndarray | None = None
        #: index of the expert each env used at the last step (argmax of the weights for soft gating)
        self.last_expert = np.full(self.num_envs, -1, dtype=np.int64)
        #: residual each env applied at the last step, shape (n_envs, d)
        self.last_residual = np.zeros((self.num_envs, self.action_dim), dtype=np.float32)
        #: final action each env sent to the inner env at the last step, shape (n_envs, d)
        self.last_applied_action = np.zeros((self.num_envs, self.action_dim), dtype=np.float32)
        self.stats = ExpertUsageStats(self.expert_names, self.action_dim)

    # Construction helpers ---------------------------------------------------------------------------
    def _residual_bounds(self, bounds: float | tuple[Any, Any] | None) -> tuple[np.ndarray, np.ndarray]:
        d = self.action_dim
        if bounds is None:
            half = (self.inner_high - self.inner_low) / 2.0
            return -half, half.copy()
        if np.isscalar(bounds):
            b = float(bounds)  # type: ignore[arg-type]
            if not (np.isfinite(b) and b > 0):
                raise ValueError(
                    f"MRMELVecEnv: residual_bounds={bounds!r} is invalid; a scalar bound must be finite and > 0"
                )
            return np.full(d, -b, dtype=np.float32), np.full(d, b, dtype=np.float32)
        try:
            low, high = bounds  # type: ignore[misc]
            low = np.broadcast_to(np.asarray(low, dtype=np.float32), (d,)).copy()
            high = np.broadcast_to(np.asarray(high, dtype=np.float32), (d,)).copy()
        except (TypeError, ValueError):
            raise ValueError(
                f"MRMELVecEnv: residual_bounds={bounds!r} is invalid; use None, a float, or (low, high) of scalars "
                f"or {d}-vectors"
            ) from None
        if not (np.all(np.isfinite(low)) and np.all(np.isfinite(high)) and np.all(low < high)):
            raise ValueError(
                f"MRMELVecEnv: residual_bounds low={low.tolist()} high={high.tolist()} are invalid; need finite low < high"
            )
        return low, high

    def _observation_space(self, inner: spaces.Space) -> spaces.Space:
        if not (self.append_nominal_actions or self.append_expert_mask):
            return inner
        extra: list[tuple[str, spaces.Space]] = []
        if self.append_nominal_actions:
            extra.append(
                (
                    NOMINAL_KEY,
                    spaces.Box(-np.inf, np.inf, shape=(self.n_experts * self.action_dim,), dtype=np.float32),
                )
            )
        if self.append_expert_mask:
            extra.append((MASK_KEY, spaces.Box(0.0, 1.0, shape=(self.n_experts,), dtype=np.float32)))
        if isinstance(inner, spaces.Dict):
            clash = sorted({k for k, _ in extra} & set(inner.spaces))
            if clash:
                raise ValueError(f"MRMELVecEnv: the inner observation already has keys {clash}; they are reserved")
            return spaces.Dict([*inner.spaces.items(), *extra])
        if OBS_KEY in {k for k, _ in extra}:
            raise ValueError(f"MRMELVecEnv: key {OBS_KEY!r} is reserved")
        return spaces.Dict([(OBS_KEY, inner), *extra])

    # Experts ----------------------------------------------------------------------------------------
    def _evaluate_experts(self, obs: Any) -> tuple[np.ndarray, np.ndarray]:
        """All experts on a raw observation batch: nominal ``(n, K, d)`` and availability ``(n, K)``."""
        n = len(obs) if not isinstance(obs, dict) else len(next(iter(obs.values())))
        nominal = np.empty((n, self.n_experts, self.action_dim), dtype=np.float32)
        available = np.ones((n, self.n_experts), dtype=bool)
        for k, expert in enumerate(self.experts):
            out = np.asarray(expert.act(obs), dtype=np.float32)
            if out.shape == (n,) and self.action_dim == 1:
                out = out[:, None]
            if out.shape != (n, self.action_dim):
                raise ValueError(
                    f"MRMELVecEnv: expert {expert.name!r} returned actions of shape {out.shape}; "
                    f"expected ({n}, {self.action_dim})"
                )
            if self.check_finite and not np.all(np.isfinite(out)):
                bad = np.flatnonzero(~np.isfinite(out).all(axis=1))
                raise ValueError(
                    f"MRMELVecEnv: expert {expert.name!r} returned NaN/inf actions for envs {bad.tolist()[:10]}"
                )
            nominal[:, k] = out
            avail_fn = getattr(expert, "available", None)
            if self.append_expert_mask and avail_fn is not None:
                mask = np.asarray(avail_fn(obs), dtype=bool)
                if mask.shape != (n,):
                    raise ValueError(
                        f"MRMELVecEnv: expert {expert.name!r}.available returned shape {mask.shape}; expected ({n},)"
                    )
                available[:, k] = mask
        return nominal, available

    def _augment(self, obs: Any, nominal: np.ndarray, available: np.ndarray) -> Any:
        if not isinstance(self.observation_space, spaces.Dict) or self.observation_space is self.venv.observation_space:
            return obs
        out = dict(obs) if isinstance(obs, dict) else {OBS_KEY: obs}
        if self.append_nominal_actions:
            out[NOMINAL_KEY] = nominal.reshape(len(nominal), -1)
        if self.append_expert_mask:
            out[MASK_KEY] = available.astype(np.float32)
        return out

    def _observe(self, obs: Any) -> Any:
        self._raw_obs = obs
        self._nominal, self._available = self._evaluate_experts(obs)
        return self._augment(obs, self._nominal, self._available)

    def _active(self) -> np.ndarray:
        if self.active_key is None:
            return np.ones(self.num_envs, dtype=bool)
        if isinstance(self.active_key, tuple):
            key, index = self.active_key
            return np.asarray(self._raw_obs[key])[:, index] > 0.5
        return np.asarray(self._raw_obs)[:, self.active_key] > 0.5

    # VecEnv API -------------------------------------------------------------------------------------
    def reset(self) -> VecEnvObs:
        for expert in self.experts:
            reset = getattr(expert, "reset", None)
            if reset is not None:
                reset(self.num_envs)
        return self._observe(self.venv.reset())

    def step_async(self, actions: np.ndarray | dict[str, np.ndarray]) -> None:
        if self._nominal is None:
            raise RuntimeError("MRMELVecEnv: step_async() called before reset()")
        space: MRMELActionSpace = self.action_space  # type: ignore[assignment]
        if isinstance(actions, dict):
            actions = space.from_dict(actions)
        actions = np.asarray(actions, dtype=np.float32).reshape(self.num_envs, -1)
        if actions.shape[1] != space.shape[0]:
            raise ValueError(
                f"MRMELVecEnv: actions of shape {actions.shape} are invalid; expected ({self.num_envs}, {space.shape[0]})"
            )
        if not np.all(np.isfinite(actions)):
            bad = np.flatnonzero(~np.isfinite(actions).all(axis=1))
            raise ValueError(
                f"MRMELVecEnv: actions contain NaN/inf for envs {bad.tolist()[:10]}; actions must be finite"
            )
        head = actions[:, space.residual_slice]
        tail = actions[:, space.expert_slice]
        rows = np.arange(self.num_envs)
        if self.gating == "hard":
            expert = tail.argmax(axis=1)
            weights = np.zeros_like(tail)
            weights[rows, expert] = 1.0
            nominal = self._nominal[rows, expert]
            residual = np.clip(head, self.residual_low, self.residual_high)
        else:
            # Soft: the head is the final action; the tail, the gate weights that centred it.
            weights = tail / np.clip(tail.sum(axis=1, keepdims=True), 1e-8, None)
            expert = weights.argmax(axis=1)
            nominal = np.einsum("nk,nkd->nd", weights, self._nominal)
            residual = np.clip(head - nominal, self.residual_low, self.residual_high)
        applied = np.clip(nominal + residual, self.inner_low, self.inner_high)
        self.last_expert = expert
        self.last_residual = residual
        self.last_applied_action = applied
        active = self._active()
        self.stats.update(weights[active], self._nominal[active], residual[active])
        self.venv.step_async(applied)

    def step_wait(self) -> VecEnvStepReturn:
        obs, rewards, dones, infos = self.venv.step_wait()
        for i, info in enumerate(infos):
            info["mrmel_expert"] = int(self.last_expert[i])
            terminal = info.get("terminal_observation")
            if terminal is not None and self.observation_space is not self.venv.observation_space:
                batch = {k: v[None] for k, v in terminal.items()} if isinstance(terminal, dict) else terminal[None]
                nominal, available = self._evaluate_experts(batch)
                augmented = self._augment(batch, nominal, available)
                info["terminal_observation"] = {k: v[0] for k, v in augmented.items()}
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
        """Statistics since the last :meth:`reset_expert_usage` (shares, mean |residual|, mean nominals)."""
        return self.stats.summary()

    def reset_expert_usage(self) -> None:
        """Start a new statistics window."""
        self.stats.reset()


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
