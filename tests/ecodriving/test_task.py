"""The task as IntersectionZoo defines it: the built-in real data, single-approach tasks, the control
region, every AV controlled, collisions without sentinels, the slot handover at the horizon (real SUMO)."""

from __future__ import annotations

import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("libsumo")

from mrmel_sb3.ecodriving.context import ScenarioContext
from mrmel_sb3.ecodriving.datasets import DATA_DIR, DATASETS, dataset_path
from mrmel_sb3.ecodriving.experts import IDMExpert, idm_acceleration, idm_step_acceleration
from mrmel_sb3.ecodriving.intersectionzoo import load_intersectionzoo
from mrmel_sb3.ecodriving.scenarios import ScenarioSet
from mrmel_sb3.ecodriving.simulation import SlotSimulation

HERE = Path(__file__).resolve().parent


@pytest.fixture(scope="module")
def slc_intersections() -> ScenarioSet:
    return ScenarioSet.from_intersectionzoo("salt-lake-city", tasks="intersection")


@pytest.fixture(scope="module")
def slc_tasks() -> ScenarioSet:
    return ScenarioSet.from_intersectionzoo("salt-lake-city")


def _by_name(tasks: ScenarioSet) -> dict[str, ScenarioContext]:
    return {c.name: c for c in tasks}


# -- the data ---------------------------------------------------------------------------------------------
def test_dataset_is_package_data_with_its_licence():
    archive = DATA_DIR / DATASETS["salt-lake-city"]
    assert archive.is_file() and archive.stat().st_size <= 2 * 1024**2
    assert "MIT License" in (DATA_DIR / "intersectionzoo-LICENSE").read_text()
    assert "IntersectionZoo" in (DATA_DIR / "intersectionzoo-salt-lake-city.SOURCE").read_text()
    assert (dataset_path("salt-lake-city") / "LICENSE").is_file()


def test_every_intersection_is_supported(slc_intersections, slc_tasks):
    assert len(slc_intersections) == 282
    n_approaches = {len(c.approaches) for c in slc_intersections}
    assert {2, 5} <= n_approaches  # the two-approach and the 5-approach (6-leg) intersections are in
    assert all(c.city == "salt-lake-city" and c.latitude is not None for c in slc_intersections)
    # one task per approach with inflow, that approach only
    assert len(slc_tasks) == sum(sum(a.demand > 0 for a in c.approaches) for c in slc_intersections)
    for task in slc_tasks[:50]:
        assert task.name.endswith("/" + task.task_approach)
        assert [a.name for a in task.inflow_approaches] == [task.task_approach]


def test_unsupported_intersection_is_skipped_with_one_warning(tmp_path):
    import shutil

    city = tmp_path / "city"
    src = dataset_path("salt-lake-city")
    for name in ("0", "1"):
        shutil.copytree(src / name, city / name)
    shutil.copy(src / "summary.csv", city / "summary.csv")
    net = city / "1" / "net.net.xml"
    net.write_text(net.read_text().replace('"A2TL"', '"Q2TL"').replace('id="A2TL', 'id="Q2TL'))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        tasks = load_intersectionzoo(city)
    messages = [str(w.message) for w in caught]
    assert len(messages) == 1 and "skipped 1 unsupported intersection(s): 1 (" in messages[0] and "Q" in messages[0]
    assert {t.intersection_id for t in tasks} == {"0"}
    with pytest.raises(ValueError, match="legs"):
        load_intersectionzoo(city, skip_unsupported=False)


def test_split_by_intersection_is_disjoint_and_fixed(slc_tasks):
    a = slc_tasks.split_by_intersection()
    b = slc_tasks.split_by_intersection()
    assert [c.name for c in a["test"]] == [c.name for c in b["test"]]
    ids = {k: {c.intersection_id for c in v} for k, v in a.items()}
    assert (
        not ids["train"] & ids["test"] and not ids["train"] & ids["validation"] and not ids["validation"] & ids["test"]
    )
    assert len(ids["train"]) + len(ids["validation"]) + len(ids["test"]) == 282


# -- the simulation of a task ---------------------------------------------------------------------------
def _run(sim: SlotSimulation, controller=None, steps: int = 10_000):
    obs = sim.reset(episode_seed=0)
    out = []
    for _ in range(steps):
        actions = None if controller is None else controller(obs)
        new_obs, rewards, dones, infos = sim.step(actions)
        out.append((obs, new_obs, rewards, dones, infos))
        obs = new_obs
        if sim.finished:
            break
    return out


