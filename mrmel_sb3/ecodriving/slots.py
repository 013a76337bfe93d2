"""Slot allocation: which AV the policy drives in which env slot of a simulation.

A simulation exposes a fixed number of slots (SB3's ``num_envs`` cannot change during training). An AV
becomes a candidate when it is in the control region (IntersectionZoo's: the approach, the junction and
the exit) and has no slot; candidates take the lowest free slots in departure order, and a slot is freed
when its vehicle leaves the network. An AV that finds no free slot is driven by SUMO (its vType's IDM)
*for that step only*: it stays a candidate and takes the next slot that frees. Every AV-step in the control
region is counted as controlled or uncontrolled, so a cap that is reached shows in
``EpisodeMetrics.uncontrolled_av_share`` (TensorBoard ``env/uncontrolled_av_share``) instead of silently
leaving AVs to SUMO.
"""

from __future__ import annotations

import numpy as np


class SlotAllocator:
    """Slots of one simulation (see the module docstring).

    :param n_slots: number of slots
    """

    def __init__(self, n_slots: int) -> None:
        self.n_slots = int(n_slots)
        self.slot_row = np.full(self.n_slots, -1, dtype=np.int64)  # vehicle row of each slot, -1: empty
        self.steps_controlled = 0  # AV-steps in the control region with a slot
        self.steps_uncontrolled = 0  # ... without one

    def occupied(self) -> np.ndarray:
        """Indices of the occupied slots."""
        return np.flatnonzero(self.slot_row >= 0)

    def release(self, slot: int) -> None:
        """Free a slot (its vehicle left).

        :param slot: slot index
        """
        self.slot_row[slot] = -1

    def assign(self, candidates: np.ndarray, slot_of_row: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Give free slots to candidate AVs (in the given order) and count the AV-steps of this step.

        :param candidates: rows of the AVs in the control region without a slot, in departure order
        :param slot_of_row: slot by vehicle row (``-1``: none); updated in place
        :return: ``(slots, rows)`` of the new assignments, and (as the remaining candidates) the rows left
            without a slot are ``candidates[len(rows):]``
        """
        free = np.flatnonzero(self.slot_row < 0)
        k = min(len(free), len(candidates))
        slots, rows = free[:k], candidates[:k]
        self.slot_row[slots] = rows
        slot_of_row[rows] = slots
        self.steps_uncontrolled += len(candidates) - k
        self.steps_controlled += int((self.slot_row >= 0).sum())
        return slots, rows
