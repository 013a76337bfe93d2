"""The default reward ranks fixed controllers as the paper's objective does (real Salt Lake City tasks).

The paper's objective per vehicle is its emissions plus its travel time (its Eq. for π*). A reward whose
return pays for speed, ``Σ v·dt``, pays the route length whatever the speed, so crawling out-scored human
driving; the default ``v - v_lim`` makes the return a travel-time cost. Five fixed controllers drive every
AV (100 % penetration) on 8 real intersections: SUMO's own driver with the AV vehicle type ("human-like"),
GLOSA, and cruising at 60 %, 30 % and 15 % of the speed limit. Their order by mean per-vehicle return must
be their order by mean per-vehicle (CO2 in g + time in s), both measured over the control region where
the return is earned, under the default emission model (NeuralMOVES) and under HBEFA4. The paper's
``w_emission`` of 30 fails both (see :mod:`mrmel_sb3.ecodriving.reward`).
"""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("libsumo")

from mrmel_sb3.ecodriving.experts import GLOSAExpert
from mrmel_sb3.ecodriving.observation import ObservationLayout
from mrmel_sb3.ecodriving.reward import RewardConfig
from mrmel_sb3.ecodriving.scenarios import ScenarioSet
from mrmel_sb3.ecodriving.simulation import SlotSimulation

HORIZON = 1000.0  # the task's: crawlers at 15 % of the limit must finish too
N_INTERSECTIONS = 8


def cruise(fraction: float, layout: ObservationLayout):
    """Track ``fraction`` of the speed limit with a proportional controller."""

    def act(obs: np.ndarray) -> np.ndarray:
        target = fraction * layout.raw(obs, "speed_limit")
        return np.clip((target - layout.raw(obs, "speed")) / 2.0, -3.0, 3.0)[:, None]

    return act


def run(task, controller, reward: RewardConfig, emission_model: str) -> tuple[float, float]:
    """(mean per-vehicle return, mean per-vehicle CO2 g + time s) of one episode, both over the control region.

    The return is earned while an AV is controlled (approach, junction, exit), so the objective is measured
    there too: per completed vehicle, the CO2 emitted and the time spent in the control region.
    """
    sim = SlotSimulation(
        [task],
        n_slots=256,
        horizon=HORIZON,
        seed=0,
        auto_restart=False,
        reward_config=reward,
        emission_model=emission_model,
    )
    returns: list[float] = []
    co2: dict[int, float] = {}
    time: dict[int, float] = {}
    arrived: set[int] = set()
    try:
        obs = sim.reset(episode_seed=0)
        while not sim.finished:
            obs, _, dones, infos = sim.step(None if controller is None else controller(obs))
            for k in np.flatnonzero(dones):
                info = infos[k]
                if "episode" in info and "TimeLimit.truncated" not in info:
                    returns.append(info["episode"]["r"])
            arrived.update(sim._arrived_rows)
            state = sim.state
            region = sim.tables.lane_controlled[np.maximum(state.lanes, 0)] & (state.lanes >= 0)
            for row, e in zip(state.rows[region].tolist(), sim._emission[region].tolist()):
                co2[row] = co2.get(row, 0.0) + e
                time[row] = time.get(row, 0.0) + sim.step_length
    finally:
        sim.close()
    done = [r for r in time if r in arrived]
    return float(np.mean(returns)), float(np.mean([co2[r] + time[r] for r in done]))


def rankings(reward: RewardConfig, emission_model: str) -> tuple[list[str], list[str], dict]:
    tasks = ScenarioSet.from_intersectionzoo("salt-lake-city")
    # the first approach of 8 intersections spread over the dataset
    seen: dict[str, object] = {}
    for t in tasks:
        seen.setdefault(t.intersection_id, t)
    picked = [list(seen.values())[i] for i in np.linspace(0, len(seen) - 1, N_INTERSECTIONS).astype(int)]
    lay = ObservationLayout()
    controllers = {
        "human-like": None,
        "glosa": GLOSAExpert(lay).act,
        "cruise60": cruise(0.6, lay),
        "cruise30": cruise(0.3, lay),
        "cruise15": cruise(0.15, lay),
    }
    scores = {
        name: [run(t.replace(penetration=1.0), c, reward, emission_model) for t in picked]
        for name, c in controllers.items()
    }
    mean = {name: np.mean(np.array(v), axis=0) for name, v in scores.items()}
    by_return = sorted(mean, key=lambda n: -mean[n][0])
    by_objective = sorted(mean, key=lambda n: mean[n][1])
    return by_return, by_objective, mean


@pytest.mark.parametrize("emission_model", ["neuralmoves", "sumo"])
def test_default_reward_ranks_controllers_like_the_objective(emission_model: str):
    by_return, by_objective, mean = rankings(RewardConfig(), emission_model)
    assert all(np.isfinite(v).all() for v in mean.values()), mean
    assert by_return == by_objective, {n: (round(r, 1), round(j, 1)) for n, (r, j) in mean.items()}
    assert by_objective[-1] == "cruise15"


def test_the_papers_literal_reward_misranks_them():
    """The paper's literal reward (speed term ``v``, ``w_emission`` 30) misranks them: a speed reward does not
    pay for arriving sooner, and the paper's emission weight prices a gram at a ninth of a second. Why the
    default is ``v - v_lim`` with ``w_emission`` 300."""
    by_return, by_objective, _ = rankings(RewardConfig(speed_term="speed", w_emission=30.0), "neuralmoves")
    assert by_return != by_objective
