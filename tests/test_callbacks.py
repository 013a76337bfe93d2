"""ExpertUsageCallback: TensorBoard scalars read back from the event files."""

from __future__ import annotations

import glob
import os
from typing import Any

import numpy as np
import pytest
from helpers_envs import ActiveFlagEnv, PointMassEnv, RecordingExpert
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback, CallbackList
from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from mrmel_sb3 import (
    ActiveAgentRolloutBuffer,
    ConstantExpert,
    ExpertUsageCallback,
    MRMELPolicy,
    MRMELVecEnv,
    ZeroExpert,
    find_mrmel_wrapper,
)

NAMES = ("p_ctrl", "c07", "zero")


class ChoiceCounter(BaseCallback):
    """Independent count of the experts chosen per rollout, from ``infos[i]["mrmel_expert"]``."""

    def __init__(self, n_experts: int) -> None:
        super().__init__()
        self.n_experts = n_experts
        self.current = np.zeros(n_experts)
        self.residuals: list[np.ndarray] = []
        self.rollouts: list[np.ndarray] = []
        self.residual_means: list[float] = []

    def _on_step(self) -> bool:
        for info in self.locals["infos"]:
            self.current[info["mrmel_expert"]] += 1
        wrapper = find_mrmel_wrapper(self.training_env)
        assert wrapper is not None
        self.residuals.append(np.abs(wrapper.last_residual).copy())
        return True

    def _on_rollout_end(self) -> None:
        self.rollouts.append(self.current.copy())
        self.residual_means.append(float(np.mean(self.residuals)))
        self.current[:] = 0
        self.residuals = []


