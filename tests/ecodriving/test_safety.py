"""Controlled AVs must not crash into queues: SUMO's safe speed has to be able to brake them."""

from __future__ import annotations

import pytest

from mrmel_sb3.ecodriving import simulation
from mrmel_sb3.ecodriving.rollout import run_controller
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


def _max_realised_accel(context, speed_mode: int, monkeypatch) -> float:
    """Largest realised acceleration (m/s²) of the controlled AVs when every one is commanded +3 m/s²."""
    import numpy as np

    monkeypatch.setattr(simulation, "AV_SPEED_MODE", speed_mode)
    sim = simulation.SlotSimulation([context], n_slots=256, horizon=120.0, seed=0, auto_restart=False)
    best = 0.0
    try:
        sim.reset(episode_seed=0)
        while not sim.finished:
            prev = sim._slot_speed.copy(), sim._slot_row.copy()
            sim.step(np.full((sim.n_slots, 1), 3.0))
            same = (prev[1] >= 0) & (prev[1] == sim._slot_row)
            if same.any():
                best = max(best, float(((sim._slot_speed - prev[0])[same] / sim.step_length).max()))
    finally:
        sim.close()
    return best


def test_avs_accelerate_beyond_a_human(busy_context, tmp_path, monkeypatch) -> None:
    # With the human vType an AV could never exceed a human's 0.74 m/s² (SUMO's safe speed for an IDM vehicle
    # contains its own IDM acceleration); IntersectionZoo's AV vType (accel 2.6 m/s²) lets a +3 command reach 2.6.
    monkeypatch.setenv("MRMEL_SB3_CACHE", str(tmp_path))
    realised = _max_realised_accel(busy_context.replace(penetration=1.0), simulation.AV_SPEED_MODE, monkeypatch)
    assert 2.5 < realised <= 2.6 + 1e-6
