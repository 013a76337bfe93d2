"""MRMEL on gymnasium's ``Pendulum-v1``: learn to pick and correct hand-written experts.

The pool (see :mod:`mrmel_sb3.experts_pendulum`): an energy-pumping swing-up, a PD balance controller that only
works near the top, ``ZeroExpert`` and a deliberately bad constant full torque. None solves the task
alone; the agent chooses one expert per step and adds a residual torque.

Usage::

    python examples/pendulum_mrmel.py                      # ~1 minute on 2 cores
    python examples/pendulum_mrmel.py --total-timesteps 100000 --seed 1 --tensorboard-log runs/pendulum
    tensorboard --logdir runs/pendulum                     # mrmel/expert_share/<name>, ...
"""

from __future__ import annotations

import argparse
from typing import Any

import torch as th
from stable_baselines3 import PPO
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy

from mrmel_sb3 import ExpertUsageCallback, MRMELPolicy, MRMELVecEnv
from mrmel_sb3.experts_pendulum import make_pendulum_experts

#: rl-zoo's tuned PPO Pendulum-v1 hyperparameters, without gSDE (MRMELPolicy refuses it).
PPO_KWARGS: dict[str, Any] = {
    "n_steps": 1024,
    "gae_lambda": 0.95,
    "gamma": 0.9,
    "n_epochs": 10,
    "ent_coef": 0.0,
    "learning_rate": 1e-3,
    "clip_range": 0.2,
}


def main(
    timesteps: int = 60_000,
    seed: int = 0,
    tensorboard_log: str | None = None,
    n_eval_episodes: int = 10,
    progress_bar: bool = True,
    n_steps: int | None = None,
) -> dict[str, Any]:
    """Train MRMEL on Pendulum-v1, then evaluate it deterministically.

    :param timesteps: training budget in env steps
    :param seed: seed of the model and the envs
    :param tensorboard_log: TensorBoard log folder (``None``: no logging)
    :param n_eval_episodes: deterministic evaluation episodes
    :param progress_bar: show SB3's progress bar
    :param n_steps: override PPO's ``n_steps`` per env (tiny smoke runs)
    :return: ``{"mean_return", "std_return", "expert_share": {name: share}, "model"}``
    """
    # Experts read the raw observation, so MRMELVecEnv goes directly on the raw VecEnv.
    env = MRMELVecEnv(make_vec_env("Pendulum-v1", n_envs=4, seed=seed), make_pendulum_experts())
    kwargs = dict(PPO_KWARGS)
    if n_steps is not None:
        kwargs.update(n_steps=n_steps, batch_size=min(64, n_steps * 4))
    model = PPO(MRMELPolicy, env, seed=seed, tensorboard_log=tensorboard_log, verbose=0, **kwargs)
    # ExpertUsageCallback logs mrmel/expert_share/<name> and mrmel/residual_abs_mean once per rollout.
    model.learn(
        total_timesteps=timesteps, callback=ExpertUsageCallback(), tb_log_name="MRMEL", progress_bar=progress_bar
    )

    eval_env = MRMELVecEnv(make_vec_env("Pendulum-v1", n_envs=1, seed=seed + 10_000), make_pendulum_experts())
    mean_return, std_return = evaluate_policy(model, eval_env, n_eval_episodes=n_eval_episodes, deterministic=True)
    # The wrapper counted which expert each evaluation step used.
    usage = eval_env.expert_usage()
    shares = {k.split("/", 1)[1]: v for k, v in usage.items() if k.startswith("expert_share/")}
    print(f"deterministic return over {n_eval_episodes} episodes: {mean_return:.1f} ± {std_return:.1f}")
    print("expert shares:", ", ".join(f"{name} {share:.0%}" for name, share in shares.items()))
    print(f"mean |residual|: {usage.get('residual_abs_mean', float('nan')):.3f}")
    env.close()
    eval_env.close()
    return {"mean_return": float(mean_return), "std_return": float(std_return), "expert_share": shares, "model": model}


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description="MRMEL on Pendulum-v1")
    parser.add_argument("--total-timesteps", "--timesteps", dest="timesteps", type=int, default=60_000,
                        help="training budget (env steps)")  # fmt: skip
    parser.add_argument("--seed", type=int, default=0, help="random seed")
    parser.add_argument("--tensorboard-log", type=str, default=None, help="TensorBoard log folder")
    parser.add_argument("--n-steps", type=int, default=None, help="PPO rollout length per env (default: rl-zoo's 1024)")
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    args = parser.parse_args()
    # Tiny networks: one torch thread is faster than several fighting over 2 cores.
    th.set_num_threads(1)
    main(args.timesteps, args.seed, args.tensorboard_log, progress_bar=not args.no_progress, n_steps=args.n_steps)
