"""Hand-written, vectorised experts for gymnasium's ``Pendulum-v1`` (the generic demonstration).

They read the raw observation ``(cos θ, sin θ, θ̇)`` (``θ = 0`` upright) and return a torque in
``[-2, 2]`` per env. Each one is deliberately partial, so that MRMEL has something to learn:

- :class:`EnergySwingUpExpert` pumps energy until the pendulum could reach the top, but cannot hold it
  there (it keeps circling or wobbling around the top);
- :class:`BalanceExpert` is a saturated PD (LQR-like) controller: it holds the pendulum upright once
  it is near the top, but from below it just pushes against gravity and never swings up;
- :func:`make_pendulum_experts` adds ``ZeroExpert`` (do nothing) and a deliberately bad
  ``ConstantExpert`` (full torque one way) that the gate should learn to reject.

:func:`rollout_controller` runs any of them (or a hand-made switch of them) as a fixed controller, to
measure their standalone returns. ``python -m mrmel_sb3.experts_pendulum`` prints them.

The experts are importable by name, e.g. in an rl-zoo3 hyperparameter file
(``configs/rl_zoo3/mrmel_pendulum.yml``): ``"mrmel_sb3.experts_pendulum:BalanceExpert"``.

Pendulum-v1's dynamics (gymnasium 1.x): ``θ̈ = 3g/(2l)·sin θ + 3/(m l²)·u`` with ``g = 10``, ``m = l = 1``,
``dt = 0.05``, ``|u| <= 2`` and ``|θ̇| <= 8``.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from mrmel_sb3.experts import ConstantExpert, Expert, ZeroExpert, require_box_observation

__all__ = [
    "BalanceExpert",
    "EnergySwingUpExpert",
    "SwitchingController",
    "make_pendulum_experts",
    "pendulum_energy",
    "pendulum_state",
    "rollout_controller",
]

MAX_TORQUE = 2.0
#: ``3g/(2l)``: gravity's angular acceleration coefficient.
GRAVITY_GAIN = 15.0
#: ``3/(m l²)``: the torque's angular acceleration coefficient.
TORQUE_GAIN = 3.0


def pendulum_state(obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Angle from upright in ``(-π, π]`` and angular velocity, from a raw observation batch.

    :param obs: raw observations, shape ``(n, 3)``: ``cos θ, sin θ, θ̇``
    :return: ``(θ, θ̇)``, each of shape ``(n,)``
    """
    obs = np.asarray(obs, dtype=np.float64)
    return np.arctan2(obs[:, 1], obs[:, 0]), obs[:, 2]


def pendulum_energy(theta: np.ndarray, theta_dot: np.ndarray) -> np.ndarray:
    """Mechanical energy per unit inertia, ``½θ̇² + 3g/(2l)·cos θ``; it is 15 at rest upright.

    :param theta: angle from upright
    :param theta_dot: angular velocity
    """
    return 0.5 * theta_dot**2 + GRAVITY_GAIN * np.cos(theta)


class EnergySwingUpExpert:
    """Energy-pumping swing-up: ``u = clip(k · (E* − E) · θ̇)`` with ``E*`` the upright energy.

    Since ``dE/dt = 3 θ̇ u``, the torque adds energy when below ``E*`` and removes it above. It brings
    the pendulum to the top but does not stabilise it there.

    :param gain: gain ``k`` (large: near bang-bang)
    :param name: name used in logs
    """

    def __init__(self, gain: float = 1.0, name: str = "energy_swingup") -> None:
        self.gain = float(gain)
        self.name = name

    def check_observation_space(self, space: gym.Space) -> None:
        require_box_observation(self.name, space, 3)

    def act(self, obs: np.ndarray) -> np.ndarray:
        theta, theta_dot = pendulum_state(obs)
        error = GRAVITY_GAIN - pendulum_energy(theta, theta_dot)
        # At rest (θ̇ = 0) the law gives nothing: kick in the direction of sin θ to start the swing.
        velocity = np.where(np.abs(theta_dot) < 1e-3, np.sign(np.sin(theta)) + (np.sin(theta) == 0), theta_dot)
        u = self.gain * error * velocity
        return np.clip(u, -MAX_TORQUE, MAX_TORQUE).astype(np.float32)[:, None]

    def __repr__(self) -> str:
        return f"EnergySwingUpExpert(gain={self.gain}, name={self.name!r})"


