"""Train RLlib's PPO on the eco-driving task through its PettingZoo interface: one policy shared by every AV.

The env is :class:`~mrmel_sb3.ecodriving.parallel_env.EcoDrivingParallelEnv` (a PettingZoo ``ParallelEnv``
whose agents are the AVs in the control region, named by their SUMO id) on the default Salt Lake City task,
wrapped by RLlib's ``ParallelPettingZooEnv``. Two things of this task need a small subclass of the wrapper:

- the AVs appear and leave with traffic, so RLlib cannot take their spaces from the agents present at
  the first reset: every agent has the env's one observation and action space;
- the episode is over when no agent is left. The wrapper's test, every agent of a step terminated (or every
  one truncated), misses the step that ends an episode in which some AVs left the network (terminated) while
  the horizon truncated the others.

Needs the ``pettingzoo`` and ``rllib`` extras (``pip install -e ".[sumo,pettingzoo,rllib]"``). The default
budget is small: 2 PPO iterations of 512 SUMO steps (about 19,000 AV decisions) took 5.6 min on a shared
2-core machine. The episode return it prints is the sum over every AV of a sim episode, measured, not tuned.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Sequence
from typing import Any

import numpy as np
import ray
from gymnasium import spaces
from ray.rllib.algorithms.ppo import PPOConfig
from ray.rllib.core.rl_module.multi_rl_module import MultiRLModuleSpec
from ray.rllib.core.rl_module.rl_module import RLModuleSpec
from ray.rllib.env.wrappers.pettingzoo_env import ParallelPettingZooEnv
from ray.rllib.utils.metrics import (
    ENV_RUNNER_RESULTS,
    EPISODE_RETURN_MEAN,
    NUM_AGENT_STEPS_SAMPLED_LIFETIME,
    NUM_ENV_STEPS_SAMPLED_LIFETIME,
)
from ray.tune.registry import register_env

from mrmel_sb3.ecodriving.observation import ObservationLayout
from mrmel_sb3.ecodriving.parallel_env import EcoDrivingParallelEnv
from mrmel_sb3.ecodriving.simulation import ACTION_HIGH, ACTION_LOW

ENV_NAME = "mrmel_sb3_ecodriving_pz"
#: the one policy every AV is mapped to
POLICY = "shared_av"


class EcoDrivingRLlibEnv(ParallelPettingZooEnv):
    """RLlib's PettingZoo wrapper for procedurally generated agents that share one pair of spaces.

    :param config: arguments of :class:`EcoDrivingParallelEnv` (RLlib's ``env_config``)
    """

    def __init__(self, config: dict[str, Any]) -> None:
        super().__init__(EcoDrivingParallelEnv(**dict(config)))

    @property  # type: ignore[override]
    def agents(self) -> list[str]:
        """The live agents (the wrapped env's)."""
        return list(self.par_env.agents) if hasattr(self, "par_env") else []

    @agents.setter
    def agents(self, value: list[str]) -> None:  # the wrapper's own copy at its creation: the env's is kept
        pass

    def get_observation_space(self, agent_id: str) -> Any:
        return self.par_env.observation_space(agent_id)

    def get_action_space(self, agent_id: str) -> Any:
        return self.par_env.action_space(agent_id)

    def step(self, action_dict: dict[str, Any]) -> tuple[dict, dict, dict, dict, dict]:
        obs, rewards, terminateds, truncateds, infos = self.par_env.step(action_dict)
        over = not self.par_env.agents  # the sim episode ended: every agent was truncated or had left
        terminateds["__all__"] = False
        truncateds["__all__"] = over
        return obs, rewards, terminateds, truncateds, infos


def make_config(args: argparse.Namespace) -> PPOConfig:
    """PPO with one shared policy, the env in the driver process (its SUMO runs in a worker process)."""
    env_config = {"horizon": args.horizon, "warmup": args.warmup, "max_agents": args.max_agents, "seed": args.seed}
    # the env's spaces, without starting a SUMO for them
    obs_space = ObservationLayout().observation_space()
    act_space = spaces.Box(ACTION_LOW, ACTION_HIGH, (1,), np.float32)
    return (
        PPOConfig()
        # RLlib's env check wants possible_agents, which procedurally generated agents do not have; its action
        # clipping looks agents up in the spaces of the first reset's agents (the env clips to [-3, 3] itself)
        .environment(
            ENV_NAME, env_config=env_config, disable_env_checking=True, normalize_actions=False, clip_actions=False
        )
        .env_runners(num_env_runners=0, rollout_fragment_length=args.train_batch)
        .learners(num_learners=0)
        .multi_agent(policies={POLICY}, policy_mapping_fn=lambda agent_id, episode, **kwargs: POLICY)
        .rl_module(
            rl_module_spec=MultiRLModuleSpec(
                rl_module_specs={
                    POLICY: RLModuleSpec(
                        observation_space=obs_space, action_space=act_space, model_config={"fcnet_hiddens": [64, 64]}
                    )
                }
            )
        )
        .training(
            train_batch_size_per_learner=args.train_batch,
            minibatch_size=max(32, args.train_batch // 4),
            num_epochs=args.epochs,
            lr=3e-4,
        )
        .debugging(seed=args.seed)
    )


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    """Train for ``--iterations`` PPO iterations and print the mean AV return of each.

    :param argv: command line (``None``: ``sys.argv[1:]``)
    :return: the last iteration's result of ``algo.train()``
    """
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--iterations", type=int, default=2, help="PPO iterations")
    p.add_argument("--train-batch", type=int, default=512, help="SUMO steps per iteration (each: every AV acts)")
    p.add_argument("--epochs", type=int, default=4, help="PPO epochs per iteration")
    p.add_argument("--horizon", type=float, default=300.0, help="episode length in s, warm-up included")
    p.add_argument("--warmup", type=float, default=60.0, help="uncontrolled warm-up in s")
    p.add_argument("--max-agents", type=int, default=32, help="AV slots: most AVs controlled at once")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)

    register_env(ENV_NAME, EcoDrivingRLlibEnv)
    started = not ray.is_initialized()
    if started:
        ray.init(num_cpus=1, include_dashboard=False, log_to_driver=False, address="local")
    algo = make_config(args).build_algo()
    result: dict[str, Any] = {}
    try:
        start = time.perf_counter()
        for i in range(args.iterations):
            result = algo.train()
            runners = result.get(ENV_RUNNER_RESULTS, {})
            decisions = sum(runners.get(NUM_AGENT_STEPS_SAMPLED_LIFETIME, {}).values())
            print(f"iteration {i + 1}: {runners.get(NUM_ENV_STEPS_SAMPLED_LIFETIME, 0):.0f} SUMO steps, "
                  f"{decisions:.0f} AV decisions, mean episode return (all AVs) "
                  f"{runners.get(EPISODE_RETURN_MEAN, float('nan')):.2f}")  # fmt: skip
        print(f"trained RLlib PPO on the PettingZoo env for {args.iterations} iterations in "
              f"{time.perf_counter() - start:.0f} s")  # fmt: skip
    finally:
        algo.stop()
        if started:
            ray.shutdown()
    return result


if __name__ == "__main__":
    main()
