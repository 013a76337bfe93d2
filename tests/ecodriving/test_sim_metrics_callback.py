"""SimMetricsCallback: the simulations' traffic metrics logged per rollout, for Python-API users."""

from __future__ import annotations

import csv

import numpy as np
import pytest

pytest.importorskip("libsumo")

from stable_baselines3 import PPO
from stable_baselines3.common.logger import configure

from mrmel_sb3 import ActiveAgentRolloutBuffer, MRMELPolicy, MRMELVecEnv
from mrmel_sb3.ecodriving.callbacks import SIM_METRICS, SimMetricsCallback
from mrmel_sb3.ecodriving.experts import GLOSAExpert
from mrmel_sb3.ecodriving.vec_env import EcoDrivingVecEnv


def test_logs_the_mean_of_the_episodes_finished_in_each_rollout(tiny_context, scenario_cache, tmp_path) -> None:
    raw = EcoDrivingVecEnv(
        [tiny_context], n_sims=1, slots_per_sim=8, horizon=60.0, warmup=5.0, seed=1, cache_dir=scenario_cache
    )
    try:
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
        seen: list[int] = []

        class Spy(SimMetricsCallback):
            def _on_rollout_end(self) -> None:
                seen.append(len(raw.episode_metrics))
                super()._on_rollout_end()

        model.learn(9 * 40 * 8, callback=Spy())  # 9 rollouts of 20 s: an episode of 60 s ends every 3
        with (tmp_path / "progress.csv").open() as fh:
            logged = list(csv.DictReader(fh))
        episodes = raw.episode_metrics
        assert len(episodes) >= 3
        start = 0
        checked = 0
        for row, end in zip(logged, seen):
            window = episodes[start:end]
            start = end
            assert row["env/faults"] == "0"
            if not window:
                assert row.get("sim/co2_per_vehicle", "") == ""  # nothing finished: nothing logged
                continue
            for name in SIM_METRICS:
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