class BalanceExpert:
    """Saturated PD balance controller around upright: ``u = clip(−(k_p θ + k_d θ̇))``.

    The gains place the linearised closed loop ``θ̈ = (15 − 3k_p) θ − 3k_d θ̇`` well damped. It holds the
    pendulum near the top; far from it the torque saturates and cannot lift the pendulum.

    :param kp: proportional gain (> 5 for stability)
    :param kd: derivative gain
    :param name: name used in logs
    """

    def __init__(self, kp: float = 10.0, kd: float = 2.0, name: str = "pd_balance") -> None:
        self.kp = float(kp)
        self.kd = float(kd)
        self.name = name

    def check_observation_space(self, space: gym.Space) -> None:
        require_box_observation(self.name, space, 3)

    def act(self, obs: np.ndarray) -> np.ndarray:
        theta, theta_dot = pendulum_state(obs)
        u = -(self.kp * theta + self.kd * theta_dot)
        return np.clip(u, -MAX_TORQUE, MAX_TORQUE).astype(np.float32)[:, None]

    def __repr__(self) -> str:
        return f"BalanceExpert(kp={self.kp}, kd={self.kd}, name={self.name!r})"


class SwitchingController:
    """Hand-made switch for reference (not in the pool): balance near the top, swing up elsewhere.

    It shows what a well-chosen mixture of the two experts can reach; MRMEL must learn such a switch.

    :param balance: the balance expert
    :param swing_up: the swing-up expert
    :param angle: switch to ``balance`` when ``|θ| < angle`` (radians)
    :param name: name used in logs
    """

    def __init__(
        self,
        balance: BalanceExpert | None = None,
        swing_up: EnergySwingUpExpert | None = None,
        angle: float = 0.5,
        name: str = "hand_switch",
    ) -> None:
        self.balance = balance if balance is not None else BalanceExpert()
        self.swing_up = swing_up if swing_up is not None else EnergySwingUpExpert()
        self.angle = float(angle)
        self.name = name

    def act(self, obs: np.ndarray) -> np.ndarray:
        theta, _ = pendulum_state(obs)
        near_top = (np.abs(theta) < self.angle)[:, None]
        return np.where(near_top, self.balance.act(obs), self.swing_up.act(obs))


def make_pendulum_experts(bad_expert: bool = True) -> list[Expert]:
    """The pool used by the example and the benchmark.

    :param bad_expert: add ``ConstantExpert(+2)`` (full torque one way) for the gate to reject
    :return: ``[energy_swingup, pd_balance, zero]`` (+ ``const_push``)
    """
    experts: list[Expert] = [EnergySwingUpExpert(), BalanceExpert(), ZeroExpert(1)]
    if bad_expert:
        experts.append(ConstantExpert(MAX_TORQUE, name="const_push"))
    return experts


def rollout_controller(controller: Any, n_episodes: int = 20, seed: int = 0, n_envs: int = 10) -> np.ndarray:
    """Run a controller (anything with a vectorised ``act(obs)``) on ``Pendulum-v1`` and return episode returns.

    :param controller: the fixed controller
    :param n_episodes: number of episodes (rounded up to a multiple of ``n_envs``)
    :param seed: seed of the initial states
    :param n_envs: episodes run side by side
    :return: the returns, shape ``(n_episodes,)``
    """
    envs = gym.make_vec("Pendulum-v1", num_envs=n_envs, vectorization_mode="sync")
    returns: list[np.ndarray] = []
    try:
        for batch in range(-(-n_episodes // n_envs)):
            obs, _ = envs.reset(seed=seed + batch * n_envs)
            total = np.zeros(n_envs)
            done = np.zeros(n_envs, dtype=bool)
            # Pendulum-v1 only truncates (200 steps), so all envs end together.
            while not done.all():
                obs, reward, terminated, truncated, _ = envs.step(np.asarray(controller.act(obs), dtype=np.float32))
                total += reward
                done = terminated | truncated
            returns.append(total)
    finally:
        envs.close()
    return np.concatenate(returns)[:n_episodes]


if __name__ == "__main__":
    pool = [*make_pendulum_experts(), SwitchingController()]
    for expert in pool:
        ret = rollout_controller(expert, n_episodes=100)
        print(f"{expert.name:>16}: return {ret.mean():8.1f} ± {ret.std():6.1f} over {len(ret)} episodes")
