"""TensorBoard logging of how MRMEL uses its experts (the paper's Figure 4 curve)."""

from __future__ import annotations

import warnings

from stable_baselines3.common.callbacks import BaseCallback

from mrmel_sb3.mixer import OBS_KEY
from mrmel_sb3.policies import MRMELActorCriticBase
from mrmel_sb3.vec_env import MRMELVecEnv, find_mrmel_wrapper


class ExpertUsageCallback(BaseCallback):
    """Log, once per rollout, what the :class:`~mrmel_sb3.MRMELVecEnv` under the model's env saw.

    Logged keys (prefix ``mrmel/``): ``expert_share/<name>`` (fraction of active env-steps that used each
    expert; mean gate weight with soft gating), ``nominal_mean/<name>`` (mean nominal action of each
    expert over active env-steps), ``residual_abs_mean`` (mean ``|residual|`` applied), and
    ``active_fraction`` when the rollout buffer is an active-agent buffer (the buffer measures it when
    it is sampled, so the value logged at a rollout's end is the previous rollout's; NaN at the first).

    ``residual_entropy`` and ``expert_entropy``: the two parts of the entropy apart (unweighted; SB3's
    ``train/entropy_loss`` is minus their weighted sum), averaged over the minibatches of the last
    update. They come from the policy's ``evaluate_actions`` (PPO, A2C, RecurrentPPO; TRPO has no
    entropy term), so they are logged from the second rollout on, in the same dump as ``train/*``.

    :param prefix: logger namespace
    :param verbose: verbosity level
    """

    def __init__(self, prefix: str = "mrmel", verbose: int = 0) -> None:
        super().__init__(verbose)
        self.prefix = prefix
        self.wrapper: MRMELVecEnv | None = None

    def _on_training_start(self) -> None:
        self.wrapper = find_mrmel_wrapper(self.model.get_env())
        if self.wrapper is None:
            raise ValueError(
                "ExpertUsageCallback: the model's env has no MRMELVecEnv in its wrapper stack; "
                "wrap the raw VecEnv with mrmel_sb3.MRMELVecEnv"
            )
        self.wrapper.reset_expert_usage()
        if not isinstance(self.model.policy, MRMELActorCriticBase):
            warnings.warn(
                f"ExpertUsageCallback: the policy is a {type(self.model.policy).__name__}, not an MRMEL policy; "
                "it treats the expert one-hot as a continuous action; use mrmel_sb3.MRMELPolicy",
                UserWarning,
                stacklevel=2,
            )
        else:
            self.model.policy.pop_entropy_stats()  # drop anything evaluated before training started

    def _on_step(self) -> bool:
        return True

    def _on_rollout_end(self) -> None:
        assert self.wrapper is not None
        for key, value in self.wrapper.expert_usage().items():
            if key != "samples":
                self.logger.record(f"{self.prefix}/{key}", value)
        fraction = getattr(getattr(self.model, "rollout_buffer", None), "active_fraction", None)
        if fraction is not None:
            # The buffer computes it when sampling, i.e. for the previous rollout; log what it knows.
            self.logger.record(f"{self.prefix}/active_fraction", fraction)
        policy = self.model.policy
        if isinstance(policy, MRMELActorCriticBase):
            for key, value in policy.pop_entropy_stats().items():
                self.logger.record(f"{self.prefix}/{key}", value)
        self.wrapper.reset_expert_usage()


