"""CounterfactualGatePPO: the expert choice credited by Q(s, a_k) − E_π Q(s, a_j); trains, saves, loads."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch as th
from helpers_envs import PointMassEnv
from stable_baselines3 import PPO
from stable_baselines3.common.buffers import DictRolloutBuffer
from stable_baselines3.common.vec_env import DummyVecEnv
from test_bad_input import one_line_error

from mrmel_sb3 import ConstantExpert, MRMELPolicy, MRMELVecEnv, ZeroExpert
from research.counterfactual import CounterfactualGatePPO, GateCreditEvaluation

ROOT = Path(__file__).resolve().parents[1]


def pool() -> list:
    return [ConstantExpert([0.5], name="up"), ConstantExpert([-0.5], name="down"), ZeroExpert(1)]


def env(nominal: bool = True, gating: str = "hard", n: int = 4) -> MRMELVecEnv:
    inner = DummyVecEnv([lambda: PointMassEnv(dim=1, max_steps=10) for _ in range(n)])
    return MRMELVecEnv(inner, pool(), gating=gating, append_nominal_actions=nominal)


def model(venv: MRMELVecEnv, **kwargs: object) -> CounterfactualGatePPO:
    settings: dict = {
        "n_steps": 32,
        "batch_size": 64,
        "n_epochs": 4,
        "seed": 0,
        "device": "cpu",
        "policy_kwargs": {"net_arch": [16], "gate_critic_arch": [16]},
    }
    settings.update(kwargs)
    return CounterfactualGatePPO(MRMELPolicy, venv, **settings)  # type: ignore[arg-type]


class FixedActionValue(th.nn.Module):
    """Q(s, a) = slope · a: an action value of the applied action alone, with no parameters. Linear, so the
    experts' counterfactual advantages ``slope · (nominal_k − E nominal)`` do not depend on the residual."""

    def __init__(self, slope: float) -> None:
        super().__init__()
        self.slope = slope

    def forward(self, x: th.Tensor) -> th.Tensor:
        return self.slope * x[..., -1:]


@pytest.mark.parametrize(("slope", "winner"), [(1.0, 0), (-1.0, 1)], ids=["up", "down"])
def test_the_gate_moves_to_the_expert_with_the_highest_action_value(slope: float, winner: int) -> None:
    """Whatever the reward, the choice follows Q: with Q rising (falling) in the action the gate learns the
    expert of the highest (lowest) nominal action; it starts uniform over three."""
    venv = env()
    m = model(venv, learning_rate=3e-3)
    m.policy.action_value_net = FixedActionValue(slope)
    obs = venv.reset()
    before = m.policy.expert_probabilities(m.policy.obs_to_tensor(obs)[0]).mean(dim=0)
    assert np.allclose(before.numpy(), 1 / 3, atol=0.05)
    m.learn(6 * 32 * 4)
    after = m.policy.expert_probabilities(m.policy.obs_to_tensor(venv.reset())[0]).mean(dim=0)
    assert after[winner] > 0.6, after
    assert m.logger.name_to_value["train/gate_advantage_std"] > 0


@pytest.mark.parametrize("credit", ["counterfactual", "baseline"])
def test_gate_advantages_are_the_chosen_value_or_return_against_the_gates_expectation(credit: str) -> None:
    m = model(env(), credit=credit)
    q = th.tensor([[1.0, 2.0, 4.0], [0.0, -1.0, 3.0]])
    probs = th.tensor([[0.5, 0.25, 0.25], [0.2, 0.2, 0.6]])
    ev = GateCreditEvaluation(th.zeros(2, 1), th.zeros(2), th.zeros(2), th.zeros(2), th.tensor([2, 1]), probs, q)
    returns = th.tensor([10.0, -5.0])
    expected_baseline = th.tensor([2.0, 1.6])  # Σ_j π_j Q_j
    chosen = th.tensor([4.0, -1.0]) if credit == "counterfactual" else returns
    np.testing.assert_allclose(m.gate_advantages(ev, returns).numpy(), (chosen - expected_baseline).numpy(), rtol=1e-6)


