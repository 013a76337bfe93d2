"""``ExpertHold``: a chosen expert kept for k steps through the expert mask."""

from __future__ import annotations

import numpy as np
import pytest

from research.hold import ExpertHold


def test_hold_keeps_the_choice_for_k_steps_and_releases() -> None:
    hold = ExpertHold(n_envs=3, n_experts=4, steps=3)
    free = np.ones((3, 4), dtype=bool)
    assert hold.mask(free).all()  # nothing held yet
    hold.update(np.array([1, 2, 3]))
    np.testing.assert_array_equal(hold.mask(free), np.eye(4, dtype=bool)[[1, 2, 3]])
    hold.update(np.array([1, 2, 0]), active=np.array([True, True, False]))  # row 2 lost its agent
    np.testing.assert_array_equal(hold.mask(free)[:2], np.eye(4, dtype=bool)[[1, 2]])
    assert hold.mask(free)[2].all()
    hold.release(np.array([1]))
    hold.update(np.array([1, 0, 0]))  # third step of row 0's hold; rows 1 and 2 choose anew
    assert hold.mask(free)[0].all()  # row 0 chooses again after its 3 steps
    np.testing.assert_array_equal(hold.mask(free)[1:], np.eye(4, dtype=bool)[[0, 0]])


def test_a_held_expert_that_becomes_unavailable_ends_the_hold() -> None:
    hold = ExpertHold(n_envs=2, n_experts=3, steps=5)
    hold.update(np.array([0, 1]))
    available = np.array([[False, True, True], [True, True, True]])
    mask = hold.mask(available)
    np.testing.assert_array_equal(mask[0], available[0])  # expert 0 is gone: choose among the others
    np.testing.assert_array_equal(mask[1], [False, True, False])


@pytest.mark.parametrize("steps", [0, -1, 1.5, True])
def test_bad_hold_steps_are_refused(steps: object) -> None:
    with pytest.raises(ValueError, match=r"hold_steps=.* is invalid; must be an integer >= 1"):
        ExpertHold(2, 3, steps)  # type: ignore[arg-type]
