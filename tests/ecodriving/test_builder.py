"""Network and demand builder: real netconvert, real SUMO runs, caching, demand statistics."""

from __future__ import annotations

import itertools
import math
import os
import subprocess
import sys
import textwrap
import xml.etree.ElementTree as ET
from collections import Counter
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace
from pathlib import Path

import pytest

pytest.importorskip("sumo")

from mrmel_sb3.ecodriving import builder
from mrmel_sb3.ecodriving.builder import (
    BuiltScenario,
    build_scenario,
    emission_class,
    make_vtypes,
)
from mrmel_sb3.ecodriving.context import (
    AGE_RANGE,
    FUELS,
    ApproachContext,
    VehicleMixEntry,
    make_context,
)
from mrmel_sb3.ecodriving.sumo_home import ensure_sumo_home, sumo_binary

#: seconds a child process may take: a limit for a hung process on a loaded 2-core machine, not a speed check
SUBPROCESS_TIMEOUT = 600


def run_sumo(built: BuiltScenario, tmp_path: Path, end: float = 200.0, extra: list[str] | None = None) -> list[dict]:
    """Run the ``sumo`` binary on a built scenario; return the tripinfos of arrived vehicles."""
    tripinfo = tmp_path / f"tripinfo-{built.seed}-{os.getpid()}.xml"
    cmd = [
        sumo_binary("sumo"),
        *built.sumo_args(),
        "--step-length",
        "0.5",
        "--time-to-teleport",
        "-1",
        "--end",
        str(end),
        "--no-step-log",
        "true",
        "--no-warnings",
        "true",
        "--tripinfo-output",
        str(tripinfo),
        *(extra or []),
    ]
    result = subprocess.run(cmd, capture_output=True, text=True, timeout=SUBPROCESS_TIMEOUT)
    assert result.returncode == 0, result.stderr
    assert "Error" not in result.stderr, result.stderr
    return [dict(t.attrib) for t in ET.parse(tripinfo).getroot().iter("tripinfo")]


def vehicles(route_file: Path) -> list[dict]:
    return [dict(v.attrib) for v in ET.parse(route_file).getroot().iter("vehicle")]


def test_tiny_scenario_files_and_topology(tiny_built_scenario):
    built = tiny_built_scenario
    assert built.net_file.is_file() and built.route_file.is_file()
    assert built.tl_id == "TL" and built.seed == 0 and built.horizon == 300.0
    assert built.approach_edges == {n: (f"{n}2TL",) for n in "ABCD"}
    assert built.exit_edges == {n: f"TL2{n}" for n in "ABCD"}
    root = ET.parse(built.net_file).getroot()
    edges = {e.get("id") for e in root.iter("edge") if e.get("function") != "internal"}
    for n in "ABCD":
        assert {f"{n}2TL", f"TL2{n}", f"{n}A2{n}", f"{n}B2{n}"} <= edges
    junctions = {j.get("id"): j for j in root.iter("junction")}
    assert junctions["TL"].get("type").startswith("traffic_light")
    # the static program is the context's plan, link indices as in the context
    logic = next(t for t in root.iter("tlLogic") if t.get("id") == "TL")
    assert logic.get("type") == "static"
    phases = [(float(p.get("duration")), p.get("state")) for p in logic.iter("phase")]
    assert phases == [(p.duration, p.state) for p in built.context.signal.phases]
    for c in root.iter("connection"):
        if c.get("tl") == "TL":
            link = built.context.signal.links[int(c.get("linkIndex"))]
            assert (c.get("from"), c.get("to"), int(c.get("fromLane"))) == (
                f"{link.approach}2TL",
                f"TL2{link.to_approach}",
                link.from_lane,
            )
            assert c.get("dir") == link.direction