def test_the_two_parts_log_probabilities_add_up_to_the_rollouts_joint_one() -> None:
    """The split ratios rest on log π(k|s) + log N(r|s) = the stored joint log-probability, over indexed
    minibatches that cover every sample once (lr 0: the policy after learn is the one that collected)."""
    m = model(env(), learning_rate=0.0)
    m.learn(32 * 4)
    buffer = m.rollout_buffer
    seen = []
    for indices, data in buffer.get_indexed(50):  # type: ignore[attr-defined]
        with th.no_grad():
            ev = m.policy.evaluate_gate_credit(data.observations, data.actions)
        np.testing.assert_allclose(
            (ev.gate_log_prob + ev.residual_log_prob).numpy(), data.old_log_prob.numpy(), rtol=1e-5, atol=1e-5
        )
        assert ev.action_values.shape == (len(indices), 3)
        seen.append(indices)
    assert sorted(np.concatenate(seen).tolist()) == list(range(32 * 4))


def test_action_values_use_each_experts_nominal_with_the_same_clipped_residual() -> None:
    venv = env(n=2)
    m = model(venv)
    m.policy.action_value_net = FixedActionValue(1.0)  # Q = a: reads back the applied action
    obs = m.policy.obs_to_tensor(venv.reset())[0]
    actions = th.tensor([[0.25, 1.0, 0.0, 0.0], [5.0, 0.0, 0.0, 1.0]])  # the second residual is clipped to 1
    with th.no_grad():
        ev = m.policy.evaluate_gate_credit(obs, actions)
    applied = np.array([[0.75, -0.25, 0.25], [1.5, 0.5, 1.0]])
    np.testing.assert_allclose(ev.action_values.numpy(), applied, rtol=1e-6)
    np.testing.assert_array_equal(ev.expert.numpy(), [0, 2])


def test_save_load_round_trip_and_plain_ppo_load_predict_the_same(tmp_path: Path) -> None:
    venv = env()
    m = model(venv)
    m.learn(32 * 4)
    m.save(tmp_path / "cf.zip")
    obs = venv.reset()
    expected, _ = m.predict(obs, deterministic=True)
    m.credit = "baseline"
    m.save(tmp_path / "cf.zip")
    again = CounterfactualGatePPO.load(tmp_path / "cf.zip", env=venv, device="cpu")
    assert (
        isinstance(again, CounterfactualGatePPO)
        and hasattr(again.policy, "action_value_net")
        and again.credit == "baseline"
    )
    np.testing.assert_array_equal(again.predict(obs, deterministic=True)[0], expected)
    # evaluation loads with PPO: the policy (with its head) is all it needs to drive
    np.testing.assert_array_equal(
        PPO.load(tmp_path / "cf.zip", device="cpu").predict(obs, deterministic=True)[0], expected
    )
    again.learn(32 * 4)  # and it trains on after loading


def test_bad_setups_are_refused_in_one_line() -> None:
    one_line_error(lambda: CounterfactualGatePPO("MlpPolicy", env()), r"policy='MlpPolicy' is not supported")  # type: ignore[arg-type]
    one_line_error(
        lambda: model(env(), credit="oracle"), r"credit='oracle' is invalid; allowed: \['counterfactual', 'baseline'\]"
    )
    one_line_error(lambda: model(env(nominal=False)), r"the action-value head needs the nominal actions")
    one_line_error(lambda: model(env(gating="soft")), r"the action-value head needs hard gating")
    one_line_error(lambda: model(env(), rollout_buffer_class=DictRolloutBuffer), r"has no get_indexed\(\)")
    one_line_error(
        lambda: model(env(), policy_kwargs={"net_arch": [16], "gate_critic_arch": [0]}),
        r"gate_critic_arch=\[0\] is invalid",
    )