@pytest.mark.parametrize("name", ["salt-lake-city/3/A", "salt-lake-city/13/C"])
def test_single_approach_control_region_and_every_av_controlled(slc_tasks, name):
    task = _by_name(slc_tasks)[name].replace(penetration=1.0)
    sim = SlotSimulation([task], n_slots=256, horizon=200.0, seed=0, auto_restart=False)
    try:
        lay = sim.layout
        seen_edges = set()
        obs = sim.reset(episode_seed=0)
        for _ in range(400):
            occ = sim._occ
            for k in occ.tolist():
                vid = sim._ids[sim._slot_row[k]]
                seen_edges.add(sim._sumo.vehicle.getRoadID(vid))
            # every vehicle in the network comes from the task's approach
            for vid in sim._sumo.vehicle.getIDList():
                assert sim._sumo.vehicle.getRoute(vid)[1] == f"{task.task_approach}2TL" or sim._sumo.vehicle.getRoute(
                    vid
                )[0].startswith(task.task_approach)
            obs, rewards, _dones, _infos = sim.step(IDMExpert(lay).act(obs))
            assert np.isfinite(obs).all() and np.isfinite(rewards).all()
            if sim.finished:
                break
        metrics = sim.current_metrics()
    finally:
        sim.close()
    # controlled on the approach, in the junction and on the exit; never on a feeder
    assert seen_edges
    for edge in seen_edges:
        assert edge.startswith(f"{task.task_approach}2TL") or edge.startswith(":TL") or edge.startswith("TL2"), edge
    assert metrics.uncontrolled_av_share == 0.0 and metrics.n_av_controlled > 0


def test_a_reached_slot_cap_is_counted(slc_tasks):
    task = _by_name(slc_tasks)["salt-lake-city/0/A"].replace(penetration=1.0)
    sim = SlotSimulation([task], n_slots=4, horizon=150.0, seed=0, auto_restart=False)
    try:
        history = _run(sim)
    finally:
        sim.close()
    metrics = history[-1][4][0]["sim_episode"]
    assert 0.0 < metrics.uncontrolled_av_share < 1.0
    assert metrics.n_av_uncontrolled > 0 and metrics.av_steps_controlled > 0


def test_slot_handover_on_the_horizon_step_does_not_bootstrap_from_the_next_vehicle(slc_tasks, tmp_path):
    """A vehicle that leaves on the horizon step ends with its own last observation, not truncated."""
    from mrmel_sb3.ecodriving.builder import build_scenario

    task = _by_name(slc_tasks)["salt-lake-city/0/A"].replace(penetration=1.0)
    # one built demand for both runs: the horizon of a run then only decides when it ends
    built = build_scenario(task, seed=0, horizon=400.0, cache_dir=tmp_path)

    def run(horizon: float) -> list:
        # one slot, a queue of AVs waiting for it: whenever its vehicle leaves, the next one takes the slot
        sim = SlotSimulation([built], n_slots=1, horizon=horizon, seed=0, auto_restart=False)
        try:
            return _run(sim)
        finally:
            sim.close()

    first = run(400.0)
    leaves = [i for i, h in enumerate(first) if "episode" in h[4][0] and "TimeLimit.truncated" not in h[4][0]]
    assert leaves, "the slot vehicle must leave at least once"
    k = leaves[0]
    assert first[k][1][0][-1] == 1.0, "another AV takes the slot in the same step"  # the active flag
    history = run(25.0 + 0.5 * (k + 1))  # the horizon falls on that very step
    assert len(history) == k + 1
    obs, _new_obs, _rewards, dones, infos = history[-1]
    assert "sim_episode" in infos[0]
    assert dones[0] and "TimeLimit.truncated" not in infos[0], "the leaving vehicle terminates; it is not truncated"
    np.testing.assert_array_equal(infos[0]["terminal_observation"], obs[0])  # its own last observation


@pytest.mark.parametrize("action", ["warn", "teleport", "none"])
def test_a_real_collision_reaches_no_observation_reward_or_metric(slc_tasks, action):
    """Drive AVs at full speed into a red light queue without SUMO's safe speed: collisions happen."""
    task = _by_name(slc_tasks)["salt-lake-city/0/A"].replace(penetration=1.0)
    sim = SlotSimulation([task], n_slots=256, horizon=200.0, seed=0, auto_restart=False, collision_action=action)
    try:
        obs = sim.reset(episode_seed=0)
        for _ in range(350):
            for k in sim._occ.tolist():  # no safe speed, no right of way: they will hit whatever is ahead
                sim._sumo.vehicle.setSpeedMode(sim._ids[sim._slot_row[k]], 0)
            obs, rewards, _dones, _infos = sim.step(np.full((sim.n_slots, 1), 3.0))
            assert np.isfinite(obs).all() and np.isfinite(rewards).all()
            assert np.abs(rewards).max() < 100
            if sim.finished:
                break
        metrics = sim.current_metrics()
    finally:
        sim.close()
    if action == "none":  # SUMO skips collision detection altogether: why "warn" is the default
        assert metrics.collisions == 0
    else:
        assert metrics.collisions > 0
        assert metrics.colliding_vehicles >= metrics.collisions
    for value in (metrics.co2_per_vehicle, metrics.travel_time):
        assert np.isnan(value) or 0 <= value < 1e5


