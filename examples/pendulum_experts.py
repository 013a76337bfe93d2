"""Hand-written experts for gymnasium's ``Pendulum-v1``: they live in :mod:`mrmel_sb3.experts_pendulum`.

Kept as a module of the examples folder so ``from pendulum_experts import make_pendulum_experts`` (the
example, the benchmark) keeps working. ``python examples/pendulum_experts.py`` prints each expert's
standalone return.
"""

from __future__ import annotations

from mrmel_sb3.experts_pendulum import (
    MAX_TORQUE,
    BalanceExpert,
    EnergySwingUpExpert,
    SwitchingController,
    make_pendulum_experts,
    pendulum_energy,
    pendulum_state,
    rollout_controller,
)

__all__ = [
    "MAX_TORQUE",
    "BalanceExpert",
    "EnergySwingUpExpert",
    "SwitchingController",
    "make_pendulum_experts",
    "pendulum_energy",
    "pendulum_state",
    "rollout_controller",
]


def main(n_episodes: int = 100) -> dict[str, float]:
    """Each expert's standalone return, and the hand-made switching controller's.

    :param n_episodes: episodes per controller
    :return: controller name -> mean return
    """
    returns = {}
    for expert in [*make_pendulum_experts(), SwitchingController()]:
        ret = rollout_controller(expert, n_episodes=n_episodes)
        print(f"{expert.name:>16}: return {ret.mean():8.1f} ± {ret.std():6.1f} over {len(ret)} episodes")
        returns[expert.name] = float(ret.mean())
    return returns


if __name__ == "__main__":
    import argparse

    parser = argparse.ArgumentParser(description="standalone returns of the Pendulum-v1 experts")
    parser.add_argument("--n-episodes", type=int, default=100, help="episodes per controller")
    main(parser.parse_args().n_episodes)
