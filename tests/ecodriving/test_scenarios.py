"""Scenario sets: profiles (calibration, determinism), splits, files, sequence protocol."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest

from mrmel_sb3.ecodriving.context import LENGTH_RANGE, ScenarioContext
from mrmel_sb3.ecodriving.scenarios import DEMAND_CAP, PEAK_FACTOR, PROFILES, ScenarioSet


@pytest.fixture(scope="module")
def slc() -> ScenarioSet:
    return ScenarioSet.from_profile("salt-lake-city", 400, seed=0)


def _feature(scenarios: ScenarioSet, name: str) -> np.ndarray:
    return np.array([getattr(a, name) for c in scenarios for a in c.approaches], dtype=float)


def test_salt_lake_city_calibration(slc):
    # published statistics (IntersectionZoo, Salt Lake City); ~1500 approaches, tolerances ~4 standard errors
    length = _feature(slc, "length")
    assert length.min() >= 50 and length.max() <= 700
    assert np.median(length) == pytest.approx(309, abs=25)
    assert np.percentile(length, 10) == pytest.approx(159, abs=20)
    assert np.percentile(length, 90) == pytest.approx(538, abs=30)
    speed = _feature(slc, "speed_limit")
    assert speed.min() >= 6.7 and speed.max() <= 31.3
    assert np.median(speed) == pytest.approx(13.41, abs=0.01)
    lanes = _feature(slc, "lanes")
    assert set(lanes) == {1, 2, 3, 4}
    assert np.median(lanes) == 2 and np.percentile(lanes, 90) == 4
    grade = _feature(slc, "grade")
    assert grade.min() >= -0.105 and grade.max() <= 0.112
    assert np.median(grade) == pytest.approx(0.0, abs=0.004)
    demand = _feature(slc, "demand")
    assert demand.max() <= DEMAND_CAP
    assert np.median(demand) == pytest.approx(6110 * PEAK_FACTOR, rel=0.1)
    assert np.percentile(demand, 10) == pytest.approx(1755 * PEAK_FACTOR, rel=0.15)
    # AADT above 900 / 0.084 = 10714 is capped: about 32 % of the approaches with these quantiles
    assert np.mean(demand == DEMAND_CAP) == pytest.approx(0.317, abs=0.05)
    cycles = np.array([c.signal.cycle for c in slc])
    assert cycles.min() >= 36 and cycles.max() <= 123
    assert np.median(cycles) == pytest.approx(77, abs=5)
    assert {len(c.signal.phases) for c in slc} == {4, 6, 8}
    assert 0.08 < np.mean([len(c.approaches) == 3 for c in slc]) < 0.22


@pytest.mark.parametrize("name", sorted(PROFILES))
def test_every_profile_is_valid_and_documented(name):
    scenarios = ScenarioSet.from_profile(name, 30, seed=1)
    assert len(scenarios) == 30
    assert all(isinstance(c, ScenarioContext) and c.city == name for c in scenarios)
    assert len({c.content_hash() for c in scenarios}) == 30
    if name != "salt-lake-city":
        assert "SYNTHETIC" in PROFILES[name].description


def test_profile_determinism_and_prefix_stability():
    a = ScenarioSet.from_profile("atlanta", 12, seed=7)
    b = ScenarioSet.from_profile("atlanta", 12, seed=7)
    assert a == b and [c.content_hash() for c in a] == [c.content_hash() for c in b]
    assert ScenarioSet.from_profile("atlanta", 12, seed=8) != a
    assert list(ScenarioSet.from_profile("atlanta", 5, seed=7)) == list(a[:5])


def test_profile_options():
    base = ScenarioSet.from_profile("dallas", 20, seed=2)
    short = ScenarioSet.from_profile("dallas", 20, seed=2, length_scale=0.3)
    for c, s in zip(base, short):
        for a, b in zip(c.approaches, s.approaches):
            assert b.length == pytest.approx(max(a.length * 0.3, LENGTH_RANGE[0]), abs=0.1)
    fixed = ScenarioSet.from_profile("dallas", 20, seed=2, penetration=0.3, demand_scale=0.5)
    assert {c.penetration for c in fixed} == {0.3}
    assert _feature(fixed, "demand").sum() == pytest.approx(0.5 * _feature(base, "demand").sum(), rel=0.01)
    assert len({c.penetration for c in base}) > 10  # drawn per scenario by default


@pytest.mark.parametrize(
    ("kwargs", "words"),
    [
        ({"name": "paris", "n": 3}, ["profile='paris'", "salt-lake-city"]),
        ({"name": "dallas", "n": 0}, ["n=0"]),
        ({"name": "dallas", "n": 3, "seed": -1}, ["seed=-1"]),
        ({"name": "dallas", "n": 3, "length_scale": 0.0}, ["length_scale=0.0"]),
    ],
)
def test_profile_errors(kwargs, words):
    with pytest.raises(ValueError, match=re.escape(words[0])) as error:
        ScenarioSet.from_profile(**kwargs)
    assert "\n" not in str(error.value)
    for word in words:
        assert word in str(error.value)


def test_sequence_protocol_and_sample(slc):
    assert len(slc) == 400
    assert isinstance(slc[0], ScenarioContext) and slc[-1] == list(slc)[-1]
    part = slc[10:20]
    assert isinstance(part, ScenarioSet) and len(part) == 10 and part[0] == slc[10]
    draws = [part.sample(np.random.default_rng(3)) for _ in range(2)]
    assert draws[0] == draws[1] and draws[0] in list(part)
    rng = np.random.default_rng(0)
    assert len({part.sample(rng).name for _ in range(200)}) == 10
    assert {c.penetration for c in part.with_penetration(0.0)} == {0.0}
    with pytest.raises(ValueError, match="contexts\\[0\\]"):
        ScenarioSet([{"name": "x"}])  # type: ignore[list-item]


def test_train_test_split_is_disjoint(slc):
    train, test = slc.train_test_split(test_fraction=0.25, seed=0)
    assert len(train) + len(test) == len(slc)
    assert len(test) == pytest.approx(100, abs=1)
    assert not {c.network_key() for c in train} & {c.network_key() for c in test}
    assert {c.content_hash() for c in train} | {c.content_hash() for c in test} == {c.content_hash() for c in slc}
    assert slc.train_test_split(0.25, seed=0) == (train, test)
    assert slc.train_test_split(0.25, seed=1)[1] != test
    # the same intersections at two penetrations stay on one side
    doubled = ScenarioSet(list(slc[:50]) + list(slc[:50].with_penetration(1.0)))
    train, test = doubled.train_test_split(0.2, seed=4)
    assert not {c.network_key() for c in train} & {c.network_key() for c in test}
    assert len(test) == 20
    with pytest.raises(ValueError, match=r"test_fraction=1\.5"):
        slc.train_test_split(1.5)
    with pytest.raises(ValueError, match="distinct"):
        ScenarioSet([slc[0]]).train_test_split()


def test_save_load_roundtrip(tmp_path, slc):
    path = slc[:25].save(tmp_path / "sets" / "slc.json")
    loaded = ScenarioSet.load(path)
    assert loaded == slc[:25] and loaded.name == slc.name
    assert json.loads(path.read_text())["format"] == "mrmel-sb3-scenarios"


def test_load_errors(tmp_path, slc):
    with pytest.raises(ValueError, match="does not exist"):
        ScenarioSet.load(tmp_path / "missing.json")
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        ScenarioSet.load(bad)
    bad.write_text(json.dumps({"format": "something-else"}))
    with pytest.raises(ValueError, match="not a scenario set"):
        ScenarioSet.load(bad)
    data = slc[:2].to_dict()
    data["contexts"][1]["penetration"] = 7.0
    bad.write_text(json.dumps(data))
    with pytest.raises(ValueError, match=re.escape("contexts[1]")) as error:
        ScenarioSet.load(bad)
    assert "contexts[1]" in str(error.value) and "penetration" in str(error.value)
