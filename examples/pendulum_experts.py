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

if __name__ == "__main__":
    for expert in [*make_pendulum_experts(), SwitchingController()]:
        ret = rollout_controller(expert, n_episodes=100)
        print(f"{expert.name:>16}: return {ret.mean():8.1f} ± {ret.std():6.1f} over {len(ret)} episodes")
