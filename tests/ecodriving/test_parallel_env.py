"""The PettingZoo view of the task (:class:`EcoDrivingParallelEnv`): PettingZoo's own API test, the same
observations, rewards and metrics as the VecEnv for the same seed and actions, and the Gymnasium registration."""

from __future__ import annotations

import atexit
import os
import shutil
import tempfile
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import pytest

pytest.importorskip("libsumo")
pytest.importorskip("pettingzoo")

import gymnasium as gym
from pettingzoo.test import parallel_api_test

import mrmel_sb3.ecodriving  # noqa: F401  (registers mrmel_sb3/EcoDriving-v0)
from mrmel_sb3.ecodriving.context import ScenarioContext
from mrmel_sb3.ecodriving.parallel_env import EcoDrivingParallelEnv, parallel_env
from mrmel_sb3.ecodriving.registration import ENV_ID, default_task
from mrmel_sb3.ecodriving.vec_env import EcoDrivingVecEnv

# The built-in dataset is extracted into a temporary cache for the test run, never ~/.cache.
if "MRMEL_SB3_CACHE" not in os.environ:
    _CACHE = tempfile.mkdtemp(prefix="mrmel-sb3-test-cache-")
    atexit.register(shutil.rmtree, _CACHE, ignore_errors=True)
    os.environ["MRMEL_SB3_CACHE"] = _CACHE

#: Short episodes: a 60 s warm-up (the first AVs reach the control region after about 55 s) and 140 s (280
#: steps) of control; few slots, so that AVs wait for one and take the freed ones.
WARMUP = 60.0
HORIZON = 200.0
SLOTS = 6


@pytest.fixture(scope="module")
def task() -> ScenarioContext:
    """The default Salt Lake City task at 100 % penetration: AVs from the first step on."""
    return default_task(penetration=1.0)


def _policy(obs: np.ndarray, speed_col: int) -> np.ndarray:
    """A deterministic action of each observation row (so the same vehicle gets it in both envs)."""
    return np.clip(3.0 * np.tanh(1.0 - 2.0 * obs[..., speed_col : speed_col + 1]), -3.0, 3.0)


def test_default_env_is_the_built_in_task() -> None:
    env = EcoDrivingParallelEnv(horizon=30.0, max_agents=2)
    try:
        assert env.vec_env.n_sims == 1 and env.max_agents == 2
        assert env.metadata["render_modes"] == ["human"] and env.render_mode is None
        assert not hasattr(env, "possible_agents")  # procedurally generated agents (PettingZoo leaves it out)
        obs, infos = env.reset(seed=0)
        assert env.current_metrics().scenario.startswith("salt-lake-city/")
        assert set(obs) == set(infos) == set(env.agents)
    finally:
        env.close()


def test_pettingzoo_parallel_api_test(task: ScenarioContext, scenario_cache: Path) -> None:
    env = parallel_env(scenarios=[task], horizon=HORIZON, warmup=WARMUP, max_agents=SLOTS, cache_dir=scenario_cache)
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            parallel_api_test(env, num_cycles=200)
        messages = [str(w.message) for w in caught]
        # the one expected warning: no possible_agents; no agent missing or left over in a step's dicts
        assert not [m for m in messages if "Live agent was not given" in m or "but was dead last turn" in m]
        assert any("possible_agents" in m for m in messages)
    finally:
        env.close()


