"""SUMO faults injected for real: a killed worker, libsumo errors in a step, corrupt networks."""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import signal
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("libsumo")

from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback

from mrmel_sb3.ecodriving.faults import ScenarioFailure
from mrmel_sb3.ecodriving.scenarios import ScenarioSet
from mrmel_sb3.ecodriving.vec_env import EcoDrivingVecEnv

CITY = Path(__file__).resolve().parents[1] / "fixtures" / "intersectionzoo" / "testville"
FAST = {
    "horizon": 60.0,
    "warmup": 20.0,
}  # 80 control steps per sim episode; AVs reach the control region in the warm-up


def _steps(env: EcoDrivingVecEnv, n: int) -> list:
    out = []
    for _ in range(n):
        out.append(env.step(np.zeros((env.num_envs, 1), dtype=np.float32)))
    return out


def _active(env: EcoDrivingVecEnv, obs: np.ndarray, sim: int) -> np.ndarray:
    s = env.slots_per_sim
    return obs[sim * s : (sim + 1) * s, env.layout.index("active")] > 0.5


@pytest.fixture()
def good(tiny_context_factory):
    return tiny_context_factory("good", penetration=1.0)


@pytest.fixture()
def truncated(tiny_context_factory, tiny_built_scenario, tmp_path):
    """The tiny context on a copy of its network cut in half (not even XML)."""
    text = Path(tiny_built_scenario.net_file).read_text()
    bad = tmp_path / "truncated.net.xml"
    bad.write_text(text[: len(text) // 2])
    return tiny_context_factory("truncated", penetration=1.0).replace(net_file=str(bad))


def test_killed_worker_restarts_on_the_next_scenario(good, tiny_context_factory, scenario_cache):
    scenarios = [good, tiny_context_factory("other", penetration=1.0)]
    env = EcoDrivingVecEnv(scenarios, n_sims=2, slots_per_sim=4, seed=1, cache_dir=scenario_cache, **FAST)
    try:
        env.reset()
        obs = _steps(env, 8)[-1][0]
        assert _active(env, obs, 1).any()
        old_pid = env.worker_pids[1]
        running = env.get_attr("scenario_name", indices=[4])[0]
        os.kill(old_pid, signal.SIGKILL)
        with pytest.warns(RuntimeWarning, match=rf"simulation 1 failed on scenario '{running}'.*SIGKILL"):
            new_obs, rewards, dones, infos = env.step(np.zeros((8, 1), dtype=np.float32))
        # the killed simulation's slots: done, truncated when active, terminal observation = last observation
        assert dones[4:].all() and not any("mrmel_fault" in i for i in infos[:4])
        for i in range(4, 8):
            assert infos[i]["mrmel_fault"]["scenario"] == running
            np.testing.assert_array_equal(infos[i]["terminal_observation"], obs[i])
            assert infos[i].get("TimeLimit.truncated", False) == bool(obs[i, env.layout.index("active")])
            assert rewards[i] == 0.0
        assert [(f["sim"], f["scenario"]) for f in env.fault_log] == [(1, running)]
        assert "SIGKILL" in env.fault_log[0]["error"] and env.fault_log[0]["time"] > 0
        assert env.worker_pids[1] != old_pid and env.worker_pids[0] is not None
        # a new process on the next scenario: the slots come back, training goes on
        assert _active(env, new_obs, 1).any()
        assert env.get_attr("_episode", indices=[4])[0] == 2  # sampler restored, one more episode drawn
        results = _steps(env, 100)  # past the horizon of both simulations
        assert all(np.isfinite(r[1]).all() for r in results)
        assert len(env.episode_metrics) >= 2 and len(env.fault_log) == 1
    finally:
        env.close()


def test_libsumo_errors_during_a_step(good, scenario_cache):
    env = EcoDrivingVecEnv([good], slots_per_sim=4, start_method="inprocess", cache_dir=scenario_cache, **FAST)
    try:
        env.reset()
        _steps(env, 5)
        for kind, error in (("traci", "TraCIException"), ("fatal", "FatalTraCIError")):
            env.inject_fault(0, kind)
            with pytest.warns(RuntimeWarning, match=error):
                obs, _, dones, infos = env.step(np.zeros((4, 1), dtype=np.float32))
            assert dones.all() and all(error in i["mrmel_fault"]["error"] for i in infos)
            assert all("terminal_observation" in i for i in infos)
            assert _active(env, obs, 0).any()  # restarted in this process, slots filled again
            _steps(env, 3)
        assert [f["error"].split(":")[0] for f in env.fault_log] == ["TraCIException", "FatalTraCIError"]
        assert env.excluded_scenarios == {}  # two different faults, each followed by a good start: not 2 in a row
    finally:
        env.close()


def test_corrupt_network_is_excluded_and_training_goes_on(good, truncated, scenario_cache):
    env = EcoDrivingVecEnv(
        [truncated, good],
        slots_per_sim=4,
        start_method="inprocess",
        cache_dir=scenario_cache,
        max_scenario_failures=2,
        seed=0,
        **FAST,
    )
    try:
        with pytest.warns(RuntimeWarning) as record:
            env.reset()
            for _ in range(20):  # a few sim episodes: the bad scenario is drawn and fails at every start
                _steps(env, 50)
                if env.excluded_scenarios:
                    break
        assert list(env.excluded_scenarios) == [0]
        assert env.excluded_scenarios[0]["scenario"] == "truncated" and env.excluded_scenarios[0]["failures"] == 2
        assert any("'truncated' failed 2 times in a row" in str(w.message) for w in record)
        bad = [f for f in env.fault_log if f["scenario"] == "truncated"]
        assert len(bad) == 2 and bad[-1].get("excluded") and all("ParseError" in f["error"] for f in bad)
        n_faults = len(env.fault_log)
        # only the good scenario from now on
        _steps(env, 120)
        assert len(env.fault_log) == n_faults
        assert env.get_attr("scenario_name") == ["good"] * 4
        assert {m.scenario for m in env.episode_metrics[-2:]} == {"good"}
    finally:
        env.close()


def test_network_that_sumo_rejects_is_excluded(good, tmp_path, scenario_cache):
    # an IntersectionZoo folder whose net parses as XML but that SUMO refuses to load (libsumo raises
    # TraCIException; at times SUMO even segfaults and takes the worker with it: both are handled)
    city = tmp_path / "crashville"
    shutil.copytree(CITY, city)
    crash = ScenarioSet.from_intersectionzoo(city, penetration=1.0, tasks="intersection")[0]
    net = Path(crash.net_file)
    net.write_text(re.sub(r'shape="[^"]*"', 'shape="garbage"', net.read_text()))
    env = EcoDrivingVecEnv([crash, good], n_sims=1, slots_per_sim=4, seed=0, cache_dir=scenario_cache, **FAST)
    try:
        with pytest.warns(RuntimeWarning, match="crashville/0"):
            env.reset()
            for _ in range(10):
                if env.excluded_scenarios:
                    break
                _steps(env, 50)
        assert env.excluded_scenarios[0]["scenario"] == "crashville/0"
        crashes = [f for f in env.fault_log if f["scenario"] == "crashville/0"]
        assert len(crashes) == 3
        assert all("TraCIException" in f["error"] or "worker process" in f["error"] for f in crashes)
        assert all(f["scenario"] == "crashville/0" for f in env.fault_log)  # blamed on the scenario loading
        obs = _steps(env, 10)[-1][0]
        assert _active(env, obs, 0).any() and env.get_attr("scenario_name", indices=[0]) == ["good"]
    finally:
        env.close()


def test_only_bad_scenarios_stop_with_one_line(truncated, scenario_cache):
    env = EcoDrivingVecEnv([truncated], slots_per_sim=2, start_method="inprocess", cache_dir=scenario_cache, **FAST)
    try:
        with pytest.warns(RuntimeWarning), pytest.raises(ScenarioFailure) as err:
            env.reset()
        message = str(err.value)
        assert "\n" not in message
        assert re.search(r"scenario 'truncated' failed 3 times in a row \(last error: ParseError: .+\)", message)
        assert "no scenario is left" in message
        assert len(env.fault_log) == 3
    finally:
        env.close()


class _KillOnce(BaseCallback):
    def __init__(self, at: int) -> None:
        super().__init__()
        self.at, self.killed = at, False

    def _on_step(self) -> bool:
        if not self.killed and self.n_calls == self.at:
            env = self.training_env
            os.kill(env.worker_pids[0], signal.SIGKILL)
            self.killed = True
        return True


def test_ppo_learns_across_a_killed_worker(good, scenario_cache):
    env = EcoDrivingVecEnv([good], n_sims=2, slots_per_sim=4, seed=2, cache_dir=scenario_cache, **FAST)
    try:
        model = PPO("MlpPolicy", env, n_steps=16, batch_size=64, n_epochs=1, seed=0, device="cpu")
        callback = _KillOnce(at=10)
        with pytest.warns(RuntimeWarning, match="SIGKILL"):
            model.learn(total_timesteps=2 * 16 * env.num_envs, callback=callback)
        assert callback.killed and model.num_timesteps == 2 * 16 * env.num_envs
        assert [f["sim"] for f in env.fault_log] == [0]
    finally:
        env.close()


def test_a_worker_that_stops_answering_is_killed_and_restarted(good, scenario_cache):
    """``step_timeout``: a frozen worker (SIGSTOP) is handled like a dead one, the fault names the timeout."""
    env = EcoDrivingVecEnv(
        [good], n_sims=1, slots_per_sim=4, seed=0, cache_dir=scenario_cache, step_timeout=30.0, **FAST
    )
    try:
        env.reset()
        _steps(env, 3)
        frozen = env.worker_pids[0]
        os.kill(frozen, signal.SIGSTOP)
        with pytest.warns(RuntimeWarning, match="did not answer within 30 s"):
            _obs, rewards, dones, infos = env.step(np.zeros((4, 1), dtype=np.float32))
        assert dones.all() and all("mrmel_fault" in i for i in infos) and (rewards == 0).all()
        assert env.worker_pids[0] != frozen and len(env.fault_log) == 1
        assert "did not answer within 30 s" in env.fault_log[0]["error"]
        results = _steps(env, 5)  # training goes on with the new worker
        assert all(np.isfinite(r[1]).all() for r in results)
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.kill(frozen, signal.SIGKILL)
        env.close()
