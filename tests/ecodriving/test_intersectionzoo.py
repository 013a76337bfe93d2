"""IntersectionZoo import, on our own fixtures in the dataset's format (tests/fixtures/intersectionzoo)."""

from __future__ import annotations

import re
import shutil
import subprocess
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

from mrmel_sb3.ecodriving.intersectionzoo import (
    UnsupportedIntersection,
    context_from_intersection,
    load_intersectionzoo,
)
from mrmel_sb3.ecodriving.scenarios import ScenarioSet

#: seconds a child process may take: a limit for a hung process on a loaded 2-core machine, not a speed check
SUBPROCESS_TIMEOUT = 600

CITY = Path(__file__).resolve().parents[1] / "fixtures" / "intersectionzoo" / "testville"


@pytest.fixture(scope="module")
def testville() -> ScenarioSet:
    return ScenarioSet.from_intersectionzoo(CITY, penetration=0.3, tasks="intersection")


@pytest.fixture
def copy_of(tmp_path):
    """Copy an intersection folder of the fixture city into ``tmp_path/<city>/<id>``."""

    def _copy(intersection: str = "0", city: str = "city") -> Path:
        target = tmp_path / city / intersection
        shutil.copytree(CITY / intersection, target)
        return target

    return _copy


def test_city_import(testville):
    assert [c.name for c in testville] == ["testville/0", "testville/1", "testville/2"]
    for c in testville:
        assert c.penetration == 0.3 and c.city == "testville"
        assert Path(c.net_file) == (CITY / c.intersection_id / "net.net.xml").resolve()
    # latitude/longitude from summary.csv
    assert (testville[0].latitude, testville[0].longitude) == (40.76, -111.88)
    assert (testville[2].latitude, testville[2].longitude) == (40.78, -111.90)


def test_geometry_from_the_net(testville):
    # fixture 0 was generated with A: 2 lanes, 160 m, 13.4112 m/s, grade +0.03; D: 1 lane, 100 m, grade 0.01
    a = testville[0].approach("A")
    assert (a.lanes, a.length) == (2, pytest.approx(160.0, abs=0.01))
    assert a.grade == pytest.approx(0.03, abs=1e-4)
    assert a.speed_limit == pytest.approx(13.41, abs=0.01)  # netconvert writes 2 decimals
    d = testville[0].approach("D")
    assert (d.lanes, d.length, d.grade) == (1, pytest.approx(100.0, abs=0.01), pytest.approx(0.01, abs=1e-4))
    # fixture 2: T junction without D; C has a turn bay (1 lane, then 2 lanes at the stop line)
    tee = testville[2]
    assert tee.approach_names == ("A", "B", "C")
    assert tee.approach("C").lanes == 2


def test_signal_plan_from_the_net(testville):
    for c in testville:
        root = ET.parse(c.net_file).getroot()
        logic = next(t for t in root.iter("tlLogic") if t.get("id") == "TL")
        assert [(p.duration, p.state) for p in c.signal.phases] == [
            (float(p.get("duration")), p.get("state")) for p in logic.iter("phase")
        ]
        assert c.signal.offset == float(logic.get("offset"))
        for conn in root.iter("connection"):
            if conn.get("tl") == "TL":
                link = c.signal.links[int(conn.get("linkIndex"))]
                assert conn.get("from").startswith(f"{link.approach}2TL")
                assert conn.get("to") == f"TL2{link.to_approach}" and conn.get("dir") == link.direction
    assert testville[1].signal.offset == 10.0
    assert testville[0].green_time("A") > testville[0].red_time("A") > 0


def test_inflows_mapped_by_approach_name_with_zero_lane_approach(testville):
    # fixture 1: B has no lanes (only its exit TL2B); inflows.txt = 1000, 0, 3000, 5000 for A, B, C, D
    c = testville[1]
    assert c.approach_names == ("A", "C", "D")
    assert c.approach("A").demand == pytest.approx(1000 * 0.084)
    assert c.approach("C").demand == pytest.approx(3000 * 0.084)
    assert c.approach("D").demand == pytest.approx(5000 * 0.084)
    assert c.destinations("A")["l"] == "B"  # B's exit is still a destination


def test_demand_cap_and_peak_factor(testville):
    # fixture 0: inflows 6000, 2000, 8000, 12000 -> 12000 * 0.084 = 1008 capped at 900
    c = testville[0]
    assert [c.approach(n).demand for n in "ABC"] == pytest.approx([504.0, 168.0, 672.0])
    assert c.approach("D").demand == 900.0
    off_peak = context_from_intersection(CITY / "0", peak_factor=0.055, demand_cap=2000.0)
    assert off_peak.approach("D").demand == pytest.approx(12000 * 0.055)


def test_single_intersection_folder_and_missing_summary(copy_of):
    one = ScenarioSet.from_intersectionzoo(CITY / "1", tasks="intersection")
    assert len(one) == 1 and one[0].name == "testville/1" and one[0].latitude == 40.77  # parent's summary.csv
    folder = copy_of("1")
    alone = load_intersectionzoo(folder, tasks="intersection")
    assert alone[0].latitude is None and alone[0].longitude is None and alone[0].name == "city/1"


