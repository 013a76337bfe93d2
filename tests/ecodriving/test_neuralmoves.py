"""NeuralMOVES emission model: hand-computed points, idling floor, electric vehicles, grouping, simulation, names."""

from __future__ import annotations

import math
import pickle

import numpy as np
import pytest

from mrmel_sb3.ecodriving.emissions import EmissionInputs
from mrmel_sb3.ecodriving.neuralmoves import WEIGHTS_FILE, NeuralMOVESEmissionModel, model_year
from mrmel_sb3.ecodriving.simulation import make_emission_model


def _raw_network(fuel: str, year: int, source_type: int) -> tuple[np.ndarray, ...]:
    """One network's weights read straight from the packaged file, no code of the module involved."""
    with np.load(WEIGHTS_FILE) as data:
        i = int(
            np.flatnonzero(
                (data["fuel"] == fuel) & (data["model_year"] == year) & (data["source_type"] == source_type)
            )[0]
        )
        return tuple(
            data[k][i].astype(np.float64) for k in ("layer1_weight", "layer1_bias", "layer2_weight", "layer2_bias")
        )


def _by_hand(net: tuple[np.ndarray, ...], x: list[float]) -> float:
    w1, b1, w2, b2 = net
    return float(np.tanh(w1 @ np.array(x) + b1) @ w2 + b2)


def _inputs(
    speed: list[float],
    accel: list[float],
    grade: list[float] | None = None,
    vehicle_class: list[str] | None = None,
    fuel: list[str] | None = None,
    age: list[float] | None = None,
    electric: list[bool] | None = None,
    temperature: list[float] | float = 20.0,
    humidity: list[float] | float = 46.0,
) -> EmissionInputs:
    n = len(speed)
    return EmissionInputs(
        speed=np.array(speed, dtype=np.float64),
        acceleration=np.array(accel, dtype=np.float64),
        grade=np.zeros(n) if grade is None else np.array(grade, dtype=np.float64),
        temperature=np.broadcast_to(np.asarray(temperature, dtype=np.float64), (n,)).copy(),
        humidity=np.broadcast_to(np.asarray(humidity, dtype=np.float64), (n,)).copy(),
        electric=np.zeros(n, bool) if electric is None else np.array(electric, dtype=bool),
        vehicle_class=np.array(vehicle_class or ["passenger"] * n, dtype=object),
        fuel=np.array(fuel or ["gasoline"] * n, dtype=object),
        age=np.full(n, 5.0) if age is None else np.array(age, dtype=np.float64),
        emission_class=np.array([""] * n, dtype=object),
        step_length=0.5,
    )


def test_model_year_from_age():
    np.testing.assert_array_equal(model_year(np.array([0, 1, 5, 10, 11, 30])), [2019, 2018, 2014, 2009, 2009, 2009])


def test_hand_computed_points_of_one_network():
    net = _raw_network("gas", 2014, 21)  # gasoline passenger car of age 5
    floor = max(_by_hand(net, [0.0, 0.0, 0.0, 68.0, 46.0]), 0.0)  # 20 °C = 68 °F
    model = NeuralMOVESEmissionModel()
    # raw values -> rounded inputs: speed and acceleration to 0.1, grade in degrees to a multiple of 5,
    # 20 °C -> 68 °F, humidity to an integer
    cases = [
        ((12.04, 0.96, 0.02, 20.0, 46.4), [12.0, 1.0, 0.0, 68.0, 46.0]),  # atan(0.02) = 1.1 deg -> 0
        ((8.0, 0.5, 0.1, 20.0, 46.0), [8.0, 0.5, 5.0, 68.0, 46.0]),  # atan(0.1) = 5.7 deg -> 5
        ((14.0, 2.04, -0.1, 30.0, 60.2), [14.0, 2.0, -5.0, 86.0, 60.0]),
    ]
    for (v, a, g, t, h), x in cases:
        expected = max(_by_hand(net, x), floor) * 0.5
        got = model(_inputs([v], [a], [g], temperature=t, humidity=h))
        assert got[0] == pytest.approx(expected, rel=1e-12), (v, a, g, t, h)
        assert expected > 0.5  # accelerating: well above the floor, so the network itself was checked
    # percent grade (MOVES' unit): 0.1 rise/run = 10 %
    pct = NeuralMOVESEmissionModel(grade_unit="percent")(_inputs([8.0], [0.5], [0.1], temperature=20.0))
    assert pct[0] == pytest.approx(max(_by_hand(net, [8.0, 0.5, 10.0, 68.0, 46.0]), floor) * 0.5, rel=1e-12)


def test_idling_floor_is_the_network_at_rest():
    net = _raw_network("gas", 2014, 21)
    rest = _by_hand(net, [0.0, 0.0, 0.0, 68.0, 46.0])
    cruise = _by_hand(net, [10.0, 0.0, 0.0, 68.0, 46.0])
    assert rest > 0 and cruise < rest  # this network dips below its idling value when cruising at 10 m/s
    model = NeuralMOVESEmissionModel()
    np.testing.assert_allclose(model.rate(_inputs([0.0, 10.0], [0.0, 0.0])), [rest, rest], rtol=1e-12)
    unfloored = NeuralMOVESEmissionModel(idling_floor=False)
    np.testing.assert_allclose(unfloored.rate(_inputs([0.0, 10.0], [0.0, 0.0])), [rest, max(cruise, 0.0)], rtol=1e-12)
    # a network whose own idling value is negative gets a floor of 0, never a negative emission
    bus = _raw_network("diesel", 2019, 42)  # a diesel bus of age 0
    assert _by_hand(bus, [0.0, 0.0, 0.0, 68.0, 46.0]) < 0
    out = model(_inputs([0.0], [0.0], vehicle_class=["bus"], fuel=["diesel"], age=[0.0]))
    assert out[0] == 0.0


