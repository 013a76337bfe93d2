"""Bad input gives a one-line ValueError that names the culprit."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
from gymnasium import spaces
from helpers_envs import DictPointMassEnv, DiscreteActionEnv, PointMassEnv
from stable_baselines3 import PPO
from stable_baselines3.common.vec_env import DummyVecEnv

from mrmel_sb3 import ConstantExpert, FunctionExpert, MRMELActionSpace, MRMELPolicy, MRMELVecEnv, ZeroExpert
from mrmel_sb3.experts import require_box_observation


def one_line_error(fn: Callable[[], Any], match: str, exc: type[Exception] = ValueError) -> str:
    with pytest.raises(exc, match=match) as err:
        fn()
    message = str(err.value)
    assert "\n" not in message, message
    return message


def vec(n: int = 2, dim: int = 1) -> DummyVecEnv:
    return DummyVecEnv([lambda: PointMassEnv(dim=dim) for _ in range(n)])


def test_non_box_inner_action_space() -> None:
    msg = one_line_error(lambda: MRMELVecEnv(DummyVecEnv([DiscreteActionEnv]), [ZeroExpert()]), "inner action space")
    assert "Discrete(3)" in msg and "Box" in msg


def test_infinite_inner_action_bounds() -> None:
    env = PointMassEnv()
    env.action_space = spaces.Box(-np.inf, np.inf, (1,), np.float32)
    one_line_error(lambda: MRMELVecEnv(DummyVecEnv([lambda: env]), [ZeroExpert()]), "infinite bounds")


def test_empty_expert_list() -> None:
    one_line_error(lambda: MRMELVecEnv(vec(), []), r"experts=\[\] is empty")


def test_expert_without_name_or_act() -> None:
    class Nameless:
        def act(self, obs: Any) -> np.ndarray:
            return np.zeros((len(obs), 1))

    one_line_error(lambda: MRMELVecEnv(vec(), [Nameless()]), "needs a str `name` and `act")


def test_expert_wrong_shape_names_the_expert() -> None:
    bad = FunctionExpert("wide_expert", lambda obs: np.zeros((len(obs), 3)))
    env = MRMELVecEnv(vec(), [ZeroExpert(), bad])
    msg = one_line_error(env.reset, "'wide_expert' returned actions of shape")
    assert "(2, 3)" in msg and "expected (2, 1)" in msg


def test_expert_wrong_shape_at_step_names_the_expert() -> None:
    calls = {"n": 0}

    def flaky(obs: np.ndarray) -> np.ndarray:
        calls["n"] += 1
        return np.zeros((len(obs), 1 if calls["n"] == 1 else 2))

    env = MRMELVecEnv(vec(), [FunctionExpert("flaky", flaky)])
    env.reset()
    one_line_error(lambda: env.step(np.array([[0.0, 1.0]] * 2, np.float32)), "'flaky' returned actions of shape")


def test_expert_nan_names_the_expert_and_envs() -> None:
    def half_nan(obs: np.ndarray) -> np.ndarray:
        out = np.zeros((len(obs), 1), np.float32)
        out[1] = np.nan
        return out

    env = MRMELVecEnv(vec(3), [ZeroExpert(), FunctionExpert("nan_expert", half_nan)])
    msg = one_line_error(env.reset, "'nan_expert' returned NaN/inf")
    assert "[1]" in msg
    inf_env = MRMELVecEnv(vec(), [FunctionExpert("inf_expert", lambda o: np.full((len(o), 1), np.inf))])
    one_line_error(inf_env.reset, "'inf_expert' returned NaN/inf")
    # check_finite=False lets it through (caller's choice)
    MRMELVecEnv(
        vec(), [FunctionExpert("inf_expert", lambda o: np.full((len(o), 1), np.inf))], check_finite=False
    ).reset()


def test_available_wrong_shape_names_the_expert() -> None:
    expert = FunctionExpert("gated", lambda o: np.zeros(len(o)), available_fn=lambda o: np.ones((len(o), 2), bool))
    env = MRMELVecEnv(vec(), [expert], append_expert_mask=True)
    one_line_error(env.reset, "'gated'.available returned shape")


def test_observation_space_that_an_expert_cannot_read() -> None:
    def needs(min_dim: int) -> Callable[[spaces.Space], None]:
        return lambda space: require_box_observation("needs_obs", space, min_dim)

    expert = FunctionExpert("needs_obs", lambda o: np.zeros(len(o)), observation_check=needs(5))
    msg = one_line_error(lambda: MRMELVecEnv(vec(), [expert]), "expert 'needs_obs' cannot read observation space")
    assert "at least 5 entries" in msg
    # A Dict observation is refused as well by a Box-only expert.
    dict_venv = DummyVecEnv([lambda: DictPointMassEnv()])
    boxy = FunctionExpert("needs_obs", lambda o: np.zeros(len(o)), observation_check=needs(1))
    one_line_error(lambda: MRMELVecEnv(dict_venv, [boxy]), "expert 'needs_obs' cannot read observation space Dict")
    # ...and accepted when it fits.
    MRMELVecEnv(vec(), [FunctionExpert("needs_obs", lambda o: np.zeros(len(o)), observation_check=needs(2))])


def test_duplicate_expert_names() -> None:
    experts = [ZeroExpert(name="dup"), ConstantExpert(0.1, name="other"), ConstantExpert(0.5, name="dup")]
    one_line_error(lambda: MRMELVecEnv(vec(), experts), r"expert names \['dup'\] appear twice")


@pytest.mark.parametrize(
    ("bounds", "match"),
    [
        (0.0, "residual_bounds=0.0 is invalid"),
        (-0.5, "residual_bounds=-0.5 is invalid"),
        (float("nan"), "residual_bounds=nan is invalid"),
        (float("inf"), "residual_bounds=inf is invalid"),
        ((0.5, -0.5), r"low=\[0.5\] high=\[-0.5\] are invalid"),
        ((0.5, 0.5), r"low=\[0.5\] high=\[0.5\] are invalid"),
        ((-np.inf, 1.0), "are invalid"),
        ((np.zeros(3), np.ones(3)), "residual_bounds=.* is invalid"),
        ((0.1, 0.2, 0.3), "residual_bounds=.* is invalid"),
        ([[-1.0], [1.0], [2.0]], "residual_bounds=.* is invalid"),
    ],
)
def test_bad_residual_bounds(bounds: Any, match: str) -> None:
    msg = one_line_error(lambda: MRMELVecEnv(vec(), [ZeroExpert()], residual_bounds=bounds), match)
    assert "residual_bounds" in msg


def test_bad_gating() -> None:
    one_line_error(lambda: MRMELVecEnv(vec(), [ZeroExpert()], gating="blend"), "gating='blend' is invalid")  # type: ignore[arg-type]


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_nan_actions(bad: float) -> None:
    env = MRMELVecEnv(vec(3), [ZeroExpert(), ConstantExpert(0.5, name="half")])
    env.reset()
    actions = np.array([[0.1, 1, 0], [0.1, 0, 1], [0.1, 1, 0]], np.float32)
    actions[2, 0] = bad
    msg = one_line_error(lambda: env.step(actions), r"actions contain NaN/inf for envs \[2\]")
    assert "finite" in msg
    nan_tail = actions.copy()
    nan_tail[2, 0] = 0.0
    nan_tail[0, 2] = bad
    one_line_error(lambda: env.step(nan_tail), r"NaN/inf for envs \[0\]")


def test_actions_of_the_wrong_width() -> None:
    env = MRMELVecEnv(vec(), [ZeroExpert()])
    env.reset()
    one_line_error(lambda: env.step(np.zeros((2, 5), np.float32)), r"actions of shape \(2, 5\) are invalid")


def test_bad_dict_actions() -> None:
    env = MRMELVecEnv(vec(), [ZeroExpert(), ConstantExpert(0.5, name="half")])
    env.reset()
    one_line_error(lambda: env.step({"residual": np.zeros((2, 1)), "expert": np.array([0, 2])}), "out of range")
    one_line_error(lambda: env.step({"residual": np.zeros((2, 1))}), "keys .* are invalid")
    one_line_error(lambda: env.step({"residual": np.zeros((2, 1)), "expert": np.array([0.5, 1.0])}), "need integer")


def test_policy_on_plain_box_action_space() -> None:
    msg = one_line_error(lambda: PPO(MRMELPolicy, vec(), device="cpu"), "is not an MRMELActionSpace")
    assert "MRMELVecEnv" in msg


def test_soft_policy_without_nominal_actions() -> None:
    space = MRMELActionSpace(-1.0, 1.0, 2, gating="soft")
    obs_space = spaces.Box(-1.0, 1.0, (2,), np.float32)
    one_line_error(lambda: MRMELPolicy(obs_space, space, lambda _: 1e-3), "soft gating needs the nominal actions")
    wrong = spaces.Dict([("observation", obs_space), ("nominal_actions", spaces.Box(-1, 1, (5,), np.float32))])
    one_line_error(lambda: MRMELPolicy(wrong, space, lambda _: 1e-3), r"soft gating needs \(2,\)")


def test_mask_key_of_the_wrong_shape() -> None:
    space = MRMELActionSpace(-1.0, 1.0, 3)
    obs_space = spaces.Dict(
        [("observation", spaces.Box(-1, 1, (2,), np.float32)), ("expert_mask", spaces.Box(0, 1, (2,), np.float32))]
    )
    policy = lambda: MRMELPolicy(obs_space, space, lambda _: 1e-3, expert_mask_key="expert_mask")  # noqa: E731
    one_line_error(policy, r"an expert mask needs shape \(3,\)")


def test_negative_entropy_weight_through_policy_kwargs() -> None:
    env = MRMELVecEnv(vec(), [ZeroExpert()])
    one_line_error(
        lambda: PPO(MRMELPolicy, env, device="cpu", policy_kwargs={"expert_entropy_weight": -0.1}),
        "expert_entropy_weight=-0.1 is invalid",
    )


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"residual_low": [0.0, 0.0], "residual_high": [1.0], "n_experts": 2}, "residual bounds of shapes"),
        ({"residual_low": 1.0, "residual_high": -1.0, "n_experts": 2}, "need finite values with low < high"),
        ({"residual_low": -1.0, "residual_high": 1.0, "n_experts": 0}, "n_experts=0 is invalid"),
        ({"residual_low": -1.0, "residual_high": 1.0, "n_experts": 2, "expert_names": ["a"]}, "1 expert names"),
        ({"residual_low": -1.0, "residual_high": 1.0, "n_experts": 2, "gating": "x"}, "gating='x' is invalid"),
    ],
)
def test_bad_action_space_arguments(kwargs: dict, match: str) -> None:
    one_line_error(lambda: MRMELActionSpace(**kwargs), match)


def test_bad_generic_experts() -> None:
    one_line_error(lambda: ZeroExpert(0), "action_dim=0 is invalid")
    one_line_error(lambda: ConstantExpert(float("nan")), "value=nan is invalid")
    one_line_error(lambda: ConstantExpert.acceleration(-0.1), "value=-0.1 is invalid")
    one_line_error(lambda: ConstantExpert.deceleration(0.0), "value=0.0 is invalid")
    one_line_error(lambda: FunctionExpert("f", 3), "FunctionExpert 'f': fn=3 is not callable", TypeError)  # type: ignore[arg-type]


def test_reserved_observation_keys() -> None:
    class ClashEnv(DictPointMassEnv):
        def __init__(self) -> None:
            super().__init__()
            box = spaces.Box(-10.0, 10.0, shape=(1,), dtype=np.float32)
            self.observation_space = spaces.Dict([("position", box), ("expert_mask", box)])

    one_line_error(
        lambda: MRMELVecEnv(DummyVecEnv([ClashEnv]), [ZeroExpert()], append_expert_mask=True),
        r"already has keys \['expert_mask'\]",
    )
