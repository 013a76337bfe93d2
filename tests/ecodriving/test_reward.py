"""Reward formula, configuration checks and the stochastic fleet sharing."""

from __future__ import annotations

import numpy as np
import pytest

from mrmel_sb3.ecodriving.reward import RewardConfig, individual_reward, share_rewards


def test_formula_on_known_values():
    cfg = RewardConfig()
    # cruising 12 m/s on a 13.4 m/s lane, 1 g in the step, 0.5 m/s^2: ((12 - 13.4) - 300*1/10 - 0 - 10*0.5) / 15
    r = individual_reward(cfg, np.array([12.0]), np.array([1.0]), np.array([-0.5]), 13.4, np.array([12.25]))
    assert r[0] == pytest.approx((12.0 - 13.4 - 30.0 - 5.0) / 15.0)
    # coming to a stop this step (1.1 -> 0.2 m/s), 0.3 g: a stop event
    r = individual_reward(cfg, np.array([0.2]), np.array([0.3]), np.array([-1.8]), 13.4, np.array([1.1]))
    assert r[0] == pytest.approx((0.2 - 13.4 - 9.0 - 15.0 - 18.0) / 15.0)
    # standing (0.2 -> 0.2 m/s), idling 0.3 g: no new stop, the time still costs
    r = individual_reward(cfg, np.array([0.2]), np.array([0.3]), np.array([0.0]), 13.4, np.array([0.2]))
    assert r[0] == pytest.approx((0.2 - 13.4 - 9.0) / 15.0)


def test_literal_form_and_per_step_stop_penalty():
    cfg = RewardConfig(speed_term="speed", stop_penalty="step")
    r = individual_reward(cfg, np.array([0.2, 12.0]), np.array([0.3, 1.0]), np.array([0.0, -0.5]), 13.4)
    np.testing.assert_allclose(r, [(0.2 - 9.0 - 15.0) / 15.0, (12.0 - 30.0 - 5.0) / 15.0])


def test_custom_weights():
    cfg = RewardConfig(w_speed=2.0, w_emission=1.0, w_stop=0.0, w_accel=0.0, scale=1.0)
    r = individual_reward(cfg, np.array([3.0, 0.0]), np.array([10.0, 0.0]), np.array([1.0, 1.0]))
    np.testing.assert_allclose(r, [6.0 - 1.0, 0.0])


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"w_emission": -1.0}, "w_emission"),
        ({"scale": 0.0}, "scale"),
        ({"p_shared": 1.5}, "p_shared"),
        ({"stop_speed": float("nan")}, "stop_speed"),
        ({"speed_term": "fast"}, "speed_term='fast' is invalid"),
        ({"stop_penalty": "never"}, "stop_penalty='never' is invalid"),
        ({"fleet": "city"}, "fleet='city' is invalid"),
    ],
)
def test_config_validation(kwargs, match):
    with pytest.raises(ValueError, match=match):
        RewardConfig(**kwargs)


def test_fleet_share_probability_is_p():
    cfg = RewardConfig(p_shared=0.2)
    rng = np.random.default_rng(0)
    own = np.array([1.0, 2.0, 6.0])
    n, shared_count = 5000, 0
    for _ in range(n):
        out, shared = share_rewards(cfg, own, rng)
        if shared:
            shared_count += 1
            np.testing.assert_allclose(out, [3.0, 3.0, 3.0])
        else:
            np.testing.assert_allclose(out, own)
    # binomial(5000, 0.2): sd ~ 0.0057; 4 sd
    assert abs(shared_count / n - 0.2) < 0.023


def test_fleet_share_extremes_and_empty():
    rng = np.random.default_rng(1)
    own = np.array([0.0, 1.0])
    np.testing.assert_allclose(share_rewards(RewardConfig(p_shared=0.0), own, rng)[0], own)
    np.testing.assert_allclose(share_rewards(RewardConfig(p_shared=1.0), own, rng)[0], [0.5, 0.5])
    out, _ = share_rewards(RewardConfig(p_shared=1.0), np.zeros(0), rng)
    assert out.shape == (0,)


def test_lane_fleet_reward_is_the_mean_of_the_lane_humans_included():
    from mrmel_sb3.ecodriving.reward import share_rewards_by_lane

    cfg = RewardConfig(p_shared=1.0)  # always shared: the lane mean
    own = np.array([1.0, 2.0, 5.0])
    lanes = np.array([0, 0, 1])
    everyone = np.array([1.0, 2.0, 5.0, -3.0, 7.0])  # the two AVs of lane 0, the AV of lane 1, two humans
    every_lane = np.array([0, 0, 1, 0, 1])
    out = share_rewards_by_lane(cfg, own, lanes, everyone, every_lane, np.random.default_rng(0), n_draws=8)
    np.testing.assert_allclose(out, [0.0, 0.0, 6.0])
    # p = 0: the own rewards; one draw per slot whatever the number of vehicles
    rng = np.random.default_rng(0)
    out = share_rewards_by_lane(RewardConfig(p_shared=0.0), own, lanes, everyone, every_lane, rng, n_draws=8)
    np.testing.assert_allclose(out, own)
    assert rng.random() == np.random.default_rng(0).random(9)[8]
