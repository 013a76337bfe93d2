"""``ContextGate``: a full-information contextual bandit over experts (no SUMO needed)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from research.context_gate import ContextGate


def problem(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Expert 1 is cheaper exactly where x0 > 0.2, by an amount growing with the distance; x1 is noise."""
    rng = np.random.default_rng(seed)
    x = rng.uniform(-1, 1, size=(n, 2))
    costs = np.stack([100.0 + 50 * (x[:, 0] - 0.2), 100.0 - 50 * (x[:, 0] - 0.2)], axis=1)
    return x, costs


@pytest.mark.parametrize("hidden", [0, 8])
def test_learns_where_each_expert_is_cheaper(hidden: int) -> None:
    x, c = problem(400, 0)
    gate = ContextGate(["a", "b"], ["x0", "x1"], l2=1e-3, hidden=hidden).fit(x, c)
    xt, ct = problem(400, 1)
    chosen = gate.choose(xt)
    assert (chosen == np.argmin(ct, axis=1)).mean() > 0.95
    # what it leaves on the table is a small part of what always taking one expert leaves
    regret = ct[np.arange(len(ct)), chosen].sum() - ct.min(axis=1).sum()
    assert regret < 0.1 * (ct[:, 0].sum() - ct.min(axis=1).sum())


def test_large_cost_differences_weigh_more_than_many_small_ones() -> None:
    # 90 contexts where expert 0 is 1 g better, 10 where expert 1 is 100 g better, one feature telling them
    # apart only weakly (both groups overlap): the expected-cost fit sides with the large differences.
    rng = np.random.default_rng(0)
    group = np.r_[np.zeros(90), np.ones(10)]
    x = (group + rng.normal(0, 2.0, size=100))[:, None]
    c = np.where(group[:, None] == 0, [[0.0, 1.0]], [[100.0, 0.0]])
    gate = ContextGate(["a", "b"], ["x"], l2=0.0).fit(x, c)
    chosen = gate.choose(x)
    assert c[np.arange(100), chosen].sum() < c[:, 0].sum()  # better than the majority's expert everywhere


def test_probabilities_and_constant_features() -> None:
    x, c = problem(50, 0)
    x = np.c_[x, np.full(len(x), 3.0)]  # a constant column carries nothing and must not break the scaling
    gate = ContextGate(["a", "b"], ["x0", "x1", "const"]).fit(x, c)
    p = gate.probabilities(x)
    assert p.shape == (50, 2) and np.allclose(p.sum(axis=1), 1.0) and np.isfinite(p).all()


def test_save_and_load_round_trip(tmp_path: Path) -> None:
    x, c = problem(100, 0)
    gate = ContextGate(["a", "b"], ["x0", "x1"], l2=0.05, hidden=4).fit(x, c, seed=3)
    path = gate.save(tmp_path / "gate.pt")
    back = ContextGate.load(path)
    assert (back.expert_names, back.feature_names, back.l2, back.hidden) == (["a", "b"], ["x0", "x1"], 0.05, 4)
    assert np.allclose(back.probabilities(x), gate.probabilities(x))


def test_fit_is_deterministic_per_seed() -> None:
    x, c = problem(100, 0)
    p1 = ContextGate(["a", "b"], ["x0", "x1"], hidden=4).fit(x, c, seed=1, iterations=200).probabilities(x)
    p2 = ContextGate(["a", "b"], ["x0", "x1"], hidden=4).fit(x, c, seed=1, iterations=200).probabilities(x)
    assert np.array_equal(p1, p2)


@pytest.mark.parametrize(
    ("make", "match"),
    [
        (lambda: ContextGate(["a"], ["x"]), "two or more distinct"),
        (lambda: ContextGate(["a", "a"], ["x"]), "two or more distinct"),
        (lambda: ContextGate(["a", "b"], []), "at least one feature"),
        (lambda: ContextGate(["a", "b"], ["x"], l2=-1.0), "l2=-1.0"),
        (lambda: ContextGate(["a", "b"], ["x"], hidden=-2), "hidden=-2"),
        (lambda: ContextGate(["a", "b"], ["x"]).fit(np.zeros((3, 2)), np.zeros((3, 2))), r"shape \(3, 2\)"),
        (lambda: ContextGate(["a", "b"], ["x"]).fit(np.zeros((3, 1)), np.zeros((3, 3))), r"costs of shape \(3, 3\)"),
        (lambda: ContextGate(["a", "b"], ["x"]).fit(np.zeros((2, 1)), np.array([[1.0, np.nan], [0, 0]])), "NaN"),
        (lambda: ContextGate(["a", "b"], ["x"]).fit(np.array([[np.inf], [0]]), np.zeros((2, 2))), "row 0"),
        (lambda: ContextGate(["a", "b"], ["x"]).fit(np.zeros((1, 1)), np.zeros((1, 2))), "too few"),
        (lambda: ContextGate(["a", "b"], ["x"]).choose(np.zeros((1, 1))), "not fitted"),
    ],
)
def test_bad_input_is_one_clear_error(make: object, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        make()  # type: ignore[operator]


def test_load_refuses_another_file(tmp_path: Path) -> None:
    import torch as th

    th.save({"weights": [1, 2]}, tmp_path / "other.pt")
    with pytest.raises(ValueError, match="is not a context gate file"):
        ContextGate.load(tmp_path / "other.pt")
