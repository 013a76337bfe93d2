"""Controlled AVs must not crash into queues: SUMO's safe speed has to be able to brake them."""

from __future__ import annotations

import pytest

from mrmel_sb3.ecodriving import simulation
from mrmel_sb3.ecodriving.metrics import run_controller
from mrmel_sb3.ecodriving.scenarios import ScenarioSet


@pytest.fixture(scope="module")
def busy_context():
    # A saturated Salt Lake City scenario (4 approaches, queues at every red).
    return ScenarioSet.from_profile("salt-lake-city", 5, seed=0)[4]


def test_glosa_fleet_collides_no_more_than_humans(busy_context, tmp_path, monkeypatch) -> None:
    monkeypatch.setenv("MRMEL_SB3_CACHE", str(tmp_path))
    humans = run_controller(busy_context.replace(penetration=0.0), None, seed=0, horizon=200.0)
    glosa = run_controller(busy_context.replace(penetration=1.0), "glosa", seed=0, horizon=200.0)
    assert glosa.n_av_controlled > 50
    assert glosa.collisions <= humans.collisions + 2


def test_capped_braking_would_crash(busy_context, tmp_path, monkeypatch) -> None:
    # Why AV_SPEED_MODE drops the vType's decel cap: with SUMO's default mode 31 the same run collides.
    monkeypatch.setenv("MRMEL_SB3_CACHE", str(tmp_path))
    monkeypatch.setattr(simulation, "AV_SPEED_MODE", 31)
    capped = run_controller(busy_context.replace(penetration=1.0), "glosa", seed=0, horizon=200.0)
    monkeypatch.setattr(simulation, "AV_SPEED_MODE", 25)
    free = run_controller(busy_context.replace(penetration=1.0), "glosa", seed=0, horizon=200.0)
    assert capped.collisions > free.collisions + 5
