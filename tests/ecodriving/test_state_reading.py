"""libsumo state read with per-vehicle getters (the fast default) equals the subscription path bit for bit."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

pytest.importorskip("libsumo")

from mrmel_sb3.ecodriving.experts import IDMExpert
from mrmel_sb3.ecodriving.simulation import SlotSimulation


class _SubscribedSimulation(SlotSimulation):
    _use_getters = False


def _trace(cls, context, cache, n_slots, guard, sumo_leader, actions):
    sim = cls(
        [context],
        n_slots=n_slots,
        horizon=80.0,
        warmup=10.0,
        seed=3,
        cache_dir=cache,
        lane_change_guard=guard,
        sumo_leader=sumo_leader,
        auto_restart=False,
    )
    try:
        obs = sim.reset()
        assert (sim._native is not None) == cls._use_getters
        idm = IDMExpert(sim.layout)
        rng = np.random.default_rng(0)
        out = []
        while not sim.finished:
            a = idm.act(obs) if actions == "idm" else rng.uniform(-3.0, 3.0, size=(n_slots, 1))
            obs, rewards, dones, infos = sim.step(a)
            slim = [{k: v for k, v in i.items() if k != "episode"} for i in infos]
            episodes = [(i["episode"]["r"], i["episode"]["l"]) for i in infos if "episode" in i]
            out.append((obs, rewards, dones, slim, episodes, sim._sumo_speed.copy()))
        return out, dataclasses.asdict(sim.metrics())
    finally:
        sim.close()


@pytest.mark.parametrize(
    ("n_slots", "guard", "sumo_leader", "actions"),
    [(64, True, False, "idm"), (3, True, True, "random"), (64, False, False, "random")],
)
def test_getters_match_subscriptions(tiny_context, scenario_cache, n_slots, guard, sumo_leader, actions):
    ctx = tiny_context.replace(penetration=0.7)
    fast, fast_metrics = _trace(SlotSimulation, ctx, scenario_cache, n_slots, guard, sumo_leader, actions)
    subs, subs_metrics = _trace(_SubscribedSimulation, ctx, scenario_cache, n_slots, guard, sumo_leader, actions)
    assert len(fast) == len(subs) > 100
    for step, (a, b) in enumerate(zip(fast, subs)):
        for x, y in zip(a[:3], b[:3]):
            assert x.tobytes() == y.tobytes(), f"step {step}"
        np.testing.assert_array_equal(a[5], b[5])  # SUMO speed without TraCI (NaN for new slots)
        assert a[4] == b[4]
        for i, j in zip(a[3], b[3]):
            assert i.keys() == j.keys()
            for k in i:
                if isinstance(i[k], np.ndarray):
                    assert i[k].tobytes() == j[k].tobytes()
                elif k != "sim_episode":
                    assert i[k] == j[k]
    assert repr(fast_metrics) == repr(subs_metrics)