def test_grade_in_node_z_and_lane_shapes(tiny_built_scenario):
    context = tiny_built_scenario.context
    root = ET.parse(tiny_built_scenario.net_file).getroot()
    junctions = {j.get("id"): j for j in root.iter("junction")}
    for a in context.approaches:
        z = float(junctions[a.name].get("z", "0"))
        assert z == pytest.approx(-a.grade * a.length, abs=0.01)
        x, y = float(junctions[a.name].get("x")), float(junctions[a.name].get("y"))
        assert math.hypot(x, y) == pytest.approx(a.length, abs=0.01)  # TL at the origin
    lanes = {lane.get("id"): lane for lane in root.iter("lane")}
    start, end = lanes["A2TL_0"].get("shape").split()[0], lanes["A2TL_0"].get("shape").split()[-1]
    z_start = float(start.split(",")[2])
    z_end = float(end.split(",")[2]) if len(end.split(",")) == 3 else 0.0
    assert context.approach("A").grade > 0
    assert z_start < z_end  # uphill towards TL
    (x0, y0), (x1, y1) = (tuple(map(float, p.split(",")[:2])) for p in (start, end))
    # netconvert keeps junction X's z at the lane start (as in IntersectionZoo's nets): the lane itself is
    # a little steeper than the node-to-node grade
    assert z_start == pytest.approx(-context.approach("A").grade * context.approach("A").length, abs=0.01)
    assert (z_end - z_start) / math.hypot(x1 - x0, y1 - y0) == pytest.approx(context.approach("A").grade, rel=0.15)


def test_sumo_runs_and_vehicles_arrive(tiny_built_scenario, tmp_path):
    trips = run_sumo(tiny_built_scenario, tmp_path, end=250.0)
    assert len(trips) > 30
    assert {t["vType"].split("_")[0] for t in trips} == {"human", "av"}
    # vehicles arrive at every exit, from every approach
    assert {t["arrivalLane"].split("_")[0] for t in trips} == {"TL2A", "TL2B", "TL2C", "TL2D"}
    assert {t["departLane"][0] for t in trips} == {"A", "B", "C", "D"}
    assert all(float(t["departSpeed"]) == pytest.approx(5.0) for t in trips)


def test_signal_phases_match_sumo(tmp_path, scenario_cache, tiny_context_factory):
    # the static program and SignalPlan.phase_at agree with SUMO step by step (libsumo in a subprocess)
    context = tiny_context_factory("offset").replace()
    plan = context.signal
    context = context.replace(signal=replace(plan, offset=7.0))
    built = build_scenario(context, seed=0, horizon=50.0, cache_dir=scenario_cache)
    code = textwrap.dedent(
        f"""
        import json, libsumo
        libsumo.start(["sumo", "-n", {str(built.net_file)!r}, "-r", {str(built.route_file)!r},
                       "--step-length", "0.5", "--no-step-log", "--no-warnings"])
        out = []
        for _ in range(200):
            t = libsumo.simulation.getTime()
            out.append((t, libsumo.trafficlight.getPhase("TL"), libsumo.trafficlight.getNextSwitch("TL") - t))
            libsumo.simulationStep()
        libsumo.close()
        print(json.dumps(out))
        """
    )
    result = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=SUBPROCESS_TIMEOUT, check=True
    )
    import json

    for t, phase, left in json.loads(result.stdout.strip().splitlines()[-1]):
        assert context.signal.phase_at(t) == (phase, pytest.approx(left, abs=1e-6)), t


def test_three_leg_scenario_runs(tmp_path, scenario_cache):
    approaches = (
        ApproachContext("A", 2, 120.0, 13.4, 0.0, 400.0),
        ApproachContext("B", 1, 80.0, 11.2, 0.03, 300.0),
        ApproachContext("C", 2, 120.0, 13.4, 0.0, 400.0),
    )
    context = make_context("tee", approaches, cycle=50.0, n_green_phases=3, penetration=0.3)
    built = build_scenario(context, seed=3, horizon=200.0, cache_dir=scenario_cache)
    assert set(built.exit_edges) == {"A", "B", "C"}
    routes = {r.get("edges").split()[-1] for r in ET.parse(built.route_file).getroot().iter("route")}
    assert routes == {"TL2A", "TL2B", "TL2C"}  # no route into the missing leg
    assert len(run_sumo(built, tmp_path, end=200.0)) > 10


