"""SimMetricsCallback: the simulations' traffic metrics logged per rollout, for Python-API users."""

from __future__ import annotations

import csv

import numpy as np
import pytest

pytest.importorskip("libsumo")

from stable_baselines3 import PPO
from stable_baselines3.common.logger import configure

from mrmel_sb3 import ActiveAgentRolloutBuffer, MRMELPolicy, MRMELVecEnv
from mrmel_sb3.ecodriving.callbacks import EPISODE_METRICS, VEHICLE_METRICS, SimMetricsCallback
from mrmel_sb3.ecodriving.experts import GLOSAExpert
from mrmel_sb3.ecodriving.vec_env import EcoDrivingVecEnv


def _model(raw: EcoDrivingVecEnv, tmp_path) -> PPO:
    env = MRMELVecEnv(raw, [GLOSAExpert(raw.layout)], active_key=raw.layout.index("active"))
    active = raw.layout.index("active")
    model = PPO(
        MRMELPolicy,
        env,
        n_steps=40,
        batch_size=64,
        n_epochs=1,
        seed=0,
        device="cpu",
        rollout_buffer_class=ActiveAgentRolloutBuffer,
        rollout_buffer_kwargs={"active_index": active},
        policy_kwargs={"net_arch": [16], "active_index": active},
    )
    model.set_logger(configure(str(tmp_path), ["csv"]))
    return model


def _logged(tmp_path) -> list[dict[str, str]]:
    with (tmp_path / "progress.csv").open() as fh:
        return list(csv.DictReader(fh))


def test_logs_the_mean_of_the_episodes_finished_in_each_rollout(tiny_context, scenario_cache, tmp_path) -> None:
    raw = EcoDrivingVecEnv(
        [tiny_context], n_sims=1, slots_per_sim=8, horizon=60.0, warmup=5.0, seed=1, cache_dir=scenario_cache
    )
    try:
        model = _model(raw, tmp_path)
        seen: list[int] = []
        latest: list[list[tuple[float, float, float]]] = []

        class Spy(SimMetricsCallback):
            def _on_rollout_end(self) -> None:
                seen.append(len(raw.episode_metrics))
                latest.append(list(raw.completed_vehicles)[-self.vehicle_window :])
                super()._on_rollout_end()

        model.learn(9 * 40 * 8, callback=Spy(vehicle_window=5))  # 9 rollouts of 20 s: a 60 s episode ends every 3
        logged = _logged(tmp_path)
        episodes = raw.episode_metrics
        assert len(episodes) >= 3
        start = 0
        checked = 0
        for row, end, vehicles in zip(logged, seen, latest):
            window = episodes[start:end]
            start = end
            assert row["env/faults"] == "0"
            for k, name in enumerate(VEHICLE_METRICS):  # the rolling window of the latest completed vehicles
                if vehicles:
                    assert float(row[f"sim/{name}"]) == pytest.approx(np.mean([v[k] for v in vehicles]))
                else:
                    assert row.get(f"sim/{name}", "") == ""
            if not window:
                assert row.get("sim/throughput", "") == ""  # no episode finished: no episode count logged
                continue
            for name in EPISODE_METRICS:
                values = [v for v in (float(getattr(m, name)) for m in window) if np.isfinite(v)]
                if values:  # NaN (no vehicle completed) is left out of the mean
                    assert float(row[f"sim/{name}"]) == pytest.approx(np.mean(values))
                else:
                    assert row[f"sim/{name}"] == ""
            assert int(row["sim/episodes"]) == len(window)
            checked += 1
        assert checked >= 3
    finally:
        raw.close()


def test_needs_an_eco_driving_env() -> None:
    from helpers_envs import make_point_mass
    from stable_baselines3.common.vec_env import DummyVecEnv

    from mrmel_sb3 import ZeroExpert

    env = MRMELVecEnv(DummyVecEnv([make_point_mass]), [ZeroExpert(1)])
    model = PPO(MRMELPolicy, env, n_steps=8, batch_size=16, device="cpu")
    with pytest.raises(ValueError, match="has no episode_metrics"):
        model.learn(16, callback=SimMetricsCallback())
    with pytest.raises(ValueError, match="window=-1 is invalid"):
        SimMetricsCallback(window=-1)
    with pytest.raises(ValueError, match="vehicle_window=0 is invalid"):
        SimMetricsCallback(vehicle_window=0)


def test_traffic_metrics_are_logged_before_the_first_episode_ends(tiny_context, scenario_cache, tmp_path) -> None:
    """Per completed vehicle: the first points come with the first vehicles, not after a whole sim episode."""
    raw = EcoDrivingVecEnv(
        [tiny_context], n_sims=1, slots_per_sim=8, horizon=1000.0, warmup=5.0, seed=1, cache_dir=scenario_cache
    )
    try:
        model = _model(raw, tmp_path)
        model.learn(4 * 40 * 8, callback=SimMetricsCallback())  # 80 s of the 1000 s episode
        assert raw.episode_metrics == []  # the episode has not ended
        logged = _logged(tmp_path)
        last = logged[-1]
        assert int(last["sim/completed_vehicles"]) == raw.completed_count > 0
        for name in VEHICLE_METRICS:
            assert np.isfinite(float(last[f"sim/{name}"]))
        assert 0.0 <= float(last["env/uncontrolled_av_share"]) <= 1.0
        assert last.get("sim/throughput", "") == ""  # a count per episode: none ended
    finally:
        raw.close()


def test_completed_vehicles_add_up_to_the_episode_metrics(tiny_context, scenario_cache) -> None:
    """The vehicles handed out step by step are the ones each episode's metrics average, AV-steps alike."""
    raw = EcoDrivingVecEnv(
        [tiny_context], n_sims=1, slots_per_sim=2, horizon=60.0, warmup=5.0, seed=3, cache_dir=scenario_cache
    )
    try:
        raw.reset()
        bounds = [0]
        while len(raw.episode_metrics) < 2:
            _, _, _, infos = raw.step(np.zeros((raw.num_envs, 1), dtype=np.float32))
            assert all("sim_progress" not in info for info in infos)  # taken in by the env, not SB3's
            if "sim_episode" in infos[0]:
                bounds.append(raw.completed_count)
        vehicles = list(raw.completed_vehicles)
        for m, lo, hi in zip(raw.episode_metrics, bounds, bounds[1:]):
            assert hi - lo == m.throughput > 0
            for k, name in enumerate(VEHICLE_METRICS):
                assert np.mean([v[k] for v in vehicles[lo:hi]]) == pytest.approx(getattr(m, name))
        assert raw.av_steps.tolist() == [
            sum(m.av_steps_controlled for m in raw.episode_metrics),
            sum(m.av_steps_uncontrolled for m in raw.episode_metrics),
        ]
        assert raw.av_steps[1] > 0  # two slots: some AVs were left to SUMO
    finally:
        raw.close()
