"""IntersectionZoo's task as its own env builds and measures it: turn rule, demand, drivers, fleet, vehicle set."""

from __future__ import annotations

import configparser
import fnmatch
import math
import subprocess
import xml.etree.ElementTree as ET
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from mrmel_sb3.ecodriving import builder, drivers
from mrmel_sb3.ecodriving.context import (
    MOVES_TYPES,
    ApproachContext,
    ScenarioContext,
    SignalLink,
    SignalPhase,
    SignalPlan,
    VehicleMixEntry,
    emission_class,
)
from mrmel_sb3.ecodriving.datasets import dataset_path
from mrmel_sb3.ecodriving.emissions import EmissionInputs
from mrmel_sb3.ecodriving.intersectionzoo import context_from_intersection
from mrmel_sb3.ecodriving.metrics import MetricsRecorder
from mrmel_sb3.ecodriving.neuralmoves import NeuralMOVESEmissionModel, model_year, moves_inputs

SUBPROCESS_TIMEOUT = 600  # a limit for a hung process on a loaded machine, not a speed check
CITY = Path(__file__).resolve().parents[1] / "fixtures" / "intersectionzoo" / "testville"
ROOT = Path(__file__).resolve().parents[2]


def hand_built(links: dict[str, list[tuple[int, str]]], rule: str = "intersectionzoo") -> ScenarioContext:
    """A context whose approaches and links are given by hand: approach -> [(from lane, exit), ...]."""
    signal_links = tuple(SignalLink(a, "s", lane, to) for a, items in sorted(links.items()) for lane, to in items)
    approaches = tuple(
        ApproachContext(a, lanes=max(lane for lane, _ in items) + 1, length=100.0, speed_limit=13.4)
        for a, items in sorted(links.items())
    )
    plan = SignalPlan((SignalPhase(30.0, "G" * len(signal_links)),), signal_links)
    return ScenarioContext("hand", approaches, plan, turn_rule=rule)


# --- turn rule ----------------------------------------------------------------------------------------


def test_three_exits_get_right_straight_left_by_letter():
    # four legs: from A the exits ordered by (letter - A) mod 4 descending are D, C, B
    c = hand_built({"A": [(0, "B"), (0, "C"), (1, "C"), (1, "D")], "B": [(0, "A")], "C": [(0, "A")], "D": [(0, "A")]})
    shares = c.exit_shares("A")
    assert list(shares) == ["D", "C", "B"] and shares == pytest.approx({"D": 0.1, "C": 0.8, "B": 0.1})


@pytest.mark.parametrize(
    ("links_a", "expected"),
    [
        ([(0, "C"), (0, "B")], {"C": 0.9, "B": 0.1}),  # as many links to each exit: 0.9 to the first
        ([(0, "C"), (1, "C"), (1, "B")], {"C": 0.9, "B": 0.1}),  # the first has more links
        ([(0, "C"), (0, "B"), (1, "B")], {"C": 0.1, "B": 0.9}),  # the second has more links
    ],
)
def test_two_exits_follow_the_link_counts(links_a, expected):
    # three approaches with lanes (n = 3): from A, C ((2 - 0) mod 3 = 2) comes before B (1)
    c = hand_built({"A": links_a, "B": [(0, "A")], "C": [(0, "A")]})
    assert list(c.exit_shares("A")) == list(expected)
    assert c.exit_shares("A") == pytest.approx(expected)


def test_four_or_more_exits_in_proportion_to_the_links():
    c = hand_built({"A": [(0, "B"), (0, "C"), (1, "C"), (1, "D"), (1, "E")], **{x: [(0, "A")] for x in "BCDE"}})
    shares = c.exit_shares("A")
    assert list(shares) == ["E", "D", "C", "B"]
    assert shares == pytest.approx({"E": 0.2, "D": 0.2, "C": 0.4, "B": 0.2})


def test_ties_are_broken_by_a_fixed_order():
    # D is an exit-only leg: with n = 3 approaches with lanes, from B both A and D have key 2; counted over all
    # four legs A (3) comes before D (2), whatever the order of the links
    links = {"A": [(0, "B")], "B": [(0, "C"), (0, "D"), (1, "A")], "C": [(0, "A")]}
    shares = hand_built(links).exit_shares("B")
    assert list(shares) == ["A", "D", "C"] and shares == pytest.approx({"A": 0.1, "D": 0.8, "C": 0.1})
    reordered = {**links, "B": [(1, "A"), (0, "D"), (0, "C")]}
    assert list(hand_built(reordered).exit_shares("B")) == ["A", "D", "C"]