def read_scalars(log_dir: str) -> dict[str, list[tuple[int, float]]]:
    files = glob.glob(os.path.join(log_dir, "**", "events.out.tfevents.*"), recursive=True)
    assert files, f"no event file under {log_dir}"
    acc = EventAccumulator(os.path.dirname(files[0]))
    acc.Reload()
    return {tag: [(e.step, e.value) for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}


def train_logged(env: Any, tmp_path: Any, n_rollouts: int = 3, **ppo_kwargs: Any) -> tuple[dict, ChoiceCounter]:
    model = PPO(
        MRMELPolicy,
        env,
        n_steps=8,
        batch_size=16,
        n_epochs=1,
        seed=0,
        device="cpu",
        policy_kwargs={"net_arch": [8]},
        tensorboard_log=str(tmp_path),
        **ppo_kwargs,
    )
    counter = ChoiceCounter(len(NAMES))
    model.learn(8 * env.num_envs * n_rollouts, callback=CallbackList([ExpertUsageCallback(), counter]))
    return read_scalars(str(tmp_path)), counter


def make_env(n_envs: int = 2, **kwargs: Any) -> MRMELVecEnv:
    venv = DummyVecEnv([lambda: PointMassEnv(dim=1) for _ in range(n_envs)])
    venv.seed(0)
    experts = [RecordingExpert("p_ctrl"), ConstantExpert(0.7, name="c07"), ZeroExpert(name="zero")]
    return MRMELVecEnv(venv, experts, **kwargs)


def test_expert_usage_is_logged_to_tensorboard(tmp_path: Any) -> None:
    scalars, counter = train_logged(make_env(), tmp_path)
    for name in NAMES:
        assert f"mrmel/expert_share/{name}" in scalars
        assert f"mrmel/nominal_mean/{name}" in scalars
    assert "mrmel/residual_abs_mean" in scalars
    assert "mrmel/samples" not in scalars
    assert "mrmel/active_fraction" not in scalars  # plain RolloutBuffer
    shares = np.array([[v for _, v in scalars[f"mrmel/expert_share/{name}"]] for name in NAMES]).T
    steps = [s for s, _ in scalars["mrmel/expert_share/c07"]]
    assert steps == [16, 32, 48]  # once per rollout, at num_timesteps
    np.testing.assert_allclose(shares.sum(axis=1), 1.0, atol=1e-6)
    # The logged shares are exactly the chosen experts' frequencies of each rollout.
    counts = np.stack(counter.rollouts)
    np.testing.assert_allclose(shares, counts / counts.sum(axis=1, keepdims=True), atol=1e-7)
    nominal_c07 = [v for _, v in scalars["mrmel/nominal_mean/c07"]]
    assert nominal_c07 == [float(np.float32(0.7))] * 3  # exactly ConstantExpert(0.7)
    assert [v for _, v in scalars["mrmel/nominal_mean/zero"]] == [0.0] * 3
    residual = [v for _, v in scalars["mrmel/residual_abs_mean"]]
    assert all(0.0 < r <= 1.0 for r in residual)  # residual bounds are ±1 here
    np.testing.assert_allclose(residual, counter.residual_means, rtol=1e-6)


def test_soft_gating_logs_mean_gate_weights(tmp_path: Any) -> None:
    scalars, _ = train_logged(make_env(gating="soft"), tmp_path, n_rollouts=2)
    shares = np.array([[v for _, v in scalars[f"mrmel/expert_share/{name}"]] for name in NAMES]).T
    np.testing.assert_allclose(shares.sum(axis=1), 1.0, atol=1e-6)
    assert np.all((shares > 0) & (shares < 1))
    assert [v for _, v in scalars["mrmel/nominal_mean/c07"]] == [float(np.float32(0.7))] * 2


def test_callback_finds_wrapper_under_vecnormalize_and_logs_active_fraction(tmp_path: Any) -> None:
    venv = DummyVecEnv([lambda i=i: ActiveFlagEnv(offset=i) for i in range(2)])
    mrmel = MRMELVecEnv(venv, [ConstantExpert(0.7, name="c07"), ZeroExpert(name="zero")], active_key=2)
    env = VecNormalize(mrmel, norm_obs=False)
    model = PPO(
        MRMELPolicy,
        env,
        n_steps=8,
        batch_size=8,
        n_epochs=1,
        seed=0,
        device="cpu",
        policy_kwargs={"net_arch": [8]},
        tensorboard_log=str(tmp_path),
        rollout_buffer_class=ActiveAgentRolloutBuffer,
    )
    model.learn(48, callback=ExpertUsageCallback())
    scalars = read_scalars(str(tmp_path))
    assert "mrmel/active_fraction" in scalars
    fractions = [v for _, v in scalars["mrmel/active_fraction"]]
    assert len(fractions) == 3 and all(0.0 < f < 1.0 for f in fractions[1:])
    shares = np.array([[v for _, v in scalars[f"mrmel/expert_share/{n}"]] for n in ("c07", "zero")]).T
    np.testing.assert_allclose(shares.sum(axis=1), 1.0, atol=1e-6)
    assert [v for _, v in scalars["mrmel/nominal_mean/c07"]] == [float(np.float32(0.7))] * 3


def test_callback_without_wrapper_is_refused() -> None:
    from stable_baselines3 import A2C

    model = A2C("MlpPolicy", DummyVecEnv([PointMassEnv]), n_steps=4, device="cpu")
    with pytest.raises(ValueError, match="no MRMELVecEnv in its wrapper stack") as err:
        model.learn(8, callback=ExpertUsageCallback())
    assert "\n" not in str(err.value)


def test_residual_and_expert_entropies_are_logged_apart(tmp_path: Any) -> None:
    env = make_env()
    model = PPO(
        MRMELPolicy,
        env,
        n_steps=8,
        batch_size=16,
        n_epochs=1,
        seed=0,
        device="cpu",
        ent_coef=0.01,
        policy_kwargs={"net_arch": [8], "residual_entropy_weight": 2.0, "expert_entropy_weight": 0.5},
        tensorboard_log=str(tmp_path),
    )
    model.learn(16 * 4, callback=ExpertUsageCallback())
    scalars = read_scalars(str(tmp_path))
    residual = dict(scalars["mrmel/residual_entropy"])
    expert = dict(scalars["mrmel/expert_entropy"])
    loss = dict(scalars["train/entropy_loss"])
    # Logged from the second rollout on, in the same dump as the update they measure.
    assert sorted(residual) == sorted(expert) == sorted(loss) == [32, 48, 64]
    # First update: the Gaussian entropy at log_std = 0 in closed form; a near-uniform choice of 3.
    assert residual[32] == pytest.approx(0.5 * np.log(2 * np.pi * np.e), rel=1e-6)
    assert 0.99 * np.log(3) < expert[32] <= np.log(3) + 1e-6
    # One minibatch per update: SB3's entropy loss is minus the weighted sum of the two.
    for step in loss:
        assert loss[step] == pytest.approx(-(2.0 * residual[step] + 0.5 * expert[step]), rel=1e-5)
