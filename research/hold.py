"""``ExpertHold``: keep a chosen expert for ``k`` steps (temporally extended expert choice).

A gate re-drawn at every step mixes experts at the step rate, so exploring "another expert" mostly
means noise: a constant −0.1 m/s² chosen for one 0.5 s step changes nothing measurable. Holding the
choice for ``k`` steps makes each exploratory choice a behaviour with a visible effect.

The hold stays a valid PPO policy: on held steps the expert mask offered to the policy is the one-hot
of the held expert, so the policy's categorical is deterministic there (log-probability 0, entropy 0)
and the gate gets gradient only from the steps where it chose. The held expert is part of what the
policy observes (the mask), so its critic can tell a held step from a free one.
"""

from __future__ import annotations

import numpy as np

__all__ = ["ExpertHold"]


class ExpertHold:
    """Per-env hold state: which expert is held and for how many more steps.

    :param n_envs: number of envs (rows) it tracks
    :param n_experts: number of experts K
    :param steps: hold length ``k`` >= 1 (``1``: choose at every step, the paper)
    """

    def __init__(self, n_envs: int, n_experts: int, steps: int) -> None:
        if not isinstance(steps, int | np.integer) or isinstance(steps, bool) or steps < 1:
            raise ValueError(f"hold_steps={steps!r} is invalid; must be an integer >= 1 (1: no hold)")
        self.n_envs, self.n_experts, self.steps = int(n_envs), int(n_experts), int(steps)
        #: expert held by each env (meaningful where ``left > 0``)
        self.held = np.zeros(self.n_envs, dtype=np.int64)
        #: steps each env still has to keep its expert (0: the policy chooses)
        self.left = np.zeros(self.n_envs, dtype=np.int64)

    def mask(self, available: np.ndarray) -> np.ndarray:
        """The availability offered to the policy: the held expert alone on held rows.

        :param available: the experts' own availability, shape ``(n_envs, K)``
        :return: a new boolean array of the same shape
        """
        out = np.array(available, dtype=bool, copy=True)
        # a held expert that became unavailable ends its hold: the policy chooses among the available ones
        lost = (self.left > 0) & ~out[np.arange(self.n_envs), self.held]
        self.left[lost] = 0
        rows = np.flatnonzero(self.left > 0)
        if len(rows):
            out[rows] = False
            out[rows, self.held[rows]] = True
        return out

    def update(self, expert: np.ndarray, active: np.ndarray | None = None) -> None:
        """Record the experts used at this step.

        :param expert: the expert each env used, shape ``(n_envs,)``
        :param active: rows with an agent (``None``: all); an inactive row holds nothing
        """
        holding = self.left > 0
        self.left[holding] -= 1
        choosing = ~holding
        self.held[choosing] = np.asarray(expert)[choosing]
        self.left[choosing] = self.steps - 1
        if active is not None:
            self.left[~np.asarray(active, dtype=bool)] = 0

    def release(self, rows: np.ndarray) -> None:
        """Let these rows choose at their next step (their episode ended, or a new agent took the slot).

        :param rows: env indices
        """
        self.left[np.asarray(rows, dtype=np.int64)] = 0

    def reset(self) -> None:
        """Release every row."""
        self.left[:] = 0
