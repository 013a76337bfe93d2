"""Scenario context: validation, serialisation, hashing, signal-plan arithmetic."""

from __future__ import annotations

import json
import re
import subprocess
import sys
import textwrap
from dataclasses import replace

import pytest

from mrmel_sb3.ecodriving.context import (
    ApproachContext,
    ScenarioContext,
    SignalLink,
    SignalPhase,
    SignalPlan,
    VehicleMixEntry,
    make_context,
    standard_links,
    standard_signal_plan,
    turn_target,
)


def _approach(**changes):
    base = {"name": "A", "lanes": 2, "length": 200.0, "speed_limit": 13.4, "grade": 0.0, "demand": 300.0}
    base.update(changes)
    return ApproachContext(**base)


def _assert_one_line(error: pytest.ExceptionInfo, *words: str) -> None:
    message = str(error.value)
    assert "\n" not in message
    for word in words:
        assert word in message, message


@pytest.mark.parametrize(
    ("field", "value", "allowed"),
    [
        ("name", "Z", "A, B, C, D, E, F, G, H"),
        ("lanes", 0, "1..6"),
        ("lanes", 2.5, "1..6"),
        ("length", 5.0, "[20.0, 1000.0]"),
        ("speed_limit", 80.0, "[1.0, 45.0]"),
        ("grade", 0.5, "[-0.2, 0.2]"),
        ("demand", -1.0, "[0.0, 1800.0]"),
        ("demand", float("nan"), "finite"),
    ],
)
def test_approach_validation_names_field(field, value, allowed):
    with pytest.raises(ValueError, match=re.escape(f"{field}=")) as error:
        _approach(**{field: value})
    _assert_one_line(error, f"{field}=", allowed)


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("penetration", 1.5),
        ("penetration", -0.1),
        ("temperature", 99.0),
        ("humidity", -5.0),
        ("electric_share", 2.0),
        ("turn_shares", (0.5, 0.5, 0.5)),
        ("turn_shares", (0.5, 0.5)),
        ("latitude", 123.0),
        ("name", ""),
    ],
)
def test_context_validation_names_field(tiny_context, field, value):
    with pytest.raises(ValueError, match=re.escape(field)) as error:
        tiny_context.replace(**{field: value})
    _assert_one_line(error, field)


def test_context_structure_errors(tiny_context):
    a, b, c, d = tiny_context.approaches
    with pytest.raises(ValueError, match=re.escape("approaches")) as error:
        make_context("two", (a, b))
    _assert_one_line(error, "approaches", "3 or 4")
    with pytest.raises(ValueError, match=re.escape("sorted")) as error:
        replace(tiny_context, approaches=(b, a, c, d))
    _assert_one_line(error, "sorted")
    # a link from a lane the approach does not have
    narrow = replace(a, lanes=1)
    with pytest.raises(ValueError, match=re.escape("from_lane")) as error:
        replace(tiny_context, approaches=(narrow, b, c, d))
    _assert_one_line(error, "from_lane", "approach A has 1 lanes")


def test_vehicle_mix_validation(tiny_context):
    with pytest.raises(ValueError, match=re.escape("fuel='gasoline'")) as error:
        VehicleMixEntry("truck", "gasoline", 5, 1.0)
    _assert_one_line(error, "fuel='gasoline'", "diesel")
    with pytest.raises(ValueError, match=re.escape("vehicle_class")) as error:
        VehicleMixEntry("spaceship", "diesel", 5, 1.0)
    _assert_one_line(error, "vehicle_class", "passenger")
    with pytest.raises(ValueError, match=re.escape("age=99")) as error:
        VehicleMixEntry("passenger", "diesel", 99, 1.0)
    _assert_one_line(error, "age=99", "0..40")
    with pytest.raises(ValueError, match=re.escape("vehicle_mix")) as error:
        tiny_context.replace(vehicle_mix=(VehicleMixEntry("passenger", "diesel", 5, 0.5),))
    _assert_one_line(error, "vehicle_mix", "sum to 1")


