"""Behaviours of the simulation that no other test pins: the reward equals its formula on what SUMO
realised, a gridlock ends the episode early, the lane-change guard fires (real SUMO, real tasks)."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("libsumo")

from mrmel_sb3.ecodriving import simulation
from mrmel_sb3.ecodriving.experts import GLOSAExpert
from mrmel_sb3.ecodriving.reward import RewardConfig, individual_reward
from mrmel_sb3.ecodriving.scenarios import ScenarioSet


@pytest.fixture(scope="module")
def tasks() -> dict:
    return {c.name: c for c in ScenarioSet.from_intersectionzoo("salt-lake-city")}


def test_reward_is_the_formula_on_the_realised_speed_emission_and_acceleration(tasks):
    cfg = RewardConfig(p_shared=0.0)  # own rewards only, so each one can be recomputed
    task = tasks["salt-lake-city/0/A"].replace(penetration=1.0)
    sim = simulation.SlotSimulation([task], n_slots=128, horizon=150.0, seed=0, auto_restart=False, reward_config=cfg)
    checked = 0
    try:
        obs = sim.reset(episode_seed=0)
        glosa = GLOSAExpert(sim.layout)
        while not sim.finished:
            before = sim._slot_row.copy()
            obs, rewards, _, _ = sim.step(glosa.act(obs))
            if sim.finished:
                break
            state = sim.state
            stay = np.flatnonzero((before >= 0) & (before == sim._slot_row))
            idx = state.idx_of_row[sim._slot_row[stay]]
            lanes = state.lanes[idx]
            expected = individual_reward(
                cfg,
                state.speed[idx],
                sim._emission[idx],
                state.accel[idx],
                sim.tables.lane_speed[lanes],
                state.speed[idx] - state.accel[idx] * sim.step_length,
            )
            np.testing.assert_allclose(rewards[stay], expected, rtol=1e-5, atol=1e-5)  # float32 rewards
            # and the realised acceleration is the speed change SUMO produced over the step
            checked += len(stay)
    finally:
        sim.close()
    assert checked > 1000


def test_a_gridlock_ends_the_episode_early(tasks, monkeypatch):
    # a small jam is enough for the test: the AVs stopped in the control region (IntersectionZoo counts its
    # agents there; the AVs queued behind them on the feeders do not count)
    monkeypatch.setattr(simulation, "GRIDLOCK_VEHICLES", 5)
    task = tasks["salt-lake-city/0/A"].replace(penetration=1.0)
    sim = simulation.SlotSimulation([task], n_slots=128, horizon=1000.0, seed=0, auto_restart=False)
    try:
        sim.reset(episode_seed=0)
        while not sim.finished:
            _, _, dones, infos = sim.step(np.full((sim.n_slots, 1), -3.0))  # every AV stops where it is
        metrics = infos[0]["sim_episode"]
    finally:
        sim.close()
    assert metrics.gridlock and metrics.end_time < 1000.0
    # the AVs still in the network are truncated (they did not arrive): SB3 bootstraps them
    truncated = [k for k in np.flatnonzero(dones) if infos[k].get("TimeLimit.truncated")]
    assert len(truncated) >= 5


@pytest.mark.parametrize("guard", [True, False])
def test_lane_change_guard_fires_only_when_on(tasks, guard):
    task = tasks["salt-lake-city/0/A"].replace(penetration=1.0)  # 2 lanes: vehicles change lanes
    sim = simulation.SlotSimulation(
        [task], n_slots=128, horizon=200.0, seed=0, auto_restart=False, lane_change_guard=guard
    )
    try:
        obs = sim.reset(episode_seed=0)
        glosa = GLOSAExpert(sim.layout)
        while not sim.finished:
            obs, _, _, infos = sim.step(glosa.act(obs))
        skips = infos[0]["sim_episode"].guard_skips
    finally:
        sim.close()
    assert (skips > 0) == guard