def test_sumo_direction_rule_stays_an_option(tiny_context):
    assert tiny_context.turn_rule == "sumo_direction"
    by_direction = tiny_context.exit_shares("A")
    assert by_direction == pytest.approx({x: s for x, s in zip("DCB", tiny_context.turn_shares)})
    # generated networks run clockwise: IntersectionZoo's rule gives the same exits there
    assert tiny_context.replace(turn_rule="intersectionzoo").exit_shares("A") == pytest.approx(by_direction)
    with pytest.raises(ValueError, match="turn_rule"):
        tiny_context.replace(turn_rule="alphabetical")


@pytest.mark.parametrize(
    ("task", "dominant", "direction"),
    [("0/D", "C", "r"), ("1/B", "A", "r"), ("10/A", "D", "r"), ("0/B", "C", "l"), ("0/A", "C", "s")],
)
def test_dominant_exit_of_real_tasks(task, dominant, direction):
    intersection, approach = task.split("/")
    context = context_from_intersection(dataset_path("salt-lake-city") / intersection)
    assert context.turn_rule == "intersectionzoo"
    shares = context.exit_shares(approach)
    assert max(shares, key=shares.__getitem__) == dominant
    assert context.destinations(approach)[direction] == dominant  # 0_D: the right turn takes 90 %
    old = context.replace(turn_rule="sumo_direction").exit_shares(approach)
    # by SUMO's labels the straight-on exit would dominate: the same only where it is the straight-on one
    assert (max(old, key=old.__getitem__) == dominant) == (direction == "s")


# --- demand -------------------------------------------------------------------------------------------


def test_demand_on_the_lanes_before_the_turn_bay(tmp_path):
    # fixture 2: C has a turn bay (C2TL -> C2TL_intern, one lane more at the stop line): the demand counts the
    # lanes of C2TL only, as IntersectionZoo's
    context = context_from_intersection(CITY / "2", penetration=0.0).replace(task_approach="C")
    horizon = 20_000.0
    built = builder.build_scenario(context, seed=0, horizon=horizon, cache_dir=tmp_path)
    assert built.approach_edges["C"] == ("C2TL", "C2TL_intern")
    root = ET.parse(context.net_file).getroot()
    lanes = {e.get("id"): len(list(e.iter("lane"))) for e in root.iter("edge")}
    assert lanes["C2TL_intern"] == lanes["C2TL"] + 1 == context.approach("C").lanes
    vehicles = list(ET.parse(built.route_file).getroot().iter("vehicle"))
    assert {int(v.get("departLane")) for v in vehicles} == set(range(lanes["C2TL"]))
    expected = context.approach("C").demand * lanes["C2TL"] * horizon / 3600.0
    assert abs(len(vehicles) - expected) < 5 * math.sqrt(expected)
    assert {v.get("departSpeed") for v in vehicles} == {"5"}
    # each (route, lane) stream at demand x feeder share x exit share
    n = len(vehicles)
    by_route = Counter(v.get("route") for v in vehicles)
    for exit_, share in context.exit_shares("C").items():
        for feeder, f_share in (("A", 0.1), ("B", 0.9)):
            assert by_route[f"C{feeder}_{exit_}"] / n == pytest.approx(share * f_share, abs=5 * math.sqrt(0.25 / n))


def test_inflow_mapping_by_name_or_zipped_as_intersectionzoo():
    # fixture 1: B has no lanes, inflows.txt = 1000, 0, 3000, 5000 for A, B, C, D
    by_name = context_from_intersection(CITY / "1")
    zipped = context_from_intersection(CITY / "1", inflow_mapping="intersectionzoo_zip")
    assert [by_name.approach(x).demand for x in "ACD"] == pytest.approx([84.0, 252.0, 420.0])
    assert [zipped.approach(x).demand for x in "ACD"] == pytest.approx([84.0, 0.0, 252.0])
    with pytest.raises(ValueError, match="inflow_mapping"):
        context_from_intersection(CITY / "1", inflow_mapping="zip")