def test_signal_validation():
    link = SignalLink("A", "s", 0, "C", 0)
    with pytest.raises(ValueError, match=re.escape("state=")) as error:
        SignalPhase(10.0, "GxG")
    _assert_one_line(error, "state=")
    with pytest.raises(ValueError, match=re.escape("duration=0.0")) as error:
        SignalPhase(0.0, "G")
    _assert_one_line(error, "duration=0.0")
    with pytest.raises(ValueError, match=re.escape("phases[0].state")) as error:
        SignalPlan((SignalPhase(10.0, "GG"),), (link,))
    _assert_one_line(error, "phases[0].state", "number of links (1)")
    with pytest.raises(ValueError, match=re.escape("offset=10.0")) as error:
        SignalPlan((SignalPhase(10.0, "G"),), (link,), offset=10.0)
    _assert_one_line(error, "offset=10.0")
    with pytest.raises(ValueError, match=re.escape("direction='x'")) as error:
        SignalLink("A", "x", 0, "C", 0)
    _assert_one_line(error, "direction='x'")


def test_access_and_destinations(tiny_context):
    assert tiny_context.approach_names == ("A", "B", "C", "D")
    assert tiny_context.approach("B").lanes == 1
    with pytest.raises(ValueError, match=re.escape("'E'")) as error:
        tiny_context.approach("E")
    _assert_one_line(error, "'E'", "A, B, C, D")
    # IntersectionZoo orientation: A north, clockwise; from A, right is D, straight C, left B
    assert tiny_context.destinations("A") == {"r": "D", "s": "C", "l": "B"}
    assert [turn_target("B", d) for d in "rsl"] == ["A", "D", "C"]


def test_green_and_red_times():
    links = (SignalLink("A", "s", 0, "C", 0), SignalLink("A", "l", 0, "B", 0), SignalLink("B", "s", 0, "D", 0))
    phases = (
        SignalPhase(30.0, "Ggr"),
        SignalPhase(3.0, "yyr"),
        SignalPhase(10.0, "rGr"),
        SignalPhase(3.0, "ryr"),
        SignalPhase(20.0, "rrG"),
        SignalPhase(4.0, "rry"),
    )
    plan = SignalPlan(phases, links, offset=5.0)
    assert plan.cycle == 70.0
    assert plan.green_time("A") == 40.0
    assert plan.green_time("A", "s") == 30.0
    assert plan.yellow_time("A") == 6.0
    assert plan.red_time("A") == 24.0
    assert plan.green_time("B") == 20.0 and plan.red_time("B") == 46.0
    for approach in ("A", "B"):
        assert plan.green_time(approach) + plan.yellow_time(approach) + plan.red_time(approach) == plan.cycle
    # phase_at: program time = (t - offset) mod cycle; at a switch SUMO still shows the ending phase
    assert plan.phase_at(0.0) == (4, 1.0)
    assert plan.phase_at(5.0) == (5, 0.0)
    assert plan.phase_at(5.5) == (0, 29.5)
    assert plan.phase_at(40.0) == (2, 8.0)


def test_roundtrip_json_and_hash(tiny_context):
    data = json.loads(json.dumps(tiny_context.to_dict()))
    again = ScenarioContext.from_dict(data)
    assert again == tiny_context
    assert again.content_hash() == tiny_context.content_hash()
    assert len(tiny_context.content_hash()) == 16
    assert tiny_context.replace(penetration=0.9).content_hash() != tiny_context.content_hash()
    with pytest.raises(ValueError, match=re.escape("colour")) as error:
        ScenarioContext.from_dict({**data, "colour": "red"})
    _assert_one_line(error, "colour")
    broken = dict(data)
    del broken["signal"]
    with pytest.raises(ValueError, match=re.escape("malformed")) as error:
        ScenarioContext.from_dict(broken)
    _assert_one_line(error, "malformed")