def test_electric_vehicles_emit_zero():
    model = NeuralMOVESEmissionModel()
    out = model(
        _inputs(
            [10.0, 10.0, 10.0], [1.0, 1.0, 1.0], fuel=["gasoline", "electric", "diesel"], electric=[False, True, True]
        )
    )
    assert out[0] > 0 and out[1] == 0.0 and out[2] == 0.0


def test_grouping_equals_per_vehicle_evaluation():
    rng = np.random.default_rng(0)
    n = 300
    classes = rng.choice(["passenger", "delivery", "truck", "bus"], n)
    fuel = np.where(np.isin(classes, ["truck", "bus"]), "diesel", rng.choice(["gasoline", "diesel"], n))
    electric = rng.random(n) < 0.1
    fuel = np.where(electric, "electric", fuel)
    inputs = _inputs(
        list(rng.uniform(0, 20, n)),
        list(rng.uniform(-3, 3, n)),
        list(rng.uniform(-0.11, 0.11, n)),
        vehicle_class=list(classes),
        fuel=list(fuel),
        age=list(rng.integers(0, 15, n).astype(float)),
        electric=list(electric),
        temperature=list(rng.choice([5.0, 20.0, 33.0], n)),  # several weather conditions: several floors
        humidity=list(rng.choice([30.0, 70.0], n)),
    )
    model = NeuralMOVESEmissionModel()
    together = model(inputs)
    alone = np.array([NeuralMOVESEmissionModel()(_slice(inputs, i))[0] for i in range(n)])
    np.testing.assert_allclose(together, alone, rtol=1e-12, atol=1e-15)
    assert (together >= 0).all() and (together[electric] == 0).all() and (together[~electric] > 0).any()


def _slice(x: EmissionInputs, i: int) -> EmissionInputs:
    fields = {k: v[i : i + 1] if isinstance(v, np.ndarray) else v for k, v in vars(x).items()}
    return EmissionInputs(**fields)


def test_make_by_name_and_pickle():
    model = make_emission_model("neuralmoves")
    assert isinstance(model, NeuralMOVESEmissionModel) and model.name == "neuralmoves" and not model.uses_sumo_co2
    model(_inputs([5.0], [0.5]))
    copy = pickle.loads(pickle.dumps(model))
    assert copy._weights is None  # the weights are reloaded, not shipped
    np.testing.assert_array_equal(copy(_inputs([5.0], [0.5])), model(_inputs([5.0], [0.5])))


def test_bad_names_give_one_line_errors():
    from mrmel_sb3.experiments.config import ConfigError, EnvSection

    cases = [
        (lambda: make_emission_model("moves"), "'moves'"),
        (lambda: EnvSection(emission_model="moves").validate("env"), "env.emission_model='moves'"),
        (lambda: NeuralMOVESEmissionModel(grade_unit="radian"), "'radian'"),
        (lambda: NeuralMOVESEmissionModel()(_inputs([1.0], [0.0], vehicle_class=["tram"])), "vehicle_class='tram'"),
        (lambda: NeuralMOVESEmissionModel()(_inputs([1.0], [0.0], fuel=["hydrogen"])), "fuel='hydrogen'"),
    ]
    for call, named in cases:
        with pytest.raises(ValueError) as err:
            call()
        message = str(err.value)
        assert named in message and "allowed" in message and "\n" not in message, message
    with pytest.raises(ConfigError, match=r"env\.emission_model='hbefa' is invalid; allowed"):
        EnvSection(emission_model="hbefa").validate("env")
    EnvSection(emission_model="neuralmoves").validate("env")


def test_runs_in_a_real_simulation(tiny_built_scenario):
    from mrmel_sb3.ecodriving.rollout import run_controller

    moves = run_controller(tiny_built_scenario, "glosa", seed=0, horizon=90.0, emission_model="neuralmoves")
    sumo = run_controller(tiny_built_scenario, "glosa", seed=0, horizon=90.0, emission_model="sumo")
    assert moves.throughput == sumo.throughput > 0  # the emission model does not change the traffic
    assert math.isfinite(moves.co2_per_vehicle) and moves.co2_per_vehicle > 0
    assert moves.co2_per_vehicle != sumo.co2_per_vehicle


def test_selected_by_name_in_cli_and_eval_tasks():
    from mrmel_sb3.experiments.cli import _parser
    from mrmel_sb3.experiments.evaluation import EvalTask

    args = _parser().parse_args(["evaluate", "glosa", "--emission-model", "neuralmoves", "--out", "x.csv"])
    assert args.emission_model == "neuralmoves"
    task = EvalTask("glosa", "c", 0, {}, 0.3, 0, 100.0, 25.0, "glosa", emission_model="neuralmoves")
    assert task.emission_model == "neuralmoves"
    with pytest.raises(ValueError, match=r"emission_model='moves' is invalid; allowed: \['neuralmoves', 'sumo'\]"):
        EvalTask("glosa", "c", 0, {}, 0.3, 0, 100.0, 25.0, "glosa", emission_model="moves")
