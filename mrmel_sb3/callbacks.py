"""TensorBoard logging of how MRMEL uses its experts (the paper's Figure 4 curve)."""

from __future__ import annotations

import warnings

from stable_baselines3.common.callbacks import BaseCallback

from mrmel_sb3.policies import MRMELActorCriticBase
from mrmel_sb3.vec_env import MRMELVecEnv, find_mrmel_wrapper


class ExpertUsageCallback(BaseCallback):
    """Log, once per rollout, what the :class:`~mrmel_sb3.MRMELVecEnv` under the model's env saw.

    Logged keys (prefix ``mrmel/``): ``expert_share/<name>`` (fraction of active env-steps that used each
    expert; mean gate weight with soft gating), ``nominal_mean/<name>`` (mean nominal action of each
    expert over active env-steps), ``residual_abs_mean`` (mean |residual| applied), and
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
