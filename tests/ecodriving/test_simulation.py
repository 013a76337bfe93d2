"""One SUMO simulation with AV slots: slot semantics, observation ranges, action checks (real SUMO)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("libsumo")

from mrmel_sb3.ecodriving.experts import IDMExpert
from mrmel_sb3.ecodriving.simulation import SlotSimulation

FIXTURES = Path(__file__).resolve().parents[1] / "fixtures" / "intersectionzoo" / "testville"


@pytest.fixture()
def full_av(tiny_context):
    return tiny_context.replace(penetration=1.0)


def run_sim(sim: SlotSimulation, steps: int, expert=None):
    obs = sim.reset()
    history = []
    for _ in range(steps):
        actions = expert.act(obs) if expert is not None else np.zeros((sim.n_slots, 1))
        new_obs, rewards, dones, infos = sim.step(actions)
        history.append((obs, new_obs, rewards, dones, infos, sim.time))
        obs = new_obs
        if "sim_episode" in infos[0]:
            break
    return history


def test_empty_slots_leaving_vehicles_and_horizon(full_av, scenario_cache):
    sim = SlotSimulation([full_av], n_slots=48, horizon=90.0, seed=0, cache_dir=scenario_cache)
    lay = sim.layout
    act = lay.index("active")
    try:
        history = run_sim(sim, 1000, IDMExpert(lay))
        assert "sim_episode" in history[-1][4][0], "the horizon must end the sim episode"
        assert len(history) == round((90.0 - 25.0) / 0.5)
        saw_empty = saw_leave = False
        for obs, _new, rewards, dones, infos, _t in history[:-1]:
            empty = obs[:, act] == 0
            assert (obs[empty] == 0).all()
            # empty slot: reward 0, done, dummy terminal observation
            assert (rewards[empty] == 0).all() and dones[empty].all()
            for k in np.flatnonzero(empty):
                assert infos[k]["terminal_observation"][act] == 0
                assert "episode" not in infos[k]
                saw_empty = True
            # a vehicle that left: done, its last observation, an episode record
            for k in np.flatnonzero(~empty & dones):
                assert infos[k]["terminal_observation"][act] == 1
                np.testing.assert_array_equal(infos[k]["terminal_observation"], obs[k])
                ep = infos[k]["episode"]
                assert ep["l"] >= 1 and np.isfinite(ep["r"])
                assert "TimeLimit.truncated" not in infos[k]
                saw_leave = True
            # active slots that continue are not done
            assert not dones[~empty & ~np.array(["terminal_observation" in i for i in infos])].any()
        assert saw_empty and saw_leave
        # horizon: every active slot truncated, then a new episode starts
        obs, new_obs, rewards, dones, infos, _t = history[-1]
        active = obs[:, act] == 1
        assert active.any() and dones.all()
        for k in np.flatnonzero(active):
            assert infos[k]["TimeLimit.truncated"] is True
            assert infos[k]["terminal_observation"][act] == 1
        metrics = infos[0]["sim_episode"]
        assert metrics.end_time == pytest.approx(90.0)
        assert sim.metrics() is metrics
        assert new_obs[:, act].sum() > 0  # the new episode's vehicles
        assert sim.time == pytest.approx(25.0)
    finally:
        sim.close()


def test_observation_ranges(full_av, scenario_cache):
    sim = SlotSimulation([full_av], n_slots=32, horizon=80.0, seed=1, cache_dir=scenario_cache)
    lay = sim.layout
    try:
        history = run_sim(sim, 100, IDMExpert(lay))
        obs = np.concatenate([h[0] for h in history])
        active = obs[:, lay.index("active")] == 1
        a = obs[active]
        assert len(a) > 100
        for name in ("phase", "edge", "destination", "fuel"):
            np.testing.assert_allclose(a[:, lay.slice(name)].sum(axis=1), 1.0)
        assert (a[:, lay.index("speed")] >= 0).all() and (a[:, lay.index("speed")] <= 1.5).all()
        d = a[:, lay.index("stop_line_distance")]
        assert (np.abs(d) <= 2.0).all() and (d > 0).any() and (d < 0).any()
        for n in ("leader", "follower", "left_leader", "right_follower"):
            gap = a[:, lay.index(f"{n}_gap")]
            assert (gap >= 0).all() and (gap <= 1.0 + 1e-6).all()
        assert (a[:, lay.index("time_to_switch")] >= 0).all()
        assert (a[:, lay.index("time_to_green")] * 100 <= 2 * full_av.signal.cycle + 1e-6).all()
        assert np.allclose(lay.raw(a, "cycle"), full_av.signal.cycle)
        assert np.allclose(lay.raw(a, "penetration"), 1.0)
        assert np.allclose(lay.raw(a, "temperature"), full_av.temperature)
        limits = {ap.speed_limit for ap in full_av.approaches}
        assert set(np.round(lay.raw(a, "speed_limit"), 3)) <= {round(v, 3) for v in limits}
        # signal class and time to switch of approaches A/C (150 m) against the static program:
        # green in phase 0 (25 s), yellow in phase 1 (3 s), red in phases 2-3 (12 s)
        plan = full_av.signal
        checked = 0
        for _, new_obs, _, _, _, t in history:
            if t >= 79.9:
                continue
            phase, left = plan.phase_at(t)
            expected = {0: 0, 1: 1, 2: 2, 3: 2}[phase]
            to_switch = left if phase in (0, 1) else left + (plan.phases[3].duration if phase == 2 else 0.0)
            sel = (new_obs[:, lay.index("active")] == 1) & np.isclose(lay.raw(new_obs, "lane_length"), 150.0)
            for o in new_obs[sel]:
                assert np.argmax(o[lay.slice("phase")]) == expected
                assert lay.raw(o, "time_to_switch") == pytest.approx(to_switch, abs=1e-3)
                checked += 1
        assert checked > 50
    finally:
        sim.close()


def test_more_avs_than_slots_are_left_to_sumo(full_av, scenario_cache):
    sim = SlotSimulation([full_av], n_slots=2, horizon=70.0, seed=0, cache_dir=scenario_cache)
    try:
        history = run_sim(sim, 1000, IDMExpert(sim.layout))
        m = history[-1][4][0]["sim_episode"]
        assert m.n_av_uncontrolled > 0 and m.n_av_controlled >= 2
    finally:
        sim.close()


def test_nan_action_names_the_slot(full_av, scenario_cache):
    sim = SlotSimulation([full_av], n_slots=4, horizon=60.0, seed=0, cache_dir=scenario_cache)
    try:
        sim.reset()
        actions = np.zeros((4, 1))
        actions[2, 0] = np.nan
        with pytest.raises(ValueError, match=r"slot 2\) is nan"):
            sim.step(actions)
        actions[2, 0] = np.inf
        with pytest.raises(ValueError, match="slot 2"):
            sim.step(actions)
        with pytest.raises(ValueError, match="shape"):
            sim.step(np.zeros((3, 1)))
    finally:
        sim.close()


def test_argument_validation(full_av):
    with pytest.raises(ValueError, match="n_slots"):
        SlotSimulation([full_av], n_slots=0)
    with pytest.raises(ValueError, match="horizon"):
        SlotSimulation([full_av], horizon=20.0, warmup=25.0)
    with pytest.raises(ValueError, match="scenarios"):
        SlotSimulation([], n_slots=2)
    with pytest.raises(ValueError, match="penetration"):
        SlotSimulation([full_av], penetration=2.0)


def test_runs_on_intersectionzoo_networks(scenario_cache):
    """Turn bays (X2TL_intern), exit-only approaches and T junctions of the IZ-format fixtures."""
    from mrmel_sb3.ecodriving.scenarios import ScenarioSet

    scenarios = ScenarioSet.from_intersectionzoo(FIXTURES, penetration=1.0)
    assert len(scenarios) >= 2
    for ctx in scenarios:
        sim = SlotSimulation([ctx], n_slots=32, horizon=120.0, seed=0, cache_dir=scenario_cache)
        lay = sim.layout
        try:
            history = run_sim(sim, 1000, IDMExpert(lay))
            obs = np.concatenate([h[0] for h in history])
            a = obs[obs[:, lay.index("active")] == 1]
            assert len(a) > 0
            np.testing.assert_allclose(a[:, lay.slice("phase")].sum(axis=1), 1.0)
            assert np.isfinite(a).all()
        finally:
            sim.close()


def test_draws_scenarios_from_a_scenario_set(tiny_context, scenario_cache):
    from mrmel_sb3.ecodriving.scenarios import ScenarioSet

    contexts = ScenarioSet([tiny_context.replace(name=f"tiny-{k}", penetration=1.0) for k in range(3)])
    sim = SlotSimulation(contexts, n_slots=4, horizon=30.0, warmup=25.0, seed=5, cache_dir=scenario_cache)
    names = []
    try:
        sim.reset()
        names.append(sim.context.name)
        for _ in range(60):
            _, _, _, infos = sim.step(np.zeros((4, 1)))
            if "sim_episode" in infos[0]:
                names.append(sim.context.name)
        assert len(names) >= 5 and set(names) <= {"tiny-0", "tiny-1", "tiny-2"} and len(set(names)) > 1
    finally:
        sim.close()


def test_numpy_leader_agrees_with_sumo(full_av, scenario_cache):
    """The numpy leader search along the route matches SUMO's own leader for most samples."""
    sim = SlotSimulation([full_av], n_slots=64, horizon=120.0, seed=0, cache_dir=scenario_cache, sumo_leader=True)
    lay = sim.layout
    captured = {}
    neighbours = sim._neighbours

    def spy(idx, exit_codes):
        out = neighbours(idx, exit_codes)
        captured["numpy"] = out["leader"][0]
        return out

    sim._neighbours = spy  # type: ignore[method-assign]
    agree = total = 0
    try:
        obs = sim.reset()
        idm = IDMExpert(lay)
        for _ in range(150):
            obs, _, _, _ = sim.step(idm.act(obs))
            sumo_gap = lay.raw(obs[sim._occ], "leader_gap")
            agree += int((np.abs(sumo_gap - captured["numpy"]) < 1.0).sum())
            total += len(sumo_gap)
    finally:
        sim.close()
    assert total > 1000 and agree / total > 0.9


def test_second_libsumo_simulation_in_one_process_is_refused(tiny_context, scenario_cache):
    # libsumo holds one simulation per process: a second SlotSimulation would silently share it.
    from mrmel_sb3.ecodriving.simulation import SlotSimulation

    first = SlotSimulation([tiny_context], n_slots=2, horizon=40.0, cache_dir=scenario_cache)
    second = SlotSimulation([tiny_context], n_slots=2, horizon=40.0, cache_dir=scenario_cache)
    first.reset()
    try:
        with pytest.raises(RuntimeError, match="holds libsumo in this process") as err:
            second.reset()
        assert "\n" not in str(err.value)
    finally:
        first.close()
    second.reset()  # free again once the first one is closed
    second.close()