# --- drivers and fleet --------------------------------------------------------------------------------


def test_drivers_package_data():
    mix = drivers.intersectionzoo_vehicle_mix()
    assert len(mix) == 248 and sum(e.share for e in mix) == pytest.approx(1.0)
    share = Counter()
    for e in mix:
        share[e.moves_type] += e.share
    assert share[21] == pytest.approx(0.425, abs=0.005) and share[31] == pytest.approx(0.472, abs=0.005)
    car = drivers.idm_table("car")
    assert car.shape == (2000, 4)
    assert car.mean(axis=0) == pytest.approx([2.204, 0.296, 0.744, 1.665], abs=0.01)  # minGap, tau, accel, decel
    assert (drivers.DATA_DIR / "LICENSE").read_text().startswith("MIT License")
    assert "IntersectionZoo" in (drivers.DATA_DIR / "SOURCE").read_text()
    # shipped with the package: every file matches setup.cfg's package_data
    cfg = configparser.ConfigParser()
    cfg.read(ROOT / "setup.cfg")
    patterns = [p.strip() for p in cfg["options.package_data"]["mrmel_sb3"].split(",")]
    package = ROOT / "mrmel_sb3"
    for f in drivers.DATA_DIR.rglob("*"):
        if f.is_file():
            assert any(fnmatch.fnmatch(str(f.relative_to(package)), p) for p in patterns), f


@pytest.fixture(scope="module")
def real_task(tmp_path_factory):
    context = context_from_intersection(dataset_path("salt-lake-city") / "0").replace(task_approach="A")
    return context, tmp_path_factory.mktemp("cache")


def test_per_trip_human_vtypes_and_the_av_vtype(real_task):
    context, cache = real_task
    built = builder.build_scenario(context.replace(penetration=0.3), seed=0, horizon=2000.0, cache_dir=cache)
    root = ET.parse(built.route_file).getroot()
    declared = {t.get("id"): t.attrib for t in root.iter("vType")}
    vehicles = list(root.iter("vehicle"))
    humans = [v for v in vehicles if not built.vtypes[v.get("type")].is_av]
    avs = [v for v in vehicles if built.vtypes[v.get("type")].is_av]
    assert len(humans) > 500 and len(avs) > 200
    assert len({v.get("type") for v in humans}) == len(humans)  # one vType per human trip
    rows = {k: {tuple(np.round(r, 4)) for r in drivers.idm_table(k)} for k in ("car", "tru", "bus")}
    for v in humans:
        info = built.vtypes[v.get("type")]
        assert info.length == drivers.LENGTHS[info.moves_type]
        assert (info.min_gap, info.tau, info.accel, info.decel) in rows[drivers.IDM_TABLE[info.moves_type]]
        attrs = declared[v.get("type")]
        assert attrs["speedFactor"] == "1" and "speedDev" not in attrs and attrs["vClass"] == "passenger"
    for v in avs:
        info = built.vtypes[v.get("type")]
        assert (info.accel, info.decel, info.tau, info.min_gap, info.length) == (2.6, 4.5, 1.0, 2.0, 5.0)
        assert "speedDev" not in declared[v.get("type")]  # RL_VEHICLE keeps SUMO's speedDev
    types = Counter(built.vtypes[v.get("type")].moves_type for v in vehicles)
    n = len(vehicles)
    assert types[21] / n == pytest.approx(0.425, abs=5 * math.sqrt(0.25 / n))
    assert types[31] / n == pytest.approx(0.472, abs=5 * math.sqrt(0.25 / n))
    # common random numbers: the same human drivers at every penetration
    base = builder.build_scenario(context.replace(penetration=0.0), seed=0, horizon=2000.0, cache_dir=cache)
    for v in humans[:50]:
        assert base.vtypes[v.get("type")] == built.vtypes[v.get("type")]


