"""Observation layout: names, slices, scales, spaces."""

from __future__ import annotations

import numpy as np
import pytest
from gymnasium import spaces

from mrmel_sb3.ecodriving.observation import FAR_GAP, NEIGHBOURS, ObservationLayout


def test_fields_cover_the_vector_once():
    layout = ObservationLayout()
    covered = np.zeros(layout.size, dtype=int)
    for name in layout.names:
        covered[layout.slice(name)] += 1
        assert layout.index(name) == layout.slice(name).start
        assert layout.width(name) >= 1
    assert (covered == 1).all()
    assert len(set(layout.names)) == len(layout.names)
    assert layout.names[-1] == "active"


def test_documented_fields_exist():
    layout = ObservationLayout()
    for name in (
        "speed",
        "stop_line_distance",
        "phase",
        "time_to_switch",
        "time_to_green",
        "edge",
        "lane_index",
        "destination",
        "penetration",
        "green_time",
        "red_time",
        "cycle",
        "speed_limit",
        "lane_length",
        "grade",
        "temperature",
        "humidity",
        "electric",
        "vehicle_class",
        "fuel",
        "age",
        "active",
    ):
        assert name in layout.names
    for n in NEIGHBOURS:
        assert f"{n}_speed" in layout.names and f"{n}_gap" in layout.names
    assert layout.width("phase") == 3 and layout.width("edge") == 3 and layout.width("destination") == 3


def test_scales_and_raw_values():
    layout = ObservationLayout()
    assert layout.scale("speed") == 15.0
    assert layout.scale("stop_line_distance") == 250.0
    assert layout.scale("time_to_green") == 100.0
    obs = layout.empty(2)
    obs[:, layout.index("speed")] = [1.0, 0.5]
    obs[:, layout.index("leader_gap")] = FAR_GAP / 250.0
    np.testing.assert_allclose(layout.raw(obs, "speed"), [15.0, 7.5])
    np.testing.assert_allclose(layout.raw(obs, "leader_gap"), [FAR_GAP, FAR_GAP])
    assert layout.raw(obs, "phase").shape == (2, 3)
    assert layout.raw(obs[0], "speed") == pytest.approx(15.0)


def test_unknown_field_and_bad_input():
    layout = ObservationLayout()
    with pytest.raises(ValueError, match="unknown field 'nope'"):
        layout.slice("nope")
    with pytest.raises(ValueError, match="entries"):
        layout.raw(np.zeros((2, layout.size + 1)), "speed")
    with pytest.raises(ValueError, match="speed_scale"):
        ObservationLayout(speed_scale=0.0)
    with pytest.raises(ValueError, match="fuels"):
        ObservationLayout(fuels=("a", "a"))


def test_space_check():
    layout = ObservationLayout()
    space = layout.observation_space()
    assert space.shape == (layout.size,) and space.dtype == np.float32
    layout.check_space(space)
    with pytest.raises(ValueError, match="cannot read observation space"):
        layout.check_space(spaces.Box(-1, 1, (layout.size + 1,)))
    with pytest.raises(ValueError, match="cannot read observation space"):
        layout.check_space(spaces.Discrete(3))


def test_vocabulary_changes_size_and_equality():
    a = ObservationLayout()
    b = ObservationLayout(vehicle_classes=("passenger",))
    assert b.size == a.size - 3
    assert a == ObservationLayout() and a != b
    assert "speed" in a.describe()
    assert (a.empty(3)[:, a.index("active")] == 0).all()
