"""The default reward ranks fixed controllers as the paper's objective does (real Salt Lake City tasks).

The paper's objective per vehicle is its emissions plus its travel time (its Eq. for π*). A reward whose
return pays for speed, ``Σ v·dt``, pays the route length whatever the speed, so crawling out-scored human
driving; the default ``v - v_lim`` makes the return a travel-time cost. Five fixed controllers drive every
AV (100 % penetration) on 8 real intersections: SUMO's own driver with the AV vehicle type ("human-like"),
GLOSA, and cruising at 60 %, 30 % and 15 % of the speed limit. Their order by mean per-vehicle return must
be their order by mean per-vehicle (CO2 in g + travel time in s).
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

HORIZON = 300.0
N_INTERSECTIONS = 8


def cruise(fraction: float, layout: ObservationLayout):
    """Track ``fraction`` of the speed limit with a proportional controller."""

    def act(obs: np.ndarray) -> np.ndarray:
        target = fraction * layout.raw(obs, "speed_limit")
        return np.clip((target - layout.raw(obs, "speed")) / 2.0, -3.0, 3.0)[:, None]

    return act


def run(task, controller, reward: RewardConfig) -> tuple[float, float]:
    """(mean per-vehicle return, mean per-vehicle CO2 g + travel time s) of one episode."""
    sim = SlotSimulation([task], n_slots=256, horizon=HORIZON, seed=0, auto_restart=False, reward_config=reward)
    returns: list[float] = []
    try:
        obs = sim.reset(episode_seed=0)
        while not sim.finished:
            obs, _, dones, infos = sim.step(None if controller is None else controller(obs))
            for k in np.flatnonzero(dones):
                info = infos[k]
                if "episode" in info and "TimeLimit.truncated" not in info:
                    returns.append(info["episode"]["r"])
        m = sim.metrics()
    finally:
        sim.close()
    return float(np.mean(returns)), m.co2_total_per_vehicle + m.travel_time


def rankings(reward: RewardConfig) -> tuple[list[str], list[str], dict]:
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
    scores = {name: [run(t.replace(penetration=1.0), c, reward) for t in picked] for name, c in controllers.items()}
    mean = {name: np.mean(np.array(v), axis=0) for name, v in scores.items()}
    by_return = sorted(mean, key=lambda n: -mean[n][0])
    by_objective = sorted(mean, key=lambda n: mean[n][1])
    return by_return, by_objective, mean


def test_default_reward_ranks_controllers_like_the_objective():
    by_return, by_objective, mean = rankings(RewardConfig())
    assert by_return == by_objective, {n: (round(r, 1), round(j, 1)) for n, (r, j) in mean.items()}
    assert by_objective[-1] == "cruise15"