class ActiveDecisionBudget(BaseCallback):
    """Count *agent decisions* (active slot-steps) and stop training when a budget of them is spent.

    In a many-agent slot env SB3's ``num_timesteps`` counts every slot of every step, empty ones included,
    so a budget in timesteps depends on how many slots happen to be empty. This callback counts the
    decisions actually taken: the slots whose observation (the one the action was taken on) has the
    ``active`` flag set. The running total lives on the model as ``model.av_decisions`` (saved and loaded
    with it, so a resumed run continues the count) and is logged as ``time/av_decisions``.

    Training stops at the first step of the first rollout that starts after the budget is reached, so
    every collected rollout is trained on (use ``model.learn(total_timesteps=<large>, callback=...)``).

    :param budget: decisions to train on (``None``: count only, never stop)
    :param active_index: column of the ``active`` flag in a flat observation (in its ``"observation"`` entry
        when :class:`~mrmel_sb3.vec_env.MRMELVecEnv` makes it a Dict, as with soft gating)
    :param active_key: key of the flag in a Dict observation (instead of ``active_index``)
    :param progress_bar: show a tqdm bar in decisions
    :param max_idle_rollouts: stop with an error after this many rollouts in a row without a single decision
        (e.g. scenarios at 0 % AVs): the budget would never be spent
    :param verbose: verbosity level
    """

    def __init__(
        self,
        budget: int | None,
        active_index: int | None = None,
        active_key: str | None = None,
        progress_bar: bool = False,
        max_idle_rollouts: int = 50,
        verbose: int = 0,
    ) -> None:
        super().__init__(verbose)
        if budget is not None and (not isinstance(budget, int) or budget < 1):
            raise ValueError(f"ActiveDecisionBudget: budget={budget!r} is invalid; must be None or an integer >= 1")
        if (active_index is None) == (active_key is None):
            raise ValueError("ActiveDecisionBudget: give exactly one of active_index and active_key")
        self.budget = budget
        self.active_index = active_index
        self.active_key = active_key
        self.progress_bar = progress_bar
        self._bar = None
        self._fresh_rollout = False
        self.max_idle_rollouts = int(max_idle_rollouts)
        self._idle = 0
        self._at_rollout_start = 0

    @property
    def decisions(self) -> int:
        """Decisions counted so far (over every run of this model)."""
        return int(getattr(self.model, "av_decisions", 0))

    def _on_training_start(self) -> None:
        if not hasattr(self.model, "av_decisions"):
            self.model.av_decisions = 0  # type: ignore[attr-defined]
        if self.progress_bar:
            from tqdm.auto import tqdm

            self._bar = tqdm(
                total=self.budget, initial=self._shown(self.decisions), desc="AV decisions", unit="dec", unit_scale=True
            )

    def _shown(self, decisions: int) -> int:
        """What the bar shows: the decisions, at most the budget (the last rollout runs past it to its end)."""
        return decisions if self.budget is None else min(decisions, self.budget)

    def _on_rollout_start(self) -> None:
        self._fresh_rollout = True
        self._at_rollout_start = self.decisions

    def _active_count(self) -> int:
        obs = self.model._last_obs  # the observation the actions of this step were taken on
        if self.active_key is not None:
            flags = obs[self.active_key]  # type: ignore[index]
        elif isinstance(obs, dict):  # MRMELVecEnv appended entries (soft gating): the task's observation is inside
            flags = obs[OBS_KEY][:, self.active_index]
        else:
            flags = obs[:, self.active_index]  # type: ignore[index]
        return int((flags > 0.5).sum())

    def _on_step(self) -> bool:
        if self._fresh_rollout:
            self._fresh_rollout = False
            if self.budget is not None and self.decisions >= self.budget:
                # this step is not trained on: keep SB3's count equal to the steps trained on (checkpoints)
                self.model.num_timesteps -= self.training_env.num_envs
                return False
        n = self._active_count()
        before = self.decisions
        self.model.av_decisions = before + n  # type: ignore[attr-defined]
        if self._bar is not None:
            self._bar.update(self._shown(before + n) - self._shown(before))
        return True

    def _on_rollout_end(self) -> None:
        self.logger.record("time/av_decisions", self.decisions)
        self._idle = self._idle + 1 if self.decisions == self._at_rollout_start else 0
        if self.budget is not None and self._idle >= self.max_idle_rollouts:
            raise RuntimeError(
                f"ActiveDecisionBudget: {self._idle} rollouts in a row without any agent decision (no active slot); "
                "the budget would never be spent: check the penetration rate and the scenarios"
            )

    def _on_training_end(self) -> None:
        if self._bar is not None:
            if self.budget is not None and self.decisions > self.budget:
                self._bar.set_postfix_str(f"{self.decisions} in all: the last rollout ran to its end", refresh=True)
            self._bar.close()
            self._bar = None