# -- the IDM expert drives like SUMO's human drivers ----------------------------------------------------
def test_idm_expert_matches_sumo_idm_on_a_recorded_leader(tmp_path):
    out = tmp_path / "trace.npz"
    subprocess.run([sys.executable, str(HERE / "idm_trace.py"), str(out)], check=True, capture_output=True, timeout=600)
    _t, v, v_lead, gap = np.load(out)["trace"].T
    a_sumo = np.diff(v) / 0.5
    params = {"max_accel": 0.74, "comfort_decel": 1.67, "min_gap": 2.2, "time_headway": 0.3, "delta": 4.0}
    v0 = np.full(len(a_sumo), 15.0)
    ours = idm_step_acceleration(v[:-1], gap[:-1], v_lead[:-1], v0, 0.5, 0.25, **params)
    err = np.abs(ours - a_sumo)
    assert err.mean() < 0.02 and np.quantile(err, 0.95) < 0.05, (err.mean(), np.quantile(err, 0.95))
    # one explicit Euler step of 0.5 s (what the expert did before) is far off: the check can fail
    euler = idm_acceleration(v[:-1], gap[:-1], v_lead[:-1], v0, **params)
    assert np.abs(euler - a_sumo).mean() > 0.05
    assert IDMExpert().params == params


def test_idm_av_expert_matches_sumo_idm_with_the_av_vtype(tmp_path):
    """``idm_av`` is what SUMO does with an AV left to itself: its IDM with the AV vType's parameters."""
    from mrmel_sb3.ecodriving.builder import AV_PARAMS
    from mrmel_sb3.registry import make_expert

    out = tmp_path / "trace.npz"
    subprocess.run(
        [sys.executable, str(HERE / "idm_trace.py"), str(out), "av"], check=True, capture_output=True, timeout=600
    )
    _t, v, v_lead, gap = np.load(out)["trace"].T
    a_sumo = np.diff(v) / 0.5
    expert = make_expert("idm_av")
    assert expert.name == "idm_av" and expert.params == {
        "max_accel": AV_PARAMS["accel"],
        "comfort_decel": AV_PARAMS["decel"],
        "min_gap": AV_PARAMS["min_gap"],
        "time_headway": AV_PARAMS["tau"],
        "delta": 4.0,
    }
    ours = idm_step_acceleration(v[:-1], gap[:-1], v_lead[:-1], np.full(len(a_sumo), 15.0), 0.5, 0.25, **expert.params)
    err = np.abs(ours - a_sumo)
    # measured: mean 0.013, 95 % 0.058 m/s² (the AV brakes harder, where SUMO's safe speed bounds it)
    assert err.mean() < 0.02 and np.quantile(err, 0.95) < 0.1, (err.mean(), np.quantile(err, 0.95))
    # the human driver's parameters on the same trace are far off: the check can fail
    human = idm_step_acceleration(
        v[:-1], gap[:-1], v_lead[:-1], np.full(len(a_sumo), 15.0), 0.5, 0.25, **IDMExpert().params
    )
    assert np.abs(human - a_sumo).mean() > 0.05


def test_traffic_depends_neither_on_the_cache_folder_nor_on_the_penetration(tmp_path):
    """The same task and seed give the same routes wherever the dataset was extracted, and the same human
    drivers at every penetration (common random numbers)."""
    from mrmel_sb3.ecodriving.builder import build_scenario, make_vtypes

    here = _by_name(ScenarioSet.from_intersectionzoo("salt-lake-city"))["salt-lake-city/0/A"]
    there = _by_name(ScenarioSet.from_intersectionzoo("salt-lake-city", cache_dir=tmp_path / "other"))[
        "salt-lake-city/0/A"
    ]
    assert here.net_file != there.net_file
    a = build_scenario(here.replace(penetration=1.0), seed=3, horizon=200.0, cache_dir=tmp_path / "c1")
    b = build_scenario(there.replace(penetration=1.0), seed=3, horizon=200.0, cache_dir=tmp_path / "c2")
    assert a.route_file.read_text().split("\n", 2)[2] == b.route_file.read_text().split("\n", 2)[2]
    humans = {k: v for k, v in make_vtypes(here.replace(penetration=0.0)).items() if not v.is_av}
    assert humans == {k: v for k, v in make_vtypes(here.replace(penetration=0.3)).items() if not v.is_av}