def test_hash_is_stable_across_processes(tiny_context):
    # Python's str hash is salted per process; the content hash must not be
    code = textwrap.dedent(
        """
        import json, sys
        from mrmel_sb3.ecodriving.context import ScenarioContext
        print(ScenarioContext.from_dict(json.loads(sys.stdin.read())).content_hash())
        """
    )
    out = subprocess.run(
        [sys.executable, "-c", code],
        input=json.dumps(tiny_context.to_dict()),
        capture_output=True,
        text=True,
        check=True,
    )
    assert out.stdout.strip() == tiny_context.content_hash()


def test_network_key_ignores_demand_only(tiny_context):
    key = tiny_context.network_key()
    busier = tuple(replace(a, demand=a.demand + 100) for a in tiny_context.approaches)
    assert tiny_context.replace(approaches=busier, penetration=1.0, temperature=30.0).network_key() == key
    longer = (replace(tiny_context.approaches[0], length=160.0), *tiny_context.approaches[1:])
    assert tiny_context.replace(approaches=longer).network_key() != key


@pytest.mark.parametrize("n_green", [2, 3, 4])
@pytest.mark.parametrize("missing", [None, "A", "B", "C", "D"])
def test_standard_plan_every_layout(n_green, missing):
    approaches = [_approach(name=n, lanes=lanes) for n, lanes in zip("ABCD", (1, 2, 3, 4)) if n != missing]
    plan = standard_signal_plan(approaches, cycle=77.0, n_green_phases=n_green, offset=12.0)
    present = {a.name for a in approaches}
    assert plan.cycle == 77.0 and plan.offset == 12.0
    assert all(link.to_approach in present for link in plan.links)
    assert plan.links == standard_links({a.name: a.lanes for a in approaches})
    for a in approaches:
        assert plan.green_time(a.name) >= 5.0
        assert plan.link_indices(a.name, "s") or missing is not None
    # every green phase is followed by an all-yellow-or-red phase of 3 s
    assert all(p.duration == 3.0 and "G" not in p.state for p in plan.phases[1::2])
    context = ScenarioContext("layout", tuple(approaches), plan)
    assert context.green_time(approaches[0].name) > 0


def test_standard_plan_errors():
    approaches = [_approach(name=n) for n in "ABCD"]
    with pytest.raises(ValueError, match=re.escape("n_green_phases=5")) as error:
        standard_signal_plan(approaches, cycle=60.0, n_green_phases=5)
    _assert_one_line(error, "n_green_phases=5")
    with pytest.raises(ValueError, match=re.escape("cycle=20.0")) as error:
        standard_signal_plan(approaches, cycle=20.0, n_green_phases=4)
    _assert_one_line(error, "cycle=20.0")


def test_wrong_types_are_refused(tiny_context):
    with pytest.raises(ValueError, match=re.escape("signal is a dict")) as error:
        tiny_context.replace(signal=tiny_context.to_dict()["signal"])
    _assert_one_line(error, "signal is a dict", "SignalPlan")
    with pytest.raises(ValueError, match=re.escape("approaches[0] is a dict")) as error:
        tiny_context.replace(approaches=[a.__dict__ for a in tiny_context.approaches])
    _assert_one_line(error, "approaches[0] is a dict")


def test_partial_turns_count_as_turns():
    approaches = tuple(_approach(name=n, lanes=1) for n in "ABC")
    links = (
        SignalLink("A", "L", 0, "B", 0),
        SignalLink("A", "s", 0, "C", 0),
        SignalLink("B", "R", 0, "A", 0),
        SignalLink("C", "s", 0, "A", 0),
        SignalLink("C", "t", 0, "C", 0),
    )
    plan = SignalPlan((SignalPhase(30.0, "GGrGG"), SignalPhase(30.0, "rrGrr")), links)
    context = ScenarioContext("skewed", approaches, plan)
    assert context.destinations("A") == {"l": "B", "s": "C"}
    assert context.destinations("B") == {"r": "A"}
    assert context.destinations("C") == {"s": "A"}