def test_hbefa_classes_of_moves_types_are_accepted_by_sumo(real_task, tmp_path):
    from mrmel_sb3.ecodriving.sumo_home import sumo_binary

    context, cache = real_task
    assert emission_class("passenger", "gasoline", 3, moves_type=21) == "HBEFA4/PC_petrol_Euro-6ab"  # 2016
    assert emission_class("passenger", "diesel", 0, moves_type=31) == "HBEFA4/LCV_diesel_N1-II_Euro-6ab"
    assert emission_class("delivery", "gasoline", 12, moves_type=32) == "HBEFA4/LCV_petrol_N1-III_Euro-4"
    assert emission_class("bus", "gasoline", 30, moves_type=42).startswith("HBEFA4/UBus_Std_gt15-18t_Euro-")
    mix = drivers.intersectionzoo_vehicle_mix()
    classes = sorted({emission_class(e.vehicle_class, e.fuel, e.age, moves_type=e.moves_type) for e in mix})
    built = builder.build_scenario(context, seed=0, horizon=10.0, cache_dir=cache)
    lines = ["<routes>"] + [f'<vType id="t{i}" emissionClass="{c}"/>' for i, c in enumerate(classes)]
    lines += [
        f'<vehicle id="v{i}" type="t{i}" depart="0"><route edges="A2TL TL2C"/></vehicle>' for i in range(len(classes))
    ]
    route_file = tmp_path / "classes.rou.xml"
    route_file.write_text("\n".join(lines) + "\n</routes>\n")
    result = subprocess.run(
        [sumo_binary("sumo"), "-n", str(built.net_file), "-r", str(route_file), "--end", "2", "--no-step-log", "true"],
        capture_output=True, text=True, timeout=SUBPROCESS_TIMEOUT,
    )  # fmt: skip
    assert result.returncode == 0 and "Error" not in result.stderr, result.stderr


def test_neuralmoves_uses_each_vehicles_moves_type():
    model = NeuralMOVESEmissionModel()
    n = 6
    speed, accel = np.array([0.0, 5.0, 10.0, 13.4, 8.0, 3.0]), np.array([0.0, 1.0, 0.0, -0.5, 0.3, 0.0])
    source = np.array([21, 31, 32, 42, 0, 31])
    inputs = EmissionInputs(
        speed=speed, acceleration=accel, grade=np.zeros(n), temperature=np.full(n, 20.0), humidity=np.full(n, 46.0),
        electric=np.zeros(n, bool),
        vehicle_class=np.array(["passenger"] * 3 + ["bus", "delivery", "passenger"], object),
        fuel=np.array(["gasoline"] * 3 + ["diesel", "gasoline", "gasoline"], object), age=np.array([0, 3, 10, 2, 5, 3]),
        emission_class=np.array([""] * n, object), step_length=0.5, source_type=source,
    )  # fmt: skip
    out = model(inputs)
    x = moves_inputs(speed, accel, np.zeros(n), np.full(n, 20.0), np.full(n, 46.0))
    weights = model.weights
    for i in range(n):
        moves_type = int(source[i]) or 32  # 0: by the class (delivery -> 32)
        fuel = "diesel" if inputs.fuel[i] == "diesel" else "gas"
        net = weights.index(fuel, int(model_year(inputs.age[i])), moves_type)
        raw = float(weights.rate(net, x[i : i + 1])[0])
        floor = model.idling_rates(x[i, 3], x[i, 4])[net]
        assert out[i] == pytest.approx(max(raw, floor, 0.0) * 0.5)
    assert out[1] != model(EmissionInputs(**{**inputs.__dict__, "source_type": None}))[1]  # 31 is not 21
    with pytest.raises(ValueError, match="source_type"):
        model(EmissionInputs(**{**inputs.__dict__, "source_type": np.array([21, 99, 21, 21, 21, 21])}))
    assert set(MOVES_TYPES) <= {k[2] for k in weights.keys}


def test_vehicle_mix_entries_with_a_moves_type():
    assert VehicleMixEntry("bus", "gasoline", 3, 1.0, moves_type=42).fuel == "gasoline"
    with pytest.raises(ValueError, match="fuel"):
        VehicleMixEntry("bus", "gasoline", 3, 1.0)
    with pytest.raises(ValueError, match="moves_type"):
        VehicleMixEntry("passenger", "gasoline", 3, 1.0, moves_type=32)


# --- what the metrics count ---------------------------------------------------------------------------


