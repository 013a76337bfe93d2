"""EcoDrivingVecEnv: SB3 VecEnv contract over worker processes, and a short PPO run."""

from __future__ import annotations

import numpy as np
import pytest
from gymnasium import spaces

pytest.importorskip("libsumo")

from stable_baselines3 import PPO
from stable_baselines3.common.vec_env import VecEnv

from mrmel_sb3.ecodriving.experts import IDMExpert
from mrmel_sb3.ecodriving.vec_env import EcoDrivingVecEnv


@pytest.fixture()
def scenarios(tiny_context):
    return [tiny_context.replace(penetration=1.0), tiny_context.replace(penetration=0.5)]


def test_vec_env_contract(scenarios, scenario_cache):
    env = EcoDrivingVecEnv(scenarios, n_sims=2, slots_per_sim=8, horizon=60.0, seed=3, cache_dir=scenario_cache)
    try:
        assert isinstance(env, VecEnv) and env.num_envs == 16
        assert env.observation_space == env.layout.observation_space()
        assert isinstance(env.action_space, spaces.Box) and env.action_space.shape == (1,)
        assert env.action_space.low[0] == -3.0 and env.action_space.high[0] == 3.0
        obs = env.reset()
        assert obs.shape == (16, env.layout.size) and obs.dtype == np.float32
        idm = IDMExpert(env.layout)
        episodes, sim_episodes, truncated = 0, 0, 0
        for _ in range(80):  # horizon 60 s = 70 control steps per sim episode
            obs, rewards, dones, infos = env.step(idm.act(obs))
            assert obs.shape == (16, env.layout.size) and rewards.shape == (16,) and dones.shape == (16,)
            assert len(infos) == 16 and {i["sim_index"] for i in infos} == {0, 1}
            for i, info in enumerate(infos):
                if dones[i]:
                    assert "terminal_observation" in info
                episodes += "episode" in info
                truncated += bool(info.get("TimeLimit.truncated"))
                if "sim_episode" in info:
                    assert i in (0, 8)
                    sim_episodes += 1
        assert episodes > 0 and truncated > 0 and sim_episodes == 2
        assert len(env.episode_metrics) == 2
        assert all(m is not None for m in env.metrics())
        assert env.get_attr("render_mode") == [None] * 16
        assert env.get_attr("n_slots", indices=[0, 9]) == [8, 8]
        assert env.env_method("observations", indices=[3])[0].shape == (8, env.layout.size)
        assert env.env_is_wrapped(object) == [False] * 16  # type: ignore[arg-type]
    finally:
        env.close()


def test_nan_action_names_the_env(scenarios, scenario_cache):
    env = EcoDrivingVecEnv(scenarios[:1], n_sims=1, slots_per_sim=4, horizon=60.0, cache_dir=scenario_cache)
    try:
        env.reset()
        actions = np.zeros((4, 1), dtype=np.float32)
        actions[3] = np.nan
        with pytest.raises(ValueError, match=r"action for env 3 \(sim 0, slot 3\) is nan"):
            env.step(actions)
        with pytest.raises(ValueError, match="shape"):
            env.step(np.zeros((5, 1)))
    finally:
        env.close()


def test_worker_errors_surface_as_value_errors(tiny_context, scenario_cache):
    env = EcoDrivingVecEnv([tiny_context], n_sims=1, slots_per_sim=2, horizon=60.0, cache_dir=scenario_cache)
    try:
        with pytest.raises(ValueError, match=r"actions of shape \(3, 1\)"):
            env.env_method("check_actions", np.zeros((3, 1)))
        env.set_attr("lane_change_guard", False)
        assert env.get_attr("lane_change_guard") == [False, False]
    finally:
        env.close()


def test_argument_validation(tiny_context):
    with pytest.raises(ValueError, match="n_sims"):
        EcoDrivingVecEnv([tiny_context], n_sims=0)
    with pytest.raises(ValueError, match="slots_per_sim"):
        EcoDrivingVecEnv([tiny_context], slots_per_sim=0)
    with pytest.raises(ValueError, match="inprocess"):
        EcoDrivingVecEnv([tiny_context], n_sims=2, start_method="inprocess")
    with pytest.raises(ValueError, match="start_method"):
        EcoDrivingVecEnv([tiny_context], start_method="threads")
    with pytest.raises(ValueError, match="scenarios"):
        EcoDrivingVecEnv([])
    with pytest.raises(ValueError, match="render_mode"):
        EcoDrivingVecEnv([tiny_context], render_mode="rgb_array")


@pytest.mark.slow
def test_ppo_learns_on_the_vec_env(scenarios, scenario_cache):
    env = EcoDrivingVecEnv(scenarios, n_sims=2, slots_per_sim=8, horizon=60.0, seed=0, cache_dir=scenario_cache)
    try:
        model = PPO("MlpPolicy", env, n_steps=64, batch_size=256, n_epochs=1, seed=0, device="cpu")
        model.learn(total_timesteps=2048)
        assert model.num_timesteps >= 2048
        actions, _ = model.predict(env.reset(), deterministic=True)
        assert actions.shape == (16, 1)
    finally:
        env.close()


def test_inprocess_single_simulation(scenarios, scenario_cache):
    env = EcoDrivingVecEnv(
        scenarios[:1], n_sims=1, slots_per_sim=4, horizon=60.0, start_method="inprocess", cache_dir=scenario_cache
    )
    try:
        obs = env.reset()
        obs, _rewards, _dones, infos = env.step(np.zeros((4, 1), dtype=np.float32))
        assert obs.shape == (4, env.layout.size) and len(infos) == 4
    finally:
        env.close()


def test_sb3_evaluate_policy_warns_and_points_to_the_eco_driving_evaluation(tiny_context, scenario_cache):
    from stable_baselines3.common.evaluation import evaluate_policy

    from mrmel_sb3.ecodriving.vec_env import EcoDrivingVecEnv

    env = EcoDrivingVecEnv(
        [tiny_context], slots_per_sim=4, start_method="inprocess", horizon=40.0, cache_dir=scenario_cache
    )

    class Zero:
        def predict(self, obs, state=None, episode_start=None, deterministic=True):
            return np.zeros((len(obs), 1), dtype=np.float32), None

    try:
        with pytest.warns(UserWarning, match="evaluate_policy / EvalCallback count every slot's episodes.*run_tasks"):
            evaluate_policy(Zero(), env, n_eval_episodes=2, warn=False)
    finally:
        env.close()
