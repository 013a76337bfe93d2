"""EcoDrivingVecEnv.get_state/set_state: a resumed run continues every simulation's scenario sequence."""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("libsumo")

from stable_baselines3 import PPO

from mrmel_sb3.ecodriving.vec_env import EcoDrivingVecEnv
from mrmel_sb3.experiments.checkpoints import load_env_state, save_checkpoint

FAST = {"horizon": 30.0, "warmup": 5.0}  # 50 control steps per sim episode


@pytest.fixture()
def named(tiny_context_factory):
    return [tiny_context_factory(name, penetration=0.5) for name in ("north", "south", "east", "west")]


def _started(env: EcoDrivingVecEnv) -> list[tuple[str, int]]:
    return list(zip(env.get_attr("scenario_name"), env.get_attr("episode_seed")))[:: env.slots_per_sim]


def _step_until_next_episode(env: EcoDrivingVecEnv) -> list[tuple[str, int]]:
    """Step until every simulation started a new episode; the (scenario, episode seed) it started with."""
    first = env.get_attr("_episode")[:: env.slots_per_sim]
    seen: dict[int, tuple[str, int]] = {}
    for _ in range(200):
        env.step(np.zeros((env.num_envs, 1), dtype=np.float32))
        episodes = env.get_attr("_episode")[:: env.slots_per_sim]
        now = _started(env)
        for k, (e0, e) in enumerate(zip(first, episodes)):
            if e > e0 and k not in seen:
                assert e == e0 + 1
                seen[k] = now[k]
        if len(seen) == env.n_sims:
            return [seen[k] for k in range(env.n_sims)]
    raise AssertionError("no new sim episode within 200 steps")


def test_restored_state_continues_the_scenario_sequence(named, scenario_cache):
    kwargs = {"n_sims": 2, "slots_per_sim": 2, "seed": 5, "cache_dir": scenario_cache, **FAST}
    a = EcoDrivingVecEnv(named, **kwargs)
    b = EcoDrivingVecEnv(named, **kwargs)
    try:
        a.reset()
        history = [_started(a)]
        for _ in range(2):
            history.append(_step_until_next_episode(a))
        for _ in range(17):  # mid-episode
            a.step(np.zeros((4, 1), dtype=np.float32))
        state = pickle.loads(pickle.dumps(a.get_state()))
        assert state["n_sims"] == 2 and [s["episode"] for s in state["sims"]] == [3, 3]
        expected = [_step_until_next_episode(a), _step_until_next_episode(a)]
        assert len({name for step in history + expected for name, _ in step}) > 1  # the sequence moves

        b.seed(12345)  # SB3 seeds the env when it loads a model: ignored once after set_state
        b.set_state(state)
        b.reset()
        assert _started(b) == expected[0]  # a fresh SUMO episode on the scenario the saved run drew next
        assert _step_until_next_episode(b) == expected[1]
        assert b.get_attr("_episode")[::2] == a.get_attr("_episode")[::2]
    finally:
        a.close()
        b.close()


def test_fresh_env_with_the_same_seed_repeats_the_sequence_without_state(named, scenario_cache):
    # worker processes: libsumo runs one simulation per process, two in-process envs would share it
    kwargs = {"slots_per_sim": 2, "seed": 5, "cache_dir": scenario_cache, **FAST}
    a, b = EcoDrivingVecEnv(named, **kwargs), EcoDrivingVecEnv(named, **kwargs)
    try:
        a.reset()
        b.reset()
        assert _started(a) == _started(b)
        b.set_state(a.get_state())
        b.reset()  # restored: the next scenario of a's sequence, not a's first one again
        assert _started(b) == _step_until_next_episode(a)
    finally:
        a.close()
        b.close()


def test_state_keeps_excluded_scenarios(tiny_context_factory, tiny_built_scenario, tmp_path, scenario_cache):
    text = Path(tiny_built_scenario.net_file).read_text()
    (tmp_path / "bad.net.xml").write_text(text[:1000])
    bad = tiny_context_factory("bad", penetration=1.0).replace(net_file=str(tmp_path / "bad.net.xml"))
    scenarios = [bad, tiny_context_factory("fine", penetration=1.0)]
    kwargs = {"slots_per_sim": 2, "cache_dir": scenario_cache, "seed": 1, **FAST}
    a = EcoDrivingVecEnv(scenarios, max_scenario_failures=1, start_method="inprocess", **kwargs)
    b = EcoDrivingVecEnv(scenarios, **kwargs)
    try:
        with pytest.warns(RuntimeWarning, match="'bad'"):
            a.reset()
            for _ in range(300):
                if a.excluded_scenarios:
                    break
                a.step(np.zeros((2, 1), dtype=np.float32))
        state = pickle.loads(pickle.dumps(a.get_state()))
        assert list(state["excluded_scenarios"]) == [0] and state["sims"][0]["excluded_scenarios"] == [0]
        b.set_state(state)
        assert b.excluded_scenarios == a.excluded_scenarios and len(b.fault_log) == len(a.fault_log)
        b.reset()
        for _ in range(120):  # a few episodes: never the excluded scenario, no new fault
            b.step(np.zeros((2, 1), dtype=np.float32))
        assert len(b.fault_log) == len(a.fault_log) and b.get_attr("scenario_name") == ["fine", "fine"]
    finally:
        a.close()
        b.close()


def test_set_state_checks_its_input(named, scenario_cache):
    one = EcoDrivingVecEnv(named, slots_per_sim=2, start_method="inprocess", cache_dir=scenario_cache, **FAST)
    try:
        state = one.get_state()  # before any reset: the seeded samplers
        two_sims = {**state, "n_sims": 2, "sims": state["sims"] * 2}
        with pytest.raises(ValueError, match="n_sims=2"):
            one.set_state(two_sims)
        with pytest.raises(ValueError, match="not a state"):
            one.set_state({"rng": 1})
    finally:
        one.close()


def test_checkpoint_carries_the_env_state(named, scenario_cache, tmp_path):
    env = EcoDrivingVecEnv(named, slots_per_sim=2, start_method="inprocess", cache_dir=scenario_cache, **FAST)
    other = EcoDrivingVecEnv(named, slots_per_sim=2, cache_dir=scenario_cache, **FAST)
    try:
        model = PPO("MlpPolicy", env, n_steps=8, batch_size=16, n_epochs=1, seed=0, device="cpu")
        model.learn(16)
        folder = save_checkpoint(model, tmp_path / "checkpoints")
        state = load_env_state(folder)
        assert state is not None and state["sims"][0]["episode"] == env.get_attr("_episode")[0]
        other.set_state(state)
        other.reset()
        assert _started(other) == _step_until_next_episode(env)
    finally:
        env.close()
        other.close()