def test_built_routes_drive_on_the_dataset_net(testville, tmp_path):
    pytest.importorskip("sumo")
    from mrmel_sb3.ecodriving.builder import build_scenario
    from mrmel_sb3.ecodriving.sumo_home import sumo_binary

    for c in testville:
        built = build_scenario(c, seed=0, horizon=150.0, cache_dir=tmp_path)
        assert built.net_file == Path(c.net_file)  # used as-is, not rebuilt
        assert not (tmp_path / "net").exists() or not list((tmp_path / "net").iterdir())
        tripinfo = tmp_path / f"trips-{c.intersection_id}.xml"
        result = subprocess.run(
            [
                sumo_binary("sumo"),
                *built.sumo_args(),
                "--end",
                "200",
                "--step-length",
                "0.5",
                "--no-step-log",
                "true",
                "--no-warnings",
                "true",
                "--time-to-teleport",
                "-1",
                "--tripinfo-output",
                str(tripinfo),
            ],
            capture_output=True,
            text=True,
            timeout=SUBPROCESS_TIMEOUT,
        )
        assert result.returncode == 0, result.stderr
        trips = list(ET.parse(tripinfo).getroot().iter("tripinfo"))
        assert len(trips) > 5
        assert {t.get("departLane").split("2")[0][0] for t in trips} <= set(c.approach_names)
    assert built.approach_edges["C"] == ("C2TL", "C2TL_intern")


@pytest.mark.parametrize(
    ("damage", "words"),
    [
        (lambda f: (f / "net.net.xml").unlink(), ["missing file net.net.xml"]),
        (lambda f: (f / "inflows.txt").unlink(), ["missing file inflows.txt"]),
        (lambda f: (f / "net.net.xml").write_text("<net><edge id='A2TL'"), ["net.net.xml", "not valid XML"]),
        (
            lambda f: (f / "net.net.xml").write_text(
                (f / "net.net.xml").read_text().replace('junction id="TL"', 'junction id="XX"')
            ),
            ["net.net.xml", "no junction 'TL'"],
        ),
        (
            lambda f: (f / "net.net.xml").write_text(
                (f / "net.net.xml").read_text().replace('tlLogic id="TL"', 'tlLogic id="XX"')
            ),
            ["net.net.xml", "no tlLogic 'TL'"],
        ),
        (lambda f: (f / "inflows.txt").write_text("100\n200\n300\n"), ["inflows.txt", "3 line(s)", "expected 4"]),
        (lambda f: (f / "inflows.txt").write_text("100\n-200\n300\n400\n"), ["inflows.txt", "line 2", ">= 0"]),
        (lambda f: (f / "inflows.txt").write_text("100\nlots\n300\n400\n"), ["inflows.txt", "line 2", "'lots'"]),
    ],
)
def test_malformed_intersection_errors(copy_of, damage, words):
    folder = copy_of("0")
    damage(folder)
    with pytest.raises(ValueError, match=re.escape(words[-1])) as error:
        load_intersectionzoo(folder.parent)
    message = str(error.value)
    assert "\n" not in message
    assert str(folder) in message or str(folder.parent) in message, message
    for word in words:
        assert word in message, message


def test_malformed_summary_and_empty_folders(copy_of, tmp_path):
    folder = copy_of("0")
    (folder.parent / "summary.csv").write_text("city,intersection_id\ntestville,0\n")
    with pytest.raises(ValueError, match=r"summary\.csv lacks column"):
        load_intersectionzoo(folder.parent)
    (folder.parent / "summary.csv").write_text("intersection_id,latitude,longitude\n0,north,west\n")
    with pytest.raises(ValueError, match=r"summary\.csv line 2"):
        load_intersectionzoo(folder.parent)
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(ValueError, match=r"no net\.net\.xml"):
        load_intersectionzoo(empty)
    with pytest.raises(ValueError, match="does not exist"):
        load_intersectionzoo(tmp_path / "nowhere")


def test_unsupported_intersections_raise_or_are_skipped(copy_of):
    good = copy_of("1")
    odd = copy_of("0")
    # a leg name beyond A..H: D becomes Q
    net = odd / "net.net.xml"
    net.write_text(net.read_text().replace("D2TL", "Q2TL").replace("TL2D", "TL2Q"))
    (odd / "inflows.txt").write_text("1\n2\n3\n4\n")
    with pytest.raises(UnsupportedIntersection, match="legs \\['Q'\\]"):
        load_intersectionzoo(good.parent, tasks="intersection", skip_unsupported=False)
    with pytest.warns(UserWarning, match="skipped 1 unsupported"):
        contexts = load_intersectionzoo(good.parent, tasks="intersection")
    assert [c.intersection_id for c in contexts] == ["1"]


def test_import_options_and_roundtrip(tmp_path):
    scenarios = ScenarioSet.from_intersectionzoo(
        CITY, penetration=1.0, temperature=30.0, humidity=70.0, electric_share=0.2, tasks="intersection"
    )
    assert {(c.penetration, c.temperature, c.humidity, c.electric_share) for c in scenarios} == {(1.0, 30.0, 70.0, 0.2)}
    loaded = ScenarioSet.load(scenarios.save(tmp_path / "testville.json"))
    assert loaded == scenarios and loaded[1].net_file == scenarios[1].net_file
    train, test = scenarios.train_test_split(test_fraction=0.34, seed=0)
    assert len(train) == 2 and len(test) == 1
