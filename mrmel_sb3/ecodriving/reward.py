"""The paper's eco-driving reward, with the stochastic fleet-level sharing.

Per AV and step (the MRMEL paper, eco-driving CMDP):

.. math::

    r = \\frac{w_v \\, v - w_e \\, e / e_0 - w_s \\, s - w_a \\, |a|}{R}

with ``v`` the speed in m/s, ``e`` the CO2 emitted during the step in grams, ``e_0 = 10 g`` (so the
paper's ``w_e = 30`` makes idling, ~0.3 g per 0.5 s step, cost ~1 and a hard acceleration, ~3 g,
cost ~9), ``s = 1`` when ``v < stop_speed`` (1 m/s) and 0 otherwise, ``|a|`` the magnitude of the
realised acceleration in m/s², and ``R = 15``: cruising at 13 m/s earns about +0.7 per step, standing
at a red light about −1.1. Paper weights: ``w_v = 1, w_e = 30, w_s = 15, w_a = 10``.

With probability ``p_shared`` (the paper's p = 0.2), drawn once per simulation step, every
AV of the simulation receives the fleet reward (the mean of the AVs' own rewards) instead of its own.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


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
    :param p_shared: probability per step that all AVs share the fleet-mean reward
    """

    w_speed: float = 1.0
    w_emission: float = 30.0
    w_stop: float = 15.0
    w_accel: float = 10.0
    emission_unit: float = 10.0
    stop_speed: float = 1.0
    scale: float = 15.0
    p_shared: float = 0.2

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


def individual_reward(
    config: RewardConfig, speed: np.ndarray, emission_g: np.ndarray, acceleration: np.ndarray
) -> np.ndarray:
    """Each vehicle's own reward (vectorised).

    :param config: reward configuration
    :param speed: speeds in m/s
    :param emission_g: CO2 in grams emitted during the step
    :param acceleration: realised accelerations in m/s²
    :return: float64 rewards, same shape as ``speed``
    """
    speed = np.asarray(speed, dtype=np.float64)
    stopped = (speed < config.stop_speed).astype(np.float64)
    total = (
        config.w_speed * speed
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