def test_vehicle_set_excludes_only_vehicles_in_the_control_region_during_the_warmup():
    rec = MetricsRecorder("x", seed=0, horizon=100.0, warmup=10.0, step_length=0.5, by_region=True)
    for row in range(3):
        rec.on_departed(row, 5.0, warm=True, is_av=False)
    rows = np.arange(3)
    # warm-up step: row 0 in the control region, rows 1 and 2 still on the feeders
    rec.on_step(rows, np.zeros(3), np.ones(3), np.array([True, False, False]), True, np.array([True, False, False]))
    for speed in (0.5, 2.0, 3.0):
        rec.on_step(rows, np.full(3, speed), np.ones(3), np.ones(3, bool), False, np.array([True, True, False]))
    for row in rows:
        rec.on_arrived(int(row), 50.0)
    m = rec.finish(60.0, gridlock=False)
    assert m.throughput == 2  # rows 1 and 2: departed in the warm-up but outside the control region then
    assert m.control_time == pytest.approx((3 + 0) * 0.5 / 2)  # row 1: three steps in the region, row 2: none
    assert m.stopped_time == pytest.approx(1 * 0.5 / 2)  # row 1 below 1 m/s once
    assert m.co2_per_vehicle == pytest.approx(3.0)


def test_gridlock_counts_the_avs_in_the_control_region(tiny_built_scenario, monkeypatch):
    from mrmel_sb3.ecodriving import simulation

    monkeypatch.setattr(simulation, "GRIDLOCK_VEHICLES", 0)
    monkeypatch.setattr(simulation, "GRIDLOCK_SPEED", 100.0)  # any speed is a jam
    ends = {}
    for penetration in (0.0, 1.0):
        sim = simulation.SlotSimulation([tiny_built_scenario.context], n_slots=64, horizon=60.0, seed=0,
                                        auto_restart=False, penetration=penetration)  # fmt: skip
        try:
            sim.reset(episode_seed=0)
            while not sim.finished:
                _, _, _, infos = sim.step(None)
            ends[penetration] = infos[0]["sim_episode"]
        finally:
            sim.close()
    assert not ends[0.0].gridlock and ends[0.0].end_time == pytest.approx(60.0)  # no agent: never a gridlock
    assert ends[1.0].gridlock and ends[1.0].end_time < 60.0


# --- caches of older builders -------------------------------------------------------------------------


def test_caches_of_an_older_builder_are_not_reused(tiny_context, tmp_path, monkeypatch):
    assert builder.BUILDER_VERSION >= 4
    new = builder.build_scenario(tiny_context, seed=0, horizon=30.0, cache_dir=tmp_path)
    key = builder.network_key(tiny_context)
    monkeypatch.setattr(builder, "BUILDER_VERSION", 3)
    old = builder.build_scenario(tiny_context, seed=0, horizon=30.0, cache_dir=tmp_path)
    assert old.route_file != new.route_file and builder.network_key(tiny_context) != key
    assert old.net_file != new.net_file


def test_gathered_and_grouped_forwards_agree(monkeypatch):
    from mrmel_sb3.ecodriving import neuralmoves

    rng = np.random.default_rng(0)
    mix = drivers.intersectionzoo_vehicle_mix()
    n = 300
    fleet = [mix[i] for i in rng.choice(len(mix), n, p=[e.share for e in mix])]
    inputs = EmissionInputs(
        speed=rng.uniform(0, 15, n), acceleration=rng.uniform(-3, 3, n), grade=rng.uniform(-0.1, 0.1, n),
        temperature=np.full(n, 20.0), humidity=np.full(n, 46.0), electric=rng.random(n) < 0.1,
        vehicle_class=np.array([e.vehicle_class for e in fleet], object),
        fuel=np.array([e.fuel for e in fleet], object), age=np.array([e.age for e in fleet], float),
        emission_class=np.array([""] * n, object), step_length=0.5,
        source_type=np.array([e.moves_type for e in fleet]),
    )  # fmt: skip
    model = NeuralMOVESEmissionModel()
    gathered = model(inputs)
    monkeypatch.setattr(neuralmoves, "GROUPED_NETWORKS", 1000)
    np.testing.assert_allclose(model(inputs), gathered, rtol=1e-12, atol=1e-12)
    assert (gathered[inputs.electric] == 0).all() and (gathered > 0).sum() > 250
