"""Emission models: SUMO's (zero for electric), user functions, and their use in a simulation."""

from __future__ import annotations

import numpy as np
import pytest

from mrmel_sb3.ecodriving.emissions import EmissionInputs, FunctionEmissionModel, SumoEmissionModel
from mrmel_sb3.ecodriving.simulation import make_emission_model


def _inputs(n: int, electric: list[bool], sumo_co2: np.ndarray | None = None) -> EmissionInputs:
    obj = np.array(["passenger"] * n, dtype=object)
    return EmissionInputs(
        speed=np.full(n, 10.0),
        acceleration=np.zeros(n),
        grade=np.zeros(n),
        temperature=np.full(n, 20.0),
        humidity=np.full(n, 50.0),
        electric=np.array(electric),
        vehicle_class=obj,
        fuel=np.array(["gasoline"] * n, dtype=object),
        age=np.full(n, 5.0),
        emission_class=obj,
        step_length=0.5,
        sumo_co2=sumo_co2,
    )


def test_sumo_model_grams_per_step_and_electric_zero():
    model = SumoEmissionModel()
    assert model.uses_sumo_co2
    out = model(_inputs(3, [False, True, False], np.array([2000.0, 2000.0, 500.0])))
    np.testing.assert_allclose(out, [1.0, 0.0, 0.25])  # mg/s * 0.5 s / 1000
    with pytest.raises(ValueError, match="sumo_co2"):
        model(_inputs(1, [False]))


def test_function_model():
    model = FunctionEmissionModel(lambda x: x.speed * 0.1, name="lin")
    np.testing.assert_allclose(model(_inputs(2, [False, True])), [1.0, 0.0])
    keep = FunctionEmissionModel(lambda x: x.speed * 0.1, electric_zero=False)
    np.testing.assert_allclose(keep(_inputs(2, [False, True])), [1.0, 1.0])
    bad = FunctionEmissionModel(lambda x: np.zeros(5), name="bad")
    with pytest.raises(ValueError, match="returned shape"):
        bad(_inputs(2, [False, False]))
    with pytest.raises(ValueError, match="callable"):
        FunctionEmissionModel(3)  # type: ignore[arg-type]


def test_make_emission_model():
    from mrmel_sb3.ecodriving.neuralmoves import NeuralMOVESEmissionModel

    assert isinstance(make_emission_model(None), NeuralMOVESEmissionModel)  # the benchmark's model is the default
    assert isinstance(make_emission_model("sumo"), SumoEmissionModel)
    assert isinstance(make_emission_model(lambda x: x.speed), FunctionEmissionModel)
    with pytest.raises(ValueError, match="emission_model"):
        make_emission_model("moves")


def test_electric_vehicles_emit_nothing_in_simulation(tiny_context, scenario_cache):
    from mrmel_sb3.ecodriving.simulation import SlotSimulation

    ctx = tiny_context.replace(electric_share=0.5, penetration=0.0)
    sim = SlotSimulation([ctx], n_slots=4, horizon=80.0, seed=2, cache_dir=scenario_cache)
    try:
        sim.reset()
        seen_electric = seen_fuel = False
        for _ in range(40):
            sim.step(None)
            electric = sim.vehicles.electric[sim.state.rows]
            assert (sim._emission[electric] == 0.0).all()
            seen_electric |= bool(electric.any())
            seen_fuel |= bool((sim._emission[~electric] > 0).any())
        assert seen_electric and seen_fuel
    finally:
        sim.close()


def test_user_model_drives_the_metrics(tiny_built_scenario):
    from mrmel_sb3.ecodriving.rollout import run_controller

    calls = []

    def constant(x: EmissionInputs) -> np.ndarray:
        calls.append(len(x.speed))
        assert x.sumo_co2 is None and x.temperature.shape == x.speed.shape
        return np.full(len(x.speed), 0.5)

    m = run_controller(tiny_built_scenario, None, seed=0, horizon=90.0, emission_model=constant)
    assert calls and m.throughput > 0
    # non-electric vehicles emit 0.5 g per step over their whole trip
    assert 0 < m.co2_total_per_vehicle <= 0.5 * m.travel_time / 0.5 + 1.0
