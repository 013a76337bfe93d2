"""The paper's eco-driving reward with a travel-time-consistent speed term, and the fleet reward sharing.

Per vehicle and step (the MRMEL paper's form, eco-driving CMDP):

.. math::

    r = \\frac{w_v \\, (v - v_{lim}) - w_e \\, e / e_0 - w_s \\, s - w_a \\, |a|}{R}

with ``v`` the speed in m/s, ``v_lim`` the speed limit of the vehicle's lane, ``e`` the CO2 emitted during
the step in grams, ``e_0 = 10 g``, ``s = 1`` at the step a vehicle comes to a stop (its speed falls below
``stop_speed``, 1 m/s; ``stop_penalty="step"``: at every step below it) and 0 otherwise, ``|a|`` the
magnitude of the realised acceleration in m/s², and ``R = 15``. Defaults: ``w_v = 1, w_e = 300, w_s = 15,
w_a = 10``; the paper's are the same but ``w_e = 30``.

Why ``w_e = 300``: over a trip the speed term sums to a travel-time cost of ``w_v · v_lim / dt`` per second
(28 per second at 50 km/h and 0.5 s steps) and the emission term to ``w_e / e_0`` per gram. The paper's
objective, emissions plus travel time, weighs a gram like a second; ``w_e = 300`` (30 per gram) is that
exchange rate, the paper's 30 prices a gram at a ninth of a second. Measured on the 8 real intersections
of ``tests/ecodriving/test_reward_ranking.py`` (IntersectionZoo's task, 100 % AVs): with ``w_e = 30`` the
return misranks fixed controllers under NeuralMOVES (human-like driving ahead of cruising at 60 % of the
limit, which the objective ranks first) and under HBEFA4 (GLOSA ahead of cruising at 60 %); with 300 it
ranks them as the objective under both. 300 is also the value the recipe chose on validation.

Why ``v - v_lim`` and not the paper's ``v`` (``speed_term="speed"`` keeps the paper's literal form): over a
trip of length ``L`` and travel time ``T``, ``Σ v·dt = L`` whatever the speed, so a speed reward does not
pay for arriving sooner, and a controller that crawls at 30 % of the limit out-scored human driving
(measured). ``Σ (v - v_lim)·dt = L - v_lim·T`` is, up to the route constant ``L``, a travel-time cost:
the return then tracks the paper's objective, emissions plus travel time (its Eq. for π*). The stop
penalty counts stops (events), as the paper's "penalty for vehicle stops": charged for every stopped step
it outweighed the travel time in an earlier traffic draw (GLOSA, 11 s slower for the same CO2, out-scored
human-like driving); with the literal ``v``, cruising at 60 % of the limit out-scores human-like driving,
which is faster for less CO2 (measured on 8 real intersections). With both, the return ranks fixed
controllers like the objective does (``tests/ecodriving/test_reward_ranking.py``).

Fleet reward (IntersectionZoo's ``fleet_reward_ratio``, the paper's p = 0.2), ``fleet="lane"``: per
vehicle and step, with probability ``p_shared`` the vehicle's reward is the mean reward of every vehicle on
its lane, humans included (their rewards computed with the same formula). ``fleet="simulation"``: with
probability ``p_shared``, drawn once per step, every AV gets the mean of the AVs' own rewards.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

SPEED_TERMS = ("deficit", "speed")
STOP_PENALTIES = ("event", "step")
FLEET_MODES = ("lane", "simulation")


@dataclass(frozen=True)
class RewardConfig:
    """Weights and units of the eco-driving reward (see the module docstring for the formula).

    :param w_speed: ``w_v``, per m/s
    :param w_emission: ``w_e``, per ``emission_unit`` grams of CO2 in the step
    :param w_stop: ``w_s``, per step spent below ``stop_speed``
    :param w_accel: ``w_a``, per m/s² of absolute acceleration
    :param emission_unit: grams of CO2 that count as one emission unit (``e_0``)
    :param stop_speed: speed (m/s) below which the vehicle counts as stopped
    :param scale: ``R``, the total is divided by it so that rewards are O(1)
    :param p_shared: probability per vehicle and step of the fleet reward instead of the own one
    :param speed_term: ``"deficit"``: ``w_v (v - v_lim)`` (travel-time cost, the default); ``"speed"``: the
        paper's literal ``w_v v``
    :param fleet: ``"lane"``: the mean over the vehicle's lane, humans included (IntersectionZoo);
        ``"simulation"``: one draw per step, the mean over all AVs
    :param stop_penalty: ``"event"``: ``s = 1`` at the step a vehicle comes to a stop (its speed falls
        below ``stop_speed``), the paper's "penalty for vehicle stops"; ``"step"``: ``s = 1`` at every
        step spent below ``stop_speed``
    """

    w_speed: float = 1.0
    w_emission: float = 300.0
    w_stop: float = 15.0
    w_accel: float = 10.0
    emission_unit: float = 10.0
    stop_speed: float = 1.0
    scale: float = 15.0
    p_shared: float = 0.2
    speed_term: str = "deficit"
    fleet: str = "lane"
    stop_penalty: str = "event"

    def __post_init__(self) -> None:
        for name in ("w_speed", "w_emission", "w_stop", "w_accel", "stop_speed"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"RewardConfig: {name}={value} is invalid; must be finite and >= 0")
        for name in ("emission_unit", "scale"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"RewardConfig: {name}={value} is invalid; must be finite and > 0")
        if not 0.0 <= self.p_shared <= 1.0:
            raise ValueError(f"RewardConfig: p_shared={self.p_shared} is invalid; must be in [0, 1]")
        if self.speed_term not in SPEED_TERMS:
            raise ValueError(
                f"RewardConfig: speed_term={self.speed_term!r} is invalid; allowed {', '.join(SPEED_TERMS)}"
            )
        if self.stop_penalty not in STOP_PENALTIES:
            raise ValueError(
                f"RewardConfig: stop_penalty={self.stop_penalty!r} is invalid; allowed {', '.join(STOP_PENALTIES)}"
            )
        if self.fleet not in FLEET_MODES:
            raise ValueError(f"RewardConfig: fleet={self.fleet!r} is invalid; allowed {', '.join(FLEET_MODES)}")


def individual_reward(
    config: RewardConfig,
    speed: np.ndarray,
    emission_g: np.ndarray,
    acceleration: np.ndarray,
    speed_limit: np.ndarray | float = 0.0,
    prev_speed: np.ndarray | None = None,
) -> np.ndarray:
    """Each vehicle's own reward (vectorised).

    :param config: reward configuration
    :param speed: speeds in m/s
    :param emission_g: CO2 in grams emitted during the step
    :param acceleration: realised accelerations in m/s²
    :param speed_limit: speed limits of the vehicles' lanes in m/s (used by ``speed_term="deficit"``)
    :param prev_speed: speeds one step earlier (``stop_penalty="event"``; ``None``: no stop event)
    :return: float64 rewards, same shape as ``speed``
    """
    speed = np.asarray(speed, dtype=np.float64)
    stopped = speed < config.stop_speed
    if config.stop_penalty == "event":
        stopped = stopped & (np.asarray(prev_speed) >= config.stop_speed) if prev_speed is not None else stopped & False
    stopped = stopped.astype(np.float64)
    speed_term = speed - np.asarray(speed_limit, dtype=np.float64) if config.speed_term == "deficit" else speed
    total = (
        config.w_speed * speed_term
        - config.w_emission * np.asarray(emission_g, dtype=np.float64) / config.emission_unit
        - config.w_stop * stopped
        - config.w_accel * np.abs(np.asarray(acceleration, dtype=np.float64))
    )
    return total / config.scale


def share_rewards(config: RewardConfig, own: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, bool]:
    """Apply the stochastic fleet sharing to the own rewards of one simulation's AVs.

    Exactly one random draw is taken per call (so the draw sequence does not depend on the number
    of AVs, which keeps runs reproducible).

    :param config: reward configuration
    :param own: the AVs' own rewards
    :param rng: the simulation's generator
    :return: the rewards to hand out, and whether the fleet reward was used
    """
    shared = bool(rng.random() < config.p_shared)
    own = np.asarray(own, dtype=np.float64)
    if shared and own.size > 0:
        return np.full_like(own, own.mean()), True
    return own, shared


def share_rewards_by_lane(
    config: RewardConfig,
    own: np.ndarray,
    lanes: np.ndarray,
    all_rewards: np.ndarray,
    all_lanes: np.ndarray,
    rng: np.random.Generator,
    n_draws: int,
) -> np.ndarray:
    """IntersectionZoo's fleet reward: per vehicle, with probability ``p_shared``, the mean over its lane.

    Exactly ``n_draws`` uniform draws are taken per call (the number of slots, not of vehicles), so that
    the draw sequence and hence a run do not depend on how many vehicles are present.

    :param config: reward configuration
    :param own: own rewards of the vehicles to reward (the AVs in slots), shape ``(m,)``
    :param lanes: their lane codes (``-1``: unknown, keeps the own reward)
    :param all_rewards: rewards of every vehicle on the lanes (humans included), shape ``(n,)``
    :param all_lanes: their lane codes
    :param rng: the simulation's generator
    :param n_draws: draws per call, ``>= m``
    :return: the rewards to hand out, shape ``(m,)``
    """
    draws = rng.random(n_draws)[: len(own)]
    own = np.asarray(own, dtype=np.float64)
    if own.size == 0:
        return own
    shared = (draws < config.p_shared) & (lanes >= 0)
    if not shared.any():
        return own
    ok = all_lanes >= 0
    size = int(max(all_lanes.max(initial=-1), lanes.max(initial=-1))) + 1
    total = np.bincount(all_lanes[ok], weights=all_rewards[ok], minlength=size)
    count = np.bincount(all_lanes[ok], minlength=size)
    safe = np.maximum(lanes, 0)
    mean = np.divide(total[safe], count[safe], out=own.copy(), where=count[safe] > 0)
    return np.where(shared, mean, own)
