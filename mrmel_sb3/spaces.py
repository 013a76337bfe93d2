"""The MRMEL hybrid action space: a continuous residual plus a choice among K experts.

SB3's on-policy algorithms accept only Box / Discrete / MultiDiscrete / MultiBinary action spaces, so
the structured action ``Dict(residual=Box(d), expert=Discrete(K))`` is carried as a flat float32 Box
laid out as ``[residual (d) | one-hot expert (K)]``. Being a ``Box`` subclass, it passes SB3's checks
and is pickled into saved models, so :class:`~mrmel_sb3.MRMELPolicy` reads ``d`` and ``K`` from it and
``PPO.load`` rebuilds it.

With soft gating the tail holds the gate's softmax weights instead of a one-hot and the head holds the
final action (see :mod:`mrmel_sb3.distributions`); the layout and bounds are the same.
"""

from __future__ import annotations

from typing import Any, Literal

import numpy as np
from gymnasium import spaces

Gating = Literal["hard", "soft"]


def _fmt(values: np.ndarray) -> str:
    """Bounds for messages, without float32 noise (0.2, not 0.20000000298023224)."""
    return "[" + ", ".join(f"{float(v):g}" for v in np.atleast_1d(values)) + "]"


GATINGS: tuple[str, ...] = ("hard", "soft")