def test_cache_hit_does_not_rerun_netconvert(tmp_path, tiny_context_factory):
    context = tiny_context_factory("cache")
    first = build_scenario(context, seed=1, horizon=100.0, cache_dir=tmp_path)
    net_mtime, route_mtime = first.net_file.stat().st_mtime_ns, first.route_file.stat().st_mtime_ns
    again = build_scenario(context, seed=1, horizon=100.0, cache_dir=tmp_path)
    assert (again.net_file, again.route_file) == (first.net_file, first.route_file)
    assert again.net_file.stat().st_mtime_ns == net_mtime
    assert again.route_file.stat().st_mtime_ns == route_mtime
    # another seed: new routes, same network
    other_seed = build_scenario(context, seed=2, horizon=100.0, cache_dir=tmp_path)
    assert other_seed.net_file == first.net_file and other_seed.route_file != first.route_file
    assert first.net_file.stat().st_mtime_ns == net_mtime
    # more demand or another penetration: same network, new routes
    busier = context.replace(penetration=0.9)
    assert build_scenario(busier, seed=1, horizon=100.0, cache_dir=tmp_path).net_file == first.net_file
    # another geometry: another network
    wider = context.replace(approaches=(replace(context.approaches[0], speed_limit=15.0), *context.approaches[1:]))
    assert build_scenario(wider, seed=1, horizon=100.0, cache_dir=tmp_path).net_file != first.net_file
    # no temp files left behind
    assert not [p for p in tmp_path.rglob("*") if p.name.startswith(".")]


def test_cache_dir_from_environment(tmp_path, monkeypatch, tiny_context_factory):
    monkeypatch.setenv(builder.CACHE_ENV, str(tmp_path / "env-cache"))
    assert builder.default_cache_dir() == tmp_path / "env-cache"
    built = build_scenario(tiny_context_factory("env"), seed=0, horizon=50.0)
    assert built.net_file.is_relative_to(tmp_path / "env-cache")
    monkeypatch.delenv(builder.CACHE_ENV)
    assert builder.default_cache_dir() == Path.home() / ".cache" / "mrmel-sb3"


def _build_in_worker(args: tuple[dict, str]) -> tuple[str, str]:
    from mrmel_sb3.ecodriving.builder import build_scenario
    from mrmel_sb3.ecodriving.context import ScenarioContext

    data, cache = args
    built = build_scenario(ScenarioContext.from_dict(data), seed=5, horizon=200.0, cache_dir=cache)
    return str(built.net_file), built.route_file.read_text()


def test_concurrent_builds_of_the_same_scenario(tmp_path, tiny_context_factory):
    context = tiny_context_factory("concurrent")
    with ProcessPoolExecutor(2) as pool:
        results = list(pool.map(_build_in_worker, [(context.to_dict(), str(tmp_path))] * 4))
    assert len({net for net, _ in results}) == 1
    assert len({routes for _, routes in results}) == 1
    ET.parse(results[0][0])  # a complete, parseable network
    assert len(list((tmp_path / "net").glob("*.net.xml"))) == 1
    assert not [p for p in tmp_path.rglob("*") if p.name.startswith(".")]


def test_routes_deterministic_from_seed(tmp_path, tiny_context_factory):
    context = tiny_context_factory("determinism")
    a = build_scenario(context, seed=11, horizon=300.0, cache_dir=tmp_path / "a")
    b = build_scenario(context, seed=11, horizon=300.0, cache_dir=tmp_path / "b")
    c = build_scenario(context, seed=12, horizon=300.0, cache_dir=tmp_path / "a")
    assert a.route_file.read_bytes() == b.route_file.read_bytes()
    assert a.route_file.read_bytes() != c.route_file.read_bytes()
    assert a.vtypes == b.vtypes == c.vtypes  # vehicle types depend on the context only


def test_same_traffic_at_every_penetration(tmp_path, tiny_context_factory):
    # Methods are compared with the all-human baseline on the same scenario and seed: same vehicles.
    import re

    context = tiny_context_factory("crn", penetration=0.0)
    runs = {
        p: build_scenario(context.replace(penetration=p), seed=3, horizon=600.0, cache_dir=tmp_path)
        for p in (0.0, 0.3, 1.0)
    }
    pattern = re.compile(r'<vehicle id="([^"]+)" type="([^"]+)" route="([^"]+)" depart="([^"]+)"')
    vehicles = {p: pattern.findall(b.route_file.read_text()) for p, b in runs.items()}
    assert len(vehicles[0.0]) > 20
    strip = {p: [(v, r, d) for v, _, r, d in rows] for p, rows in vehicles.items()}
    assert strip[0.0] == strip[0.3] == strip[1.0]
    avs = {p: {v for v, t, _, _ in rows if t.startswith("av")} for p, rows in vehicles.items()}
    assert not avs[0.0] and avs[0.3] <= avs[1.0] and len(avs[1.0]) == len(vehicles[1.0])