def test_same_as_the_vec_env(task: ScenarioContext, scenario_cache: Path) -> None:
    """Same seed, same actions per vehicle: the same observations, rewards, episode returns and metrics."""
    kwargs: dict[str, Any] = {"horizon": HORIZON, "warmup": WARMUP, "seed": 3, "cache_dir": scenario_cache}
    vec = EcoDrivingVecEnv([task], n_sims=1, slots_per_sim=SLOTS, **kwargs)
    par = EcoDrivingParallelEnv([task], max_agents=SLOTS, **kwargs)
    speed, active = vec.layout.index("speed"), vec.layout.index("active")
    idle = np.zeros((SLOTS, 1))
    try:
        vec.seed(7)
        v_obs = vec.reset()
        p_obs, p_infos = par.reset(seed=7)
        v_steps = 0

        def catch_up(v_obs: np.ndarray, v_steps: int) -> tuple[np.ndarray, int]:
            """The VecEnv's steps in which no AV held a slot (the ParallelEnv runs them inside one call)."""
            while v_steps < par.sim_steps:
                assert not (v_obs[:, active] > 0.5).any()
                v_obs, _, _, _ = vec.step(idle)
                v_steps += 1
            return v_obs, v_steps

        def check_live(v_obs: np.ndarray, p_obs: dict[str, np.ndarray]) -> None:
            slots = {par.agent_slot(a) for a in par.agents}
            assert slots == set(np.flatnonzero(v_obs[:, active] > 0.5).tolist())
            for agent in par.agents:
                np.testing.assert_array_equal(p_obs[agent], v_obs[par.agent_slot(agent)])

        v_obs, v_steps = catch_up(v_obs, v_steps)
        assert par.agents
        check_live(v_obs, p_obs)
        assert all(p_infos[a]["slot"] == par.agent_slot(a) for a in par.agents)
        n_left = n_new = 0
        while par.agents:
            before = {a: par.agent_slot(a) for a in par.agents}
            v_obs, v_rew, v_done, v_infos = vec.step(_policy(v_obs, speed))
            v_steps += 1
            p_obs, p_rew, p_term, p_trunc, p_infos = par.step({a: _policy(p_obs[a], speed) for a in par.agents})
            for agent, k in before.items():
                assert p_rew[agent] == float(v_rew[k])
                assert (p_term[agent] or p_trunc[agent]) == bool(v_done[k])
                if v_done[k]:
                    assert p_trunc[agent] == v_infos[k].get("TimeLimit.truncated", False)
                    np.testing.assert_array_equal(p_obs[agent], v_infos[k]["terminal_observation"])
                    if "episode" in v_infos[k]:
                        ep, v_ep = p_infos[agent]["episode"], v_infos[k]["episode"]
                        assert (ep["r"], ep["l"]) == (v_ep["r"], v_ep["l"])
                    if "sim_episode" in v_infos[0]:
                        assert p_infos[agent]["sim_episode"] == v_infos[0]["sim_episode"]
                    n_left += p_term[agent]
            if par.agents:
                v_obs, v_steps = catch_up(v_obs, v_steps)
                n_new += len(set(par.agents) - set(before))
                check_live(v_obs, p_obs)
                assert par.current_metrics() == vec.current_metrics()[0]
            elif not vec.episode_metrics:  # the episode ended while nobody held a slot
                v_obs, v_steps = catch_up(v_obs, v_steps)
        assert len(par.episode_metrics) == 1 and par.episode_metrics == vec.episode_metrics
        assert par.sim_steps == v_steps == round((HORIZON - WARMUP) / 0.5)
        assert n_left > 0 and n_new > 0, (n_left, n_new)  # vehicles left and others took the freed slots
        # the next episode is the one the VecEnv started at the horizon
        p_obs, _ = par.reset()
        v_steps = 0
        v_obs, v_steps = catch_up(v_obs, v_steps)
        check_live(v_obs, p_obs)
    finally:
        vec.close()
        par.close()


def test_actions_are_checked(task: ScenarioContext, scenario_cache: Path) -> None:
    env = EcoDrivingParallelEnv([task], horizon=HORIZON, warmup=WARMUP, max_agents=SLOTS, cache_dir=scenario_cache)
    try:
        env.reset(seed=0)
        agents = list(env.agents)
        assert agents
        with pytest.raises(ValueError, match="no action for the live agents"):
            env.step({})
        with pytest.raises(ValueError, match="not live"):
            env.step({**{a: np.zeros(1) for a in agents}, "nobody": np.zeros(1)})
        with pytest.raises(ValueError, match="expected \\(1,\\)"):
            env.step({a: np.zeros(2) for a in agents})
        with pytest.raises(ValueError, match="finite"):
            env.step({a: np.array([np.nan]) for a in agents})
    finally:
        env.close()


def test_gymnasium_registration(task: ScenarioContext, scenario_cache: Path) -> None:
    assert ENV_ID in gym.registry
    with pytest.raises(gym.error.Error):  # no single-vehicle gymnasium.Env: a vector entry point only
        gym.make(ENV_ID)
    # "module:id" imports the module that registers the id first (here it is imported already)
    env = gym.make_vec(
        f"mrmel_sb3.ecodriving:{ENV_ID}",
        num_envs=1,
        scenarios=[task],
        slots_per_sim=4,
        horizon=30.0,
        cache_dir=scenario_cache,
    )
    try:
        assert isinstance(env, EcoDrivingVecEnv) and env.num_envs == 4
        assert env.metadata["autoreset_mode"] == gym.vector.AutoresetMode.SAME_STEP
        assert env.spec is not None and env.spec.id == ENV_ID
        obs = env.reset()
        assert obs.shape == (4, *env.observation_space.shape)
        env.step(np.zeros((4, 1)))
    finally:
        env.close()
