"""The Pendulum-v1 demonstration: experts, example script and benchmark script (tiny budgets)."""

from __future__ import annotations

import csv
import sys
from pathlib import Path

import numpy as np
import pytest
from stable_baselines3.common.env_util import make_vec_env

from mrmel_sb3 import MRMELVecEnv

ROOT = Path(__file__).resolve().parents[1]
# examples/ and benchmarks/ are script folders, not packages.
for folder in ("examples", "benchmarks"):
    if str(ROOT / folder) not in sys.path:
        sys.path.insert(0, str(ROOT / folder))

import pendulum_experts as pe  # noqa: E402
import pendulum_mrmel  # noqa: E402
import pendulum_sample_efficiency as bench  # noqa: E402


def random_obs(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    theta = rng.uniform(-np.pi, np.pi, n)
    return np.stack([np.cos(theta), np.sin(theta), rng.uniform(-8, 8, n)], axis=1).astype(np.float32)


@pytest.mark.parametrize("expert", [*pe.make_pendulum_experts(), pe.SwitchingController()], ids=lambda e: e.name)
def test_experts_are_vectorised(expert) -> None:
    obs = random_obs(17)
    batch = np.asarray(expert.act(obs))
    assert batch.shape == (17, 1)
    assert batch.dtype == np.float32
    assert np.all(np.abs(batch) <= pe.MAX_TORQUE)
    rows = np.concatenate([expert.act(obs[i : i + 1]) for i in range(len(obs))])
    np.testing.assert_allclose(batch, rows, rtol=1e-6)


def test_experts_behave_as_designed() -> None:
    # Balance pushes back towards upright; swing-up adds energy from rest at the bottom region.
    balance, swing = pe.BalanceExpert(), pe.EnergySwingUpExpert()
    tilted = np.array([[np.cos(0.2), np.sin(0.2), 0.0], [np.cos(-0.2), np.sin(-0.2), 0.0]], dtype=np.float32)
    assert balance.act(tilted)[0, 0] < 0 < balance.act(tilted)[1, 0]
    low = np.array([[-1.0, 0.0, 1.0], [-1.0, 0.0, -1.0], [np.cos(3.0), np.sin(3.0), 0.0]], dtype=np.float32)
    u = swing.act(low)[:, 0]
    # dE/dt = 3 θ̇ u > 0 below the upright energy, including the kick at rest.
    assert u[0] > 0 > u[1] and u[2] != 0


def test_pool_in_mrmel_vec_env() -> None:
    env = MRMELVecEnv(make_vec_env("Pendulum-v1", n_envs=3, seed=0), pe.make_pendulum_experts())
    env.reset()
    assert env.nominal_actions.shape == (3, 4, 1)
    assert env.action_space.expert_names == ("energy_swingup", "pd_balance", "zero", "const_push")
    env.close()


def test_no_expert_alone_solves_the_task() -> None:
    singles = {e.name: pe.rollout_controller(e, n_episodes=20, seed=1).mean() for e in pe.make_pendulum_experts()}
    switch = pe.rollout_controller(pe.SwitchingController(), n_episodes=20, seed=1).mean()
    assert max(singles.values()) < -400, singles
    assert switch > -300 > max(singles.values())


def test_example_runs_end_to_end(tmp_path: Path) -> None:
    result = pendulum_mrmel.main(
        timesteps=256, seed=0, tensorboard_log=str(tmp_path), n_eval_episodes=1, progress_bar=False, n_steps=32
    )
    assert np.isfinite(result["mean_return"])
    assert set(result["expert_share"]) == {"energy_swingup", "pd_balance", "zero", "const_push"}
    assert sum(result["expert_share"].values()) == pytest.approx(1.0)
    assert list(tmp_path.rglob("events.out.tfevents.*"))


def test_benchmark_runs_and_writes_outputs(tmp_path: Path) -> None:
    argv = ["--timesteps", "256", "--n-steps", "32", "--seeds", "0", "1", "--workers", "1"]
    argv += ["--eval-every", "128", "--eval-episodes", "1", "--reference-episodes", "2", "--out", str(tmp_path)]
    paths = bench.main(argv)
    for path in paths.values():
        assert path.is_file() and path.stat().st_size > 0
    with paths["per_seed_csv"].open() as f:
        rows = list(csv.DictReader(f))
    assert {(r["method"], r["seed"]) for r in rows} == {(m, s) for m in bench.METHODS for s in ("0", "1")}
    with paths["csv"].open() as f:
        header = next(csv.reader(f))
    assert header[:4] == ["timesteps", "PPO_mean", "PPO_std", "PPO_n_seeds"]
    assert "Steps to reach the threshold" in paths["markdown"].read_text()


def test_steps_to_threshold_and_ratio() -> None:
    grid = np.array([0, 10, 20, 30])
    assert bench.steps_to_threshold(grid, np.array([-900, -500, -200, -150]), -250) == 20
    assert bench.steps_to_threshold(grid, np.array([-900, -500, -400, -300]), -250) is None
    assert bench.format_ratio(20, 10, 30) == "2.00"
    assert bench.format_ratio(None, 10, 30).startswith("> 3.00")
    assert bench.format_ratio(20, None, 30).startswith("< 0.67")