def test_poisson_rates_shares_and_penetration(tmp_path, tiny_context_factory):
    horizon = 20_000.0
    context = tiny_context_factory("rates", penetration=0.3)
    built = build_scenario(context, seed=0, horizon=horizon, cache_dir=tmp_path)
    vehs = vehicles(built.route_file)
    by_approach = Counter(v["route"][0] for v in vehs)
    for a in context.approaches:
        expected = a.demand * a.lanes * horizon / 3600.0
        # Poisson count: 5 standard deviations never flake
        assert abs(by_approach[a.name] - expected) < 5 * math.sqrt(expected), (a.name, by_approach[a.name], expected)
    n = len(vehs)
    tol = 5 * math.sqrt(0.25 / n)
    # 10 % from feeder A, 90 % from feeder B; turn shares 0.1 / 0.8 / 0.1
    assert sum(v["route"][1] == "A" for v in vehs) / n == pytest.approx(0.1, abs=tol)
    # routes are named by their exit: "AB_C" = feeder B of approach A to exit C
    direction = {(a, x): d for a in context.approach_names for d, x in context.destinations(a).items()}
    turns = Counter(direction[v["route"][0], v["route"].split("_")[1]] for v in vehs)
    for d, share in zip("rsl", context.turn_shares):
        assert turns[d] / n == pytest.approx(share, abs=tol)
    # AVs: Bernoulli(penetration); electric: Bernoulli(electric_share); mix shares
    assert sum(v["type"].startswith("av_") for v in vehs) / n == pytest.approx(0.3, abs=tol)
    assert sum(built.vtypes[v["type"]].electric for v in vehs) / n == pytest.approx(0.1, abs=tol)
    assert sum(built.vtypes[v["type"]].fuel == "diesel" for v in vehs) / n == pytest.approx(0.2 * 0.9, abs=tol)
    # departures sorted, inside the horizon, from fixed lanes at 5 m/s
    departs = [float(v["depart"]) for v in vehs]
    assert departs == sorted(departs) and departs[0] >= 0 and departs[-1] < horizon
    assert {v["departSpeed"] for v in vehs} == {"5"}
    # exponential inter-arrival times within one (route, lane) stream: mean = 1 / rate
    stream = [float(v["depart"]) for v in vehs if v["id"].startswith("AB_C_0.")]  # A straight on, lane 0
    gaps = [b - a for a, b in itertools.pairwise(stream)]
    rate = context.approach("A").demand / 3600 * 0.9 * 0.8  # veh/h per lane x feeder share x exit share
    assert sum(gaps) / len(gaps) == pytest.approx(1 / rate, rel=5 / math.sqrt(len(gaps)))


def test_vtypes(tiny_built_scenario):
    vtypes = tiny_built_scenario.vtypes
    root = ET.parse(tiny_built_scenario.route_file).getroot()
    declared = {t.get("id"): t for t in root.iter("vType")}
    assert set(declared) == set(vtypes)
    for vid, info in vtypes.items():
        assert vid.startswith("av" if info.is_av else "human")
        assert declared[vid].get("emissionClass") == info.emission_class
        assert declared[vid].get("carFollowModel") == "IDM"
        assert (info.emission_class == "Zero") == info.electric == (info.fuel == "electric")
    humans = [v for v in vtypes.values() if not v.is_av and v.vehicle_class == "passenger"]
    assert len({(h.accel, h.tau, h.min_gap, h.decel) for h in humans}) > 10  # heterogeneous drivers
    for key, nominal in (("accel", 0.74), ("decel", 1.67), ("tau", 0.3), ("min_gap", 2.2)):
        mean = sum(getattr(h, key) for h in humans) / len(humans)
        assert mean == pytest.approx(nominal, rel=0.15)
    # IntersectionZoo's AV vType: it can accelerate and brake beyond a human (accel 2.6, decel 4.5, tau 1.0)
    avs = [v for v in vtypes.values() if v.is_av]
    assert {(v.accel, v.decel, v.tau, v.min_gap) for v in avs} == {(2.6, 4.5, 1.0, 2.0)}
    assert all(declared[k].get("speedFactor") == "1" for k, v in vtypes.items() if v.is_av)
    assert make_vtypes(tiny_built_scenario.context) == vtypes


