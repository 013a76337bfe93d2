"""Same scenario, seed and controller -> identical metrics and trajectories."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("libsumo")

from mrmel_sb3.ecodriving.experts import GLOSAExpert
from mrmel_sb3.ecodriving.rollout import run_controller
from mrmel_sb3.ecodriving.simulation import SlotSimulation


@pytest.mark.parametrize("controller", ["idm", "glosa", None])
def test_same_seed_same_metrics(tiny_context, scenario_cache, controller):
    ctx = tiny_context.replace(penetration=0.5)
    a = run_controller(ctx, controller, seed=7, horizon=120.0, cache_dir=scenario_cache)
    b = run_controller(ctx, controller, seed=7, horizon=120.0, cache_dir=scenario_cache)
    assert a == b


def test_other_seed_other_metrics(tiny_context, scenario_cache):
    a = run_controller(tiny_context, "idm", seed=7, horizon=120.0, cache_dir=scenario_cache)
    b = run_controller(tiny_context, "idm", seed=8, horizon=120.0, cache_dir=scenario_cache)
    assert a != b


def test_same_seed_same_trajectory(tiny_context, scenario_cache):
    """Observations, rewards (with the random fleet sharing) and the scenario draws repeat exactly."""
    scenarios = [tiny_context.replace(penetration=1.0), tiny_context.replace(penetration=0.5, name="tiny-b")]

    def rollout() -> tuple[list[np.ndarray], list[str]]:
        sim = SlotSimulation(scenarios, n_slots=8, horizon=50.0, seed=11, cache_dir=scenario_cache)
        glosa = GLOSAExpert(sim.layout)
        out, names = [], []
        try:
            obs = sim.reset()
            names.append(sim.context.name)
            for _ in range(110):  # two sim episodes and a bit
                obs, rewards, dones, infos = sim.step(glosa.act(obs))
                out += [obs, rewards, dones]
                if "sim_episode" in infos[0]:
                    names.append(sim.context.name)
        finally:
            sim.close()
        return out, names

    first, names_a = rollout()
    second, names_b = rollout()
    assert names_a == names_b and len(names_a) >= 3
    for x, y in zip(first, second):
        np.testing.assert_array_equal(x, y)
