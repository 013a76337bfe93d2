"""MountainCarContinuous with the generic benchmark's experts: a faster gate, a smaller residual std, nominals.

One training seed per call, the script of ``benchmarks/generic_tasks.py`` (``n_steps`` 256, ``batch_size``
256, SB3's other defaults, 30 k steps), then deterministic episodes on the seed offset by 10 000. The
variants are changes a library default could make:

- ``--scale s``: the gate's logits are ``s`` times the head's output. Adam moves a weight by about the
  learning rate per step whatever the gradient's size, so ``s`` multiplies the gate's speed of learning
  (its initial logits stay near 0: the head starts with SB3's gain 0.01);
- ``--gain g``: orthogonal gain of the gate's rows of the head (SB3: 0.01), bias 0;
- ``--log-std-init``: the residual's initial log-std (the policy's default: 0);
- ``--nominal``: ``append_nominal_actions=True`` (policy and critic observe every expert's proposal).

Prints one JSON line: returns, expert shares of the deterministic episodes and ``push_like``, the share of
steps whose chosen expert proposed what "push" proposed. Run from the repository root::

    python research/benchmarks/gate_speed.py --seed 3 --scale 10 --log-std-init -1
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch as th
from stable_baselines3 import PPO
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule
from torch import nn

from mrmel_sb3 import MRMELPolicy, MRMELVecEnv
from mrmel_sb3.distributions import MRMELDistribution

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
from generic_tasks import TASKS

PUSH = 3  # index of "push" in the benchmark's MountainCar pool


class GateSpeedPolicy(MRMELPolicy):
    """``MRMELPolicy`` whose gate logits are scaled and whose gate rows may start with another gain.

    :param gate_scale: factor on the gate's logits
    :param gate_gain: orthogonal gain of the gate's rows of the head (``None``: SB3's 0.01)
    """

    def __init__(self, *args, gate_scale: float = 1.0, gate_gain: float | None = None, **kwargs) -> None:
        self.gate_scale, self.gate_gain = float(gate_scale), gate_gain
        super().__init__(*args, **kwargs)

    def _build(self, lr_schedule: Schedule) -> None:
        super()._build(lr_schedule)
        if self.gate_gain is not None:
            rows = self.action_net.weight.data[self.residual_dim :]
            nn.init.orthogonal_(rows, gain=self.gate_gain)
            self.action_net.bias.data[self.residual_dim :] = 0.0

    def _get_mrmel_distribution(self, latent_pi: th.Tensor, obs: PyTorchObs) -> MRMELDistribution:
        nominal, mask = self._obs_extras(obs)
        head = self.action_net(latent_pi)
        d = self.residual_dim
        head = th.cat([head[:, :d], head[:, d:] * self.gate_scale], dim=1)
        return self.action_dist.proba_distribution(head, self.log_std, nominal, mask)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seed", type=int, required=True)
    parser.add_argument("--scale", type=float, default=1.0)
    parser.add_argument("--gain", type=float, default=None)
    parser.add_argument("--log-std-init", type=float, default=0.0)
    parser.add_argument("--nominal", action="store_true")
    parser.add_argument("--timesteps", type=int, default=30_000)
    parser.add_argument("--episodes", type=int, default=5)
    parser.add_argument("--tag", default="")
    args = parser.parse_args(argv)
    th.set_num_threads(1)
    task = TASKS["mountaincar"]

    def make(seed: int, n_envs: int) -> MRMELVecEnv:
        venv = make_vec_env(task.env_id, n_envs=n_envs, seed=seed)
        return MRMELVecEnv(venv, task.experts(), append_nominal_actions=args.nominal)

    start = time.perf_counter()
    policy_kwargs = {"gate_scale": args.scale, "gate_gain": args.gain, "log_std_init": args.log_std_init}
    model = PPO(GateSpeedPolicy, make(args.seed, task.n_envs), seed=args.seed, policy_kwargs=policy_kwargs,
                **task.ppo_kwargs)  # fmt: skip
    model.learn(args.timesteps)
    env = make(args.seed + 10_000, 1)
    obs, returns, total, push_like, steps = env.reset(), [], 0.0, 0, 0
    while len(returns) < args.episodes:
        action, _ = model.predict(obs, deterministic=True)
        nominal = env._nominal[0].copy()  # the experts' proposals for this observation
        obs, reward, done, _ = env.step(action)
        push_like += int(nominal[env.last_expert[0], 0] == nominal[PUSH, 0])
        steps += 1
        total += float(reward[0])
        if done[0]:
            returns.append(round(total, 1))
            total = 0.0
    usage = env.expert_usage()
    shares = {k.split("/", 1)[1]: round(v, 2) for k, v in usage.items() if k.startswith("expert_share/")}
    row = {
        "tag": args.tag,
        "seed": args.seed,
        "mean_return": round(float(np.mean(returns)), 1),
        "returns": returns,
        "shares": shares,
        "push_like": round(push_like / steps, 2),
        "seconds": round(time.perf_counter() - start),
    }
    print(json.dumps(row))


if __name__ == "__main__":
    main()