def test_emission_classes_accepted_by_sumo(tmp_path, scenario_cache, tiny_context_factory):
    assert emission_class("passenger", "gasoline", 8) == "HBEFA4/PC_petrol_Euro-6ab"  # model year 2016
    assert emission_class("passenger", "diesel", 20) == "HBEFA4/PC_diesel_Euro-3"
    assert emission_class("truck", "diesel", 2) == "HBEFA4/RT_gt14-20t_Euro-VI_A-C"
    assert emission_class("bus", "diesel", 5, electric=True) == "Zero"
    classes = {
        emission_class(cls, fuel, age)
        for cls, fuels in FUELS.items()
        for fuel in fuels
        for age in range(AGE_RANGE[0], AGE_RANGE[1] + 1)
    }
    assert len(classes) > 20
    built = build_scenario(tiny_context_factory("classes"), seed=0, horizon=10.0, cache_dir=scenario_cache)
    lines = ["<routes>"]
    lines += [f'<vType id="t{i}" emissionClass="{c}"/>' for i, c in enumerate(sorted(classes))]
    lines += [
        f'<vehicle id="v{i}" type="t{i}" depart="0"><route edges="AB2A A2TL TL2C"/></vehicle>'
        for i in range(len(classes))
    ]
    route_file = tmp_path / "classes.rou.xml"
    route_file.write_text("\n".join(lines) + "\n</routes>\n")
    result = subprocess.run(
        [sumo_binary("sumo"), "-n", str(built.net_file), "-r", str(route_file), "--end", "2", "--no-step-log", "true"],
        capture_output=True,
        text=True,
        timeout=SUBPROCESS_TIMEOUT,
    )
    assert result.returncode == 0 and "Error" not in result.stderr, result.stderr


def test_heavy_vehicle_mix_runs(tmp_path, scenario_cache, tiny_context_factory):
    mix = (
        VehicleMixEntry("passenger", "gasoline", 3, 0.5),
        VehicleMixEntry("delivery", "diesel", 10, 0.2),
        VehicleMixEntry("truck", "diesel", 15, 0.2),
        VehicleMixEntry("bus", "diesel", 30, 0.1),
    )
    context = tiny_context_factory("heavy").replace(vehicle_mix=mix, electric_share=0.2)
    built = build_scenario(context, seed=0, horizon=200.0, cache_dir=scenario_cache)
    assert {v.vehicle_class for v in built.vtypes.values()} == {"passenger", "delivery", "truck", "bus"}
    trips = run_sumo(built, tmp_path, end=250.0)
    assert len(trips) > 20


def test_build_validation(tiny_context_factory):
    context = tiny_context_factory()
    with pytest.raises(ValueError, match="seed=-1"):
        build_scenario(context, seed=-1)
    with pytest.raises(ValueError, match="horizon=0"):
        build_scenario(context, seed=0, horizon=0)
    with pytest.raises(ValueError, match="ScenarioContext"):
        build_scenario(context.to_dict(), seed=0)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="net_file"):
        build_scenario(context.replace(net_file="/does/not/exist.net.xml"), seed=0)


def test_ensure_sumo_home(monkeypatch):
    import sumo

    monkeypatch.delenv("SUMO_HOME", raising=False)
    assert ensure_sumo_home() == str(sumo.SUMO_HOME) == os.environ["SUMO_HOME"]
    assert Path(sumo_binary("netconvert")).parent == Path(sumo.SUMO_HOME) / "bin"
    monkeypatch.delenv("SUMO_HOME")
    monkeypatch.setitem(sys.modules, "sumo", None)  # as if the wheel were not installed
    with pytest.raises(ImportError, match=r"pip install mrmel-sb3\[sumo\]"):
        ensure_sumo_home()


def test_sumo_version_is_parsed():
    # Part of the network cache key: "unknown" would keep stale networks across SUMO upgrades.
    import importlib.metadata

    from mrmel_sb3.ecodriving.sumo_home import sumo_version

    assert sumo_version() == importlib.metadata.version("eclipse-sumo")
