"""``ExpertMixer``: the MRMEL action arithmetic, apart from any VecEnv.

It evaluates the experts on a raw observation batch, builds what the policy observes (the raw
observation, plus nominal actions and an expert mask when asked) and turns the policy's flat action
``[residual | expert part]`` into the action applied to the task. :class:`~mrmel_sb3.MRMELVecEnv` is a
VecEnv wrapper around one mixer; :class:`MRMELController` pairs one with a trained model so a policy can
drive a simulator that is not a VecEnv (evaluation, deployment).
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from gymnasium import spaces

from mrmel_sb3.experts import HAND_OVER, Expert, batch_size, hands_over
from mrmel_sb3.policies import MASK_KEY, NOMINAL_KEY
from mrmel_sb3.registry import ExpertSpec, make_experts
from mrmel_sb3.spaces import GATINGS, Gating, MRMELActionSpace, _fmt

OBS_KEY = "observation"


@dataclass
class MixedAction:
    """Result of :meth:`ExpertMixer.combine` for a batch.

    :param applied: action sent to the task, ``clip(nominal + residual)``, shape ``(n, d)``; NaN in the rows
        whose chosen expert hands the step over to the task's own controller (see :func:`~mrmel_sb3.experts.hands_over`)
    :param expert: chosen (hard) or heaviest (soft) expert per row, shape ``(n,)``
    :param weights: one-hot (hard) or gate weights (soft), shape ``(n, K)``
    :param nominal: nominal action that was used per row (the chosen one, or the gated mix), shape ``(n, d)``
    :param residual: residual applied after clipping to the residual bounds, shape ``(n, d)`` (0 where the
        step was handed over)
    """

    applied: np.ndarray
    expert: np.ndarray
    weights: np.ndarray
    nominal: np.ndarray
    residual: np.ndarray


class ExpertMixer:
    """Experts + bounds + gating: observation augmentation and action mixing.

    :param experts: the pool of experts, K >= 1, unique names; each an expert object or a spec that
        :mod:`mrmel_sb3.registry` builds (``"zero"``, ``{"name": "const_acc", "value": 0.2}``,
        ``"package.module:Class"``)
    :param inner_action_space: the task's action space (a 1-d Box with finite bounds)
    :param inner_observation_space: the task's observation space (checked by each expert)
    :param residual_bounds: ``None`` (±half the inner range), a float ``b`` (±b) or ``(low, high)``
    :param gating: ``"hard"`` or ``"soft"`` (soft always appends the nominal actions)
    :param append_nominal_actions: add every expert's nominal action to the observation
    :param append_expert_mask: add the experts' availability bits to the observation
    :param check_finite: refuse NaN/inf nominal actions, naming the expert
    """

    def __init__(
        self,
        experts: Sequence[ExpertSpec],
        inner_action_space: spaces.Space,
        inner_observation_space: spaces.Space,
        residual_bounds: float | tuple[Any, Any] | None = None,
        gating: Gating = "hard",
        append_nominal_actions: bool = False,
        append_expert_mask: bool = False,
        check_finite: bool = True,
    ) -> None:
        if not isinstance(inner_action_space, spaces.Box) or len(inner_action_space.shape) != 1:
            raise ValueError(
                f"MRMELVecEnv: inner action space {inner_action_space} is not supported; need a 1-d "
                "gymnasium.spaces.Box"
            )
        if not (np.all(np.isfinite(inner_action_space.low)) and np.all(np.isfinite(inner_action_space.high))):
            raise ValueError(
                f"MRMELVecEnv: inner action space {inner_action_space} has infinite bounds; finite bounds are needed "
                "to clip"
            )
        try:
            built = make_experts(experts, action_dim=int(inner_action_space.shape[0]))
        except ValueError as err:
            raise ValueError(f"MRMELVecEnv: {err}") from None
        if not built:
            raise ValueError("MRMELVecEnv: experts=[] is empty; give at least one expert (e.g. ZeroExpert())")
        names = [e.name for e in built]
        duplicates = sorted({n for n in names if names.count(n) > 1})
        if duplicates:
            raise ValueError(f"MRMELVecEnv: expert names {duplicates} appear twice; names must be unique")
        if gating not in GATINGS:
            raise ValueError(f"MRMELVecEnv: gating={gating!r} is invalid; allowed: {GATINGS}")
        #: per expert, whether choosing it hands the step to the task's own controller (a NaN action)
        self.hands_over = np.array([hands_over(e) for e in built], dtype=bool)
        self.expert_names: tuple[str, ...] = tuple(names)
        if self.hands_over.any() and gating != "hard":
            raise ValueError(
                f"MRMELVecEnv: experts {self.handing_over} hand the step over to the task's own controller, which "
                f"gating={gating!r} cannot weigh into a mixed action; use gating='hard'"
            )
        for expert in built:
            check = getattr(expert, "check_observation_space", None)
            if check is not None:
                check(inner_observation_space)
        ignored = [e.name for e in built if callable(getattr(e, "available", None))]
        if ignored and not append_expert_mask:
            # Without the mask the policy cannot see availability: an unavailable expert can be chosen.
            warnings.warn(
                f"MRMELVecEnv: experts {ignored} define available() but append_expert_mask=False, so their "
                "availability is ignored; pass append_expert_mask=True to mask unavailable experts",
                UserWarning,
                stacklevel=3,
            )

        self.experts: list[Expert] = built
        self.n_experts = len(experts)
        self.action_dim = int(inner_action_space.shape[0])
        self.inner_low = inner_action_space.low.astype(np.float32)
        self.inner_high = inner_action_space.high.astype(np.float32)
        self.gating: Gating = gating
        self.residual_low, self.residual_high = self._residual_bounds(residual_bounds)
        self.append_nominal_actions = append_nominal_actions or gating == "soft"
        self.append_expert_mask = append_expert_mask
        self.check_finite = check_finite
        self.inner_observation_space = inner_observation_space
        # With soft gating the head of the action is the final action, bounded like the inner one.
        head_low, head_high = (
            (self.inner_low, self.inner_high) if gating == "soft" else (self.residual_low, self.residual_high)
        )
        self.action_space = MRMELActionSpace(head_low, head_high, self.n_experts, self.expert_names, gating)
        self.observation_space = self._observation_space(inner_observation_space)
        self._warned_expert_part = False

    @property
    def handing_over(self) -> list[str]:
        """Names of the experts that hand the step over to the task's own controller."""
        return [n for n, h in zip(self.expert_names, self.hands_over) if h]

    @property
    def augments(self) -> bool:
        """Whether the policy's observation differs from the raw one (a Dict with extra keys)."""
        return self.append_nominal_actions or self.append_expert_mask

    # Construction helpers ---------------------------------------------------------------------------
    def _residual_bounds(self, bounds: float | tuple[Any, Any] | None) -> tuple[np.ndarray, np.ndarray]:
        d = self.action_dim
        if bounds is None:
            half = (self.inner_high - self.inner_low) / 2.0
            return -half, half.copy()
        if isinstance(bounds, str):
            raise ValueError(f"MRMELVecEnv: residual_bounds={bounds!r} is invalid; use None, a float, or (low, high)")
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
                f"MRMELVecEnv: residual_bounds low={_fmt(low)} high={_fmt(high)} are invalid; need finite low < high"
            )
        return low, high

    def _observation_space(self, inner: spaces.Space) -> spaces.Space:
        if not self.augments:
            return inner
        extra: list[tuple[str, spaces.Space]] = []
        if self.append_nominal_actions:
            shape = (self.n_experts * self.action_dim,)
            extra.append((NOMINAL_KEY, spaces.Box(-np.inf, np.inf, shape=shape, dtype=np.float32)))
        if self.append_expert_mask:
            extra.append((MASK_KEY, spaces.Box(0.0, 1.0, shape=(self.n_experts,), dtype=np.float32)))
        if isinstance(inner, spaces.Dict):
            clash = sorted({k for k, _ in extra} & set(inner.spaces))
            if clash:
                raise ValueError(f"MRMELVecEnv: the inner observation already has keys {clash}; they are reserved")
            return spaces.Dict([*inner.spaces.items(), *extra])
        return spaces.Dict([(OBS_KEY, inner), *extra])

    # Experts and observations -----------------------------------------------------------------------
    def evaluate(self, obs: Any, active: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """All experts on a raw observation batch.

        :param obs: raw observation batch (array or dict of arrays)
        :param active: boolean mask of the rows the experts are asked about (``None``: all); the other rows
            get nominal 0 and every expert available. Many-agent envs with mostly empty slots pass their
            active slots here: the experts then cost what the vehicles cost, not what the slots do
        :return: nominal actions ``(n, K, d)`` and availability ``(n, K)`` (all True without masks)
        """
        n = batch_size(obs)
        if active is not None and not active.all():
            rows = np.flatnonzero(active)
            nominal = np.zeros((n, self.n_experts, self.action_dim), dtype=np.float32)
            available = np.ones((n, self.n_experts), dtype=bool)
            if len(rows):
                sub = {k: v[rows] for k, v in obs.items()} if isinstance(obs, dict) else np.asarray(obs)[rows]
                nominal[rows], available[rows] = self.evaluate(sub)
            return nominal, available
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

    def augment(self, obs: Any, nominal: np.ndarray, available: np.ndarray) -> Any:
        """What the policy observes: the raw observation, plus the appended keys when asked.

        :param obs: raw observation batch
        :param nominal: output of :meth:`evaluate`
        :param available: output of :meth:`evaluate`
        """
        if not self.augments:
            return obs
        out = dict(obs) if isinstance(obs, dict) else {OBS_KEY: obs}
        if self.append_nominal_actions:
            out[NOMINAL_KEY] = nominal.reshape(len(nominal), -1)
        if self.append_expert_mask:
            out[MASK_KEY] = available.astype(np.float32)
        return out

    # Actions ----------------------------------------------------------------------------------------
    def _check_expert_part(self, tail: np.ndarray) -> None:
        """Warn once when the expert part is not what an MRMEL policy emits (one-hot, or gate weights).

        The wrapper cannot see the policy, but it sees every action: a plain Gaussian policy
        (``PPO("MlpPolicy")``, ``SAC``) over this Box emits a continuous expert part, trained as if it
        mattered while only its argmax does. An MRMEL policy's one-hot is exact, so this never fires for it.
        """
        if self.gating == "hard":
            valid = np.all((tail == 0.0) | (tail == 1.0), axis=1) & (tail.sum(axis=1) == 1.0)
            expected = "a one-hot"
        else:
            valid = np.all(tail >= 0.0, axis=1) & (np.abs(tail.sum(axis=1) - 1.0) < 1e-3)
            expected = "gate weights summing to 1"
        if valid.all():
            return
        self._warned_expert_part = True
        row = tail[int(np.flatnonzero(~valid)[0])]
        warnings.warn(
            f"MRMELVecEnv: the expert part of an action is {_fmt(row)}, not {expected}: the policy is probably "
            "not mrmel_sb3.MRMELPolicy. A plain Gaussian policy (PPO('MlpPolicy'), SAC, ...) trains the expert "
            "part as a continuous action while only its argmax is used; use MRMELPolicy (or MRMELLstmPolicy)",
            UserWarning,
            stacklevel=2,
        )

    def combine(
        self, actions: np.ndarray | dict[str, np.ndarray], nominal: np.ndarray, residual_scale: float = 1.0
    ) -> MixedAction:
        """Turn the policy's actions into the applied actions.

        Hard gating: ``clip(nominal_k + clip(residual, residual bounds), inner bounds)`` with k the argmax
        of the one-hot. Soft gating: the head is the final action sampled around ``Σ w_k nominal_k``; the
        residual is recovered as ``head − Σ w_k nominal_k`` and clipped the same way.

        :param actions: flat ``(n, d + K)`` actions or a ``{"residual", "expert"}`` dict
        :param nominal: nominal actions ``(n, K, d)`` from :meth:`evaluate` on the same observation
        :param residual_scale: factor on the (clipped) residual; ``0`` applies the chosen nominal alone (an
            ablation: what the gate achieves without the residual)
        """
        if isinstance(actions, dict):
            actions = self.action_space.from_dict(actions)
        n = len(nominal)
        actions = np.asarray(actions, dtype=np.float32).reshape(n, -1)
        if actions.shape[1] != self.action_space.shape[0]:
            raise ValueError(
                f"MRMELVecEnv: actions of shape {actions.shape} are invalid; expected ({n}, "
                f"{self.action_space.shape[0]})"
            )
        if not np.all(np.isfinite(actions)):
            bad = np.flatnonzero(~np.isfinite(actions).all(axis=1))
            raise ValueError(
                f"MRMELVecEnv: actions contain NaN/inf for envs {bad.tolist()[:10]}; actions must be finite"
            )
        head = actions[:, self.action_space.residual_slice]
        tail = actions[:, self.action_space.expert_slice]
        if not self._warned_expert_part:
            self._check_expert_part(tail)
        rows = np.arange(n)
        if self.gating == "hard":
            expert = tail.argmax(axis=1)
            weights = np.zeros_like(tail)
            weights[rows, expert] = 1.0
            used = nominal[rows, expert]
            residual = np.clip(head, self.residual_low, self.residual_high)
        else:
            weights = tail / np.clip(tail.sum(axis=1, keepdims=True), 1e-8, None)
            expert = weights.argmax(axis=1)
            used = np.einsum("nk,nkd->nd", weights, nominal)
            residual = np.clip(head - used, self.residual_low, self.residual_high)
        if residual_scale != 1.0:
            residual = (residual * residual_scale).astype(np.float32)
        applied = np.clip(used + residual, self.inner_low, self.inner_high)
        if self.hands_over.any():
            released = self.hands_over[expert]
            applied[released] = HAND_OVER  # the task's own controller acts, without a residual
            residual[released] = 0.0
        return MixedAction(applied=applied, expert=expert, weights=weights, nominal=used, residual=residual)


class MRMELController:
    """A trained MRMEL model as a plain controller ``raw observation batch -> applied actions``.

    For simulators that are not a VecEnv (evaluation loops, deployment). It applies the same mixing as
    :class:`~mrmel_sb3.MRMELVecEnv` with the same experts, bounds and gating.

    :param model: a trained SB3 model (``PPO``/``A2C``) with an ``MRMELPolicy``
    :param mixer: the mixer the model was trained with (same experts in the same order)
    :param deterministic: mean residual and most likely expert (``True``) or sampled actions
    :param vec_normalize: the ``VecNormalize`` the model was trained under, if it normalised observations
    :param active_index: index of the active flag in a flat observation, so that :meth:`expert_shares`
        counts agent rows only; ``None``: every row is an agent
    :param residual_scale: factor on the residual (``0``: the chosen nominal alone, an ablation of the
        residual; see :meth:`ExpertMixer.combine`)
    """

    def __init__(
        self,
        model: Any,
        mixer: ExpertMixer,
        deterministic: bool = True,
        vec_normalize: Any = None,
        active_index: int | None = None,
        residual_scale: float = 1.0,
    ) -> None:
        if model.action_space != mixer.action_space:
            raise ValueError(
                f"MRMELController: the model's action space {model.action_space} does not match the mixer's "
                f"{mixer.action_space}; use the experts (and gating) the model was trained with"
            )
        if not (np.isfinite(residual_scale) and residual_scale >= 0):
            raise ValueError(f"MRMELController: residual_scale={residual_scale!r} is invalid; must be finite and >= 0")
        self.model = model
        self.mixer = mixer
        self.deterministic = deterministic
        self.residual_scale = float(residual_scale)
        self.vec_normalize = vec_normalize
        self.active_index = active_index
        self.last: MixedAction | None = None
        #: summed expert weights over the agent rows seen so far (one-hots for hard gating)
        self.usage = np.zeros(mixer.n_experts, dtype=np.float64)

    def __call__(self, obs: Any) -> np.ndarray:
        """Applied actions for a raw observation batch, shape ``(n, d)``.

        :param obs: raw observation batch of the task
        """
        nominal, available = self.mixer.evaluate(obs)
        policy_obs = self.mixer.augment(obs, nominal, available)
        if self.vec_normalize is not None:
            policy_obs = self.vec_normalize.normalize_obs(policy_obs)
        actions, _ = self.model.predict(policy_obs, deterministic=self.deterministic)
        self.last = self.mixer.combine(actions, nominal, self.residual_scale)
        active = None if self.active_index is None else np.asarray(obs)[:, self.active_index] > 0.5
        self.usage += (self.last.weights if active is None else self.last.weights[active]).sum(axis=0)
        return self.last.applied

    @property
    def hands_over(self) -> bool:
        """Whether some expert of the pool hands steps over to the task (its actions may then hold NaN)."""
        return bool(self.mixer.hands_over.any())

    def expert_shares(self) -> dict[str, float]:
        """Share of each expert over the agent rows seen so far (the active rows, given ``active_index``).

        :return: ``{expert name: share}`` (all 0 before any agent row)
        """
        total = float(self.usage.sum())
        return {name: (float(u) / total if total else 0.0) for name, u in zip(self.mixer.expert_names, self.usage)}