class MRMELActionSpace(spaces.Box):
    """Flat float32 Box ``[residual | expert part]`` that knows its layout.

    :param residual_low: lower bounds of the residual (shape ``(d,)``); with soft gating, of the final action
    :param residual_high: upper bounds of the residual (shape ``(d,)``)
    :param n_experts: number of experts K (>= 1)
    :param expert_names: optional names of the experts (for logs and dict conversions)
    :param gating: ``"hard"`` (one-hot choice, the paper) or ``"soft"`` (softmax weights)
    :param seed: optional seed of the space's sampler
    """

    def __init__(
        self,
        residual_low: np.ndarray | float,
        residual_high: np.ndarray | float,
        n_experts: int,
        expert_names: tuple[str, ...] | list[str] | None = None,
        gating: Gating = "hard",
        seed: int | None = None,
    ) -> None:
        low = np.atleast_1d(np.asarray(residual_low, dtype=np.float32))
        high = np.atleast_1d(np.asarray(residual_high, dtype=np.float32))
        if low.ndim != 1 or low.shape != high.shape:
            raise ValueError(
                f"MRMELActionSpace: residual bounds of shapes {low.shape} and {high.shape} are invalid; "
                "need two 1-d arrays of the same length"
            )
        if not (np.all(np.isfinite(low)) and np.all(np.isfinite(high)) and np.all(low < high)):
            raise ValueError(
                f"MRMELActionSpace: residual bounds low={_fmt(low)} high={_fmt(high)} are invalid; "
                "need finite values with low < high"
            )
        if int(n_experts) < 1:
            raise ValueError(f"MRMELActionSpace: n_experts={n_experts} is invalid; must be >= 1")
        if gating not in GATINGS:
            raise ValueError(f"MRMELActionSpace: gating={gating!r} is invalid; allowed: {GATINGS}")
        n_experts = int(n_experts)
        names = tuple(expert_names) if expert_names is not None else tuple(f"expert_{k}" for k in range(n_experts))
        if len(names) != n_experts:
            raise ValueError(
                f"MRMELActionSpace: {len(names)} expert names for n_experts={n_experts}; need one name per expert"
            )
        self.residual_dim = len(low)
        self.n_experts = n_experts
        self.expert_names = names
        self.gating: Gating = gating
        super().__init__(
            low=np.concatenate([low, np.zeros(n_experts, dtype=np.float32)]),
            high=np.concatenate([high, np.ones(n_experts, dtype=np.float32)]),
            dtype=np.float32,
            seed=seed,
        )

    # Layout -----------------------------------------------------------------------------------------
    @property
    def residual_slice(self) -> slice:
        """Slice of the residual (or, with soft gating, of the final action) in the flat action."""
        return slice(0, self.residual_dim)

    @property
    def expert_slice(self) -> slice:
        """Slice of the one-hot (or soft weights) in the flat action."""
        return slice(self.residual_dim, self.residual_dim + self.n_experts)

    @property
    def residual_space(self) -> spaces.Box:
        """The residual part alone, as a Box."""
        return spaces.Box(self.low[self.residual_slice], self.high[self.residual_slice], dtype=np.float32)

    @property
    def dict_space(self) -> spaces.Dict:
        """The structured equivalent ``Dict(residual=Box(d), expert=Discrete(K))``."""
        # Build from a list of pairs: a plain mapping would be re-sorted by key.
        return spaces.Dict([("residual", self.residual_space), ("expert", spaces.Discrete(self.n_experts))])

    # Conversions ------------------------------------------------------------------------------------
    def expert_index(self, actions: np.ndarray) -> np.ndarray:
        """Chosen expert per row (argmax of the expert part; for soft gating the heaviest expert).

        :param actions: flat actions, shape ``(n, d + K)`` or ``(d + K,)``
        :return: int64 indices, shape ``(n,)`` (or a scalar array for a single action)
        """
        actions = np.asarray(actions)
        return np.argmax(actions[..., self.expert_slice], axis=-1)

    def to_dict(self, actions: np.ndarray) -> dict[str, np.ndarray]:
        """Flat action(s) to ``{"residual": (..., d) float32, "expert": (...) int64}``.

        :param actions: flat actions, shape ``(n, d + K)`` or ``(d + K,)``
        """
        actions = np.asarray(actions, dtype=np.float32)
        if actions.shape[-1] != self.shape[0]:
            raise ValueError(
                f"MRMELActionSpace.to_dict: action of shape {actions.shape} is invalid; last dim must be "
                f"{self.shape[0]}"
            )
        return {"residual": actions[..., self.residual_slice].copy(), "expert": self.expert_index(actions)}

    def from_dict(self, action: dict[str, Any]) -> np.ndarray:
        """``{"residual", "expert"}`` (single or batched) to flat action(s) ``[residual | one_hot(expert)]``.

        :param action: mapping with ``residual`` (shape ``(..., d)``) and ``expert`` (int or int array)
        """
        if set(action) != {"residual", "expert"}:
            raise ValueError(
                f"MRMELActionSpace.from_dict: keys {sorted(action)} are invalid; need exactly ['expert', 'residual']"
            )
        residual = np.asarray(action["residual"], dtype=np.float32)
        expert = np.asarray(action["expert"])
        if residual.shape[-1:] != (self.residual_dim,):
            raise ValueError(
                f"MRMELActionSpace.from_dict: residual of shape {residual.shape} is invalid; "
                f"last dim must be {self.residual_dim}"
            )
        if expert.shape != residual.shape[:-1] or not np.issubdtype(expert.dtype, np.integer):
            raise ValueError(
                f"MRMELActionSpace.from_dict: expert={expert.tolist()} is invalid; need integer(s) "
                f"of shape {residual.shape[:-1]}"
            )
        if np.any(expert < 0) or np.any(expert >= self.n_experts):
            raise ValueError(
                f"MRMELActionSpace.from_dict: expert={expert.tolist()} is out of range; allowed 0..{self.n_experts - 1}"
            )
        one_hot = np.eye(self.n_experts, dtype=np.float32)[expert]
        return np.concatenate([residual, one_hot], axis=-1)

    # gymnasium.Space API ----------------------------------------------------------------------------
    def sample(self, mask: Any = None, probability: Any = None) -> np.ndarray:
        """A valid random action: uniform residual and a uniform expert (one-hot, or uniform weights)."""
        residual = self.residual_space.sample()
        expert = int(self.np_random.integers(self.n_experts))
        if self.gating == "soft":
            weights = self.np_random.dirichlet(np.ones(self.n_experts)).astype(np.float32)
            return np.concatenate([residual, weights])
        return self.from_dict({"residual": residual, "expert": np.int64(expert)})

    def contains(self, x: Any) -> bool:
        if not super().contains(x):
            return False
        tail = np.asarray(x, dtype=np.float32)[self.expert_slice]
        if self.gating == "soft":
            return bool(np.isclose(tail.sum(), 1.0, atol=1e-4))
        return bool(np.all((tail == 0.0) | (tail == 1.0)) and tail.sum() == 1.0)

    def __repr__(self) -> str:
        return (
            f"MRMELActionSpace(residual_dim={self.residual_dim}, n_experts={self.n_experts}, "
            f"gating={self.gating!r}, experts={list(self.expert_names)})"
        )

    def __eq__(self, other: object, /) -> bool:
        return (
            isinstance(other, MRMELActionSpace)
            and super().__eq__(other)
            and self.n_experts == other.n_experts
            and self.gating == other.gating
            # Same experts in the same order: a saved expert index must drive the same expert.
            and tuple(self.expert_names) == tuple(other.expert_names)
        )

    __hash__ = None  # type: ignore[assignment]
