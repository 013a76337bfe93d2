"""ActiveDecisionBudget: budgets in agent decisions (active slot-steps), not in slot-steps."""

from __future__ import annotations

import numpy as np
import pytest
from helpers_envs import ActiveFlagEnv
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.vec_env import DummyVecEnv

from mrmel_sb3 import (
    ActiveAgentRolloutBuffer,
    ActiveDecisionBudget,
    ConstantExpert,
    MRMELPolicy,
    MRMELVecEnv,
    ZeroExpert,
)


def _model(gating: str = "hard") -> PPO:
    venv = DummyVecEnv([lambda i=i: ActiveFlagEnv(episode_length=4, offset=i) for i in range(3)])
    venv.seed(0)
    env = MRMELVecEnv(venv, [ConstantExpert(0.5, name="half"), ZeroExpert()], gating=gating, active_key=2)
    return PPO(
        MRMELPolicy,
        env,
        n_steps=12,
        batch_size=6,
        n_epochs=1,
        seed=0,
        device="cpu",
        policy_kwargs={"net_arch": [8]},
        rollout_buffer_class=ActiveAgentRolloutBuffer,
        rollout_buffer_kwargs={"active_index": 2},
    )


class CountActive(BaseCallback):
    """Independent count of the active flags of the observations actions were taken on."""

    def __init__(self) -> None:
        super().__init__()
        self.active = 0
        self.rollouts = 0

    def _on_step(self) -> bool:
        obs = self.model._last_obs
        self.active += int(((obs["observation"] if isinstance(obs, dict) else obs)[:, 2] > 0.5).sum())
        return True

    def _on_rollout_end(self) -> None:
        self.rollouts += 1


@pytest.mark.parametrize("gating", ["hard", "soft"])  # soft gating: Dict observations (nominal actions appended)
def test_counts_active_decisions_and_stops_at_a_rollout_boundary(gating):
    model = _model(gating)
    budget = ActiveDecisionBudget(50, active_index=2)
    count = CountActive()
    model.learn(10**9, callback=[count, budget])
    # every third episode of each slot is an empty dummy: fewer decisions than slot-steps
    # the step that stopped training is not trained on and not counted (at most one step of 3 slots)
    assert 0 <= count.active - model.av_decisions <= 3
    assert model.av_decisions < model.num_timesteps
    assert model.av_decisions >= 50
    # it stopped at the first rollout after the budget: the last full rollout crossed it
    per_rollout = 12 * 3
    assert model.num_timesteps % per_rollout == 0  # the step that stopped it is not counted as trained on
    assert model.av_decisions - 50 < per_rollout


def test_progress_bar_stops_at_its_total(capsys):
    """The last rollout runs past the budget to its end; the bar ends at the budget, not beyond it."""
    model = _model()
    budget = ActiveDecisionBudget(50, active_index=2, progress_bar=True)
    shown: list[tuple[int, int]] = []

    class Watch(BaseCallback):
        def _on_step(self) -> bool:
            shown.append((budget._bar.n, budget._bar.total))  # type: ignore[union-attr]
            return True

    model.learn(10**9, callback=[budget, Watch()])
    assert model.av_decisions > 50  # the case at hand: the last rollout went past the budget
    assert max(n for n, _ in shown) == 50 and {total for _, total in shown} == {50}
    assert "the last rollout ran to its end" in capsys.readouterr().err
    # resumed past its budget: the bar starts full, not beyond
    again = ActiveDecisionBudget(40, active_index=2, progress_bar=True)
    again.init_callback(model)
    again.on_training_start(locals(), globals())
    assert again._bar.n == again._bar.total == 40  # type: ignore[union-attr]
    again.on_training_end()


def test_count_survives_save_and_load(tmp_path):
    model = _model()
    model.learn(10**9, callback=ActiveDecisionBudget(30, active_index=2))
    spent = model.av_decisions
    model.save(tmp_path / "m.zip")
    loaded = PPO.load(tmp_path / "m.zip", env=model.get_env(), device="cpu")
    assert loaded.av_decisions == spent
    loaded.learn(10**9, callback=ActiveDecisionBudget(spent + 30, active_index=2), reset_num_timesteps=False)
    assert loaded.av_decisions >= spent + 30


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"budget": 0, "active_index": 2}, "budget=0 is invalid"),
        ({"budget": 10}, "exactly one of active_index and active_key"),
        ({"budget": 10, "active_index": 2, "active_key": "x"}, "exactly one of"),
    ],
)
def test_bad_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        ActiveDecisionBudget(**kwargs)


def test_dummy_env_sanity():
    env = ActiveFlagEnv()
    obs, _ = env.reset(seed=0)
    assert obs.shape == (3,) and np.isfinite(obs).all()


def test_a_run_without_any_decision_stops_with_an_error():

    class Empty(ActiveFlagEnv):
        def reset(self, *, seed=None, options=None):
            _, info = super().reset(seed=seed, options=options)
            self.active = False
            return np.zeros(3, dtype=np.float32), info

    venv = DummyVecEnv([Empty for _ in range(2)])
    env = MRMELVecEnv(venv, [ZeroExpert()], active_key=2)
    model = PPO(
        MRMELPolicy,
        env,
        n_steps=4,
        batch_size=8,
        n_epochs=1,
        device="cpu",
        policy_kwargs={"net_arch": [8]},
        rollout_buffer_class=ActiveAgentRolloutBuffer,
        rollout_buffer_kwargs={"active_index": 2},
    )
    with (
        pytest.raises(RuntimeError, match="3 rollouts in a row without any agent decision"),
        pytest.warns(RuntimeWarning),
    ):
        model.learn(10**6, callback=ActiveDecisionBudget(100, active_index=2, max_idle_rollouts=3))
