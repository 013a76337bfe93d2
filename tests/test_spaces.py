"""MRMELActionSpace: layout, conversions, sampling, clipping and pickling."""

from __future__ import annotations

import pickle

import numpy as np
import pytest
from gymnasium import spaces

from mrmel_sb3 import MRMELActionSpace


def make_space(gating: str = "hard") -> MRMELActionSpace:
    return MRMELActionSpace([-1.0, -2.0], [1.0, 3.0], 3, ("a", "b", "c"), gating=gating, seed=0)  # type: ignore[arg-type]


def test_layout_and_bounds() -> None:
    space = make_space()
    assert isinstance(space, spaces.Box)
    assert space.shape == (5,)
    assert space.dtype == np.float32
    assert space.residual_dim == 2 and space.n_experts == 3
    np.testing.assert_array_equal(space.low, [-1, -2, 0, 0, 0])
    np.testing.assert_array_equal(space.high, [1, 3, 1, 1, 1])
    assert space.residual_slice == slice(0, 2)
    assert space.expert_slice == slice(2, 5)
    np.testing.assert_array_equal(space.residual_space.low, [-1, -2])
    dict_space = space.dict_space
    assert list(dict_space.spaces) == ["residual", "expert"]
    assert dict_space["expert"] == spaces.Discrete(3)


def test_default_names() -> None:
    space = MRMELActionSpace(-1.0, 1.0, 2)
    assert space.expert_names == ("expert_0", "expert_1")
    assert space.shape == (3,)


@pytest.mark.parametrize("gating", ["hard", "soft"])
def test_samples_are_contained(gating: str) -> None:
    space = make_space(gating)
    counts = np.zeros(3)
    for _ in range(300):
        sample = space.sample()
        assert space.contains(sample)
        assert sample.dtype == np.float32
        counts[space.expert_index(sample)] += 1
        if gating == "hard":
            tail = sample[space.expert_slice]
            assert set(np.unique(tail)) <= {0.0, 1.0} and tail.sum() == 1.0
    assert np.all(counts > 50)  # every expert drawn


def test_contains_rejects_bad_tails() -> None:
    space = make_space()
    assert space.contains(np.array([0, 0, 0, 1, 0], dtype=np.float32))
    assert not space.contains(np.array([0, 0, 0.5, 0.5, 0], dtype=np.float32))
    assert not space.contains(np.array([0, 0, 1, 1, 0], dtype=np.float32))
    assert not space.contains(np.array([0, 0, 0, 0, 0], dtype=np.float32))
    assert not space.contains(np.array([5, 0, 1, 0, 0], dtype=np.float32))  # residual out of bounds
    soft = make_space("soft")
    assert soft.contains(np.array([0, 0, 0.2, 0.3, 0.5], dtype=np.float32))
    assert not soft.contains(np.array([0, 0, 0.2, 0.3, 0.1], dtype=np.float32))


def test_dict_round_trip_single_and_batched() -> None:
    space = make_space()
    single = space.from_dict({"residual": np.array([0.5, -1.0]), "expert": np.int64(2)})
    np.testing.assert_array_equal(single, [0.5, -1.0, 0, 0, 1])
    back = space.to_dict(single)
    np.testing.assert_array_equal(back["residual"], [0.5, -1.0])
    assert int(back["expert"]) == 2
    residual = np.array([[0.1, 0.2], [0.3, 0.4], [-0.5, 2.5]], dtype=np.float32)
    expert = np.array([1, 0, 2])
    flat = space.from_dict({"residual": residual, "expert": expert})
    assert flat.shape == (3, 5)
    out = space.to_dict(flat)
    np.testing.assert_array_equal(out["residual"], residual)
    np.testing.assert_array_equal(out["expert"], expert)
    assert all(space.contains(row) for row in flat)


def test_clip_keeps_one_hot_exactly() -> None:
    """SB3 clips Box actions to the bounds before env.step: the one-hot must survive bit-exactly."""
    space = make_space()
    rng = np.random.default_rng(0)
    residual = rng.normal(0.0, 10.0, size=(200, 2)).astype(np.float32)
    expert = rng.integers(0, 3, size=200)
    actions = space.from_dict({"residual": residual, "expert": expert})
    clipped = np.clip(actions, space.low, space.high)
    np.testing.assert_array_equal(clipped[:, space.expert_slice], actions[:, space.expert_slice])
    np.testing.assert_array_equal(space.expert_index(clipped), expert)
    np.testing.assert_array_equal(clipped[:, :2], np.clip(residual, [-1, -2], [1, 3]))
    assert all(space.contains(row) for row in clipped)


def test_pickle_round_trip_and_equality() -> None:
    space = make_space("soft")
    clone = pickle.loads(pickle.dumps(space))
    assert isinstance(clone, MRMELActionSpace)
    assert clone == space
    assert clone.expert_names == ("a", "b", "c") and clone.gating == "soft" and clone.residual_dim == 2
    assert space != make_space("hard")
    assert space != spaces.Box(space.low, space.high, dtype=np.float32)
    assert "n_experts=3" in repr(space)
