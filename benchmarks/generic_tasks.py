"""MRMEL on plain gymnasium tasks: hand-written experts, MRMEL against PPO at equal budget and seeds.

The plugin is for any SB3 env with a Box action. This benchmark guards that claim on three tasks that
have nothing to do with traffic, each with experts written as a user would write them:

============================  ===========================================================  ==========
task                          experts                                                      budget
============================  ===========================================================  ==========
``MountainCarContinuous-v0``  zero, constant +1, constant −1, push along the velocity       30 k steps
``Pendulum-v1``               energy swing-up, PD balance, zero, constant full torque       60 k steps
``LunarLanderContinuous-v3``  hover (main engine only), attitude (side engines only), zero  150 k steps
============================  ===========================================================  ==========

No expert solves Pendulum or LunarLander alone; on MountainCar "push" does, and the constant experts
are traps (full force, no goal: −99.9). Both methods get the same PPO hyperparameters, network, number of
envs and budget; each run ends with a deterministic evaluation on separate seeds. The script writes
``runs.csv`` (one row per task, method and seed, kept between invocations so an interrupted benchmark
resumes), ``table.csv`` / ``table.md`` (median, quartiles and solved share over seeds), ``report.md`` and
``returns.png`` to ``--out``.

Usage::

    python benchmarks/generic_tasks.py                                   # 3 tasks x 2 methods x 5 seeds
    python benchmarks/generic_tasks.py --tasks mountaincar --seeds 0 1 2 --workers 2
    python benchmarks/generic_tasks.py --report-only                     # tables and figure from runs.csv

LunarLander needs ``pip install "gymnasium[box2d]"``.
"""

from __future__ import annotations

import argparse
import csv
import multiprocessing as mp
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

# Pendulum is trained with the example's hyperparameters (examples/pendulum_mrmel.py), not a copy of them.
EXAMPLES_DIR = Path(__file__).resolve().parents[1] / "examples"
if str(EXAMPLES_DIR) not in sys.path:
    sys.path.insert(0, str(EXAMPLES_DIR))

from pendulum_mrmel import PPO_KWARGS as PENDULUM_PPO_KWARGS  # noqa: E402

DEFAULT_OUT = Path(__file__).resolve().parent / "results" / "generic"
#: ``MRMEL``: the library's defaults (the policy observes the env's observation);
#: ``MRMEL-nominal``: ``append_nominal_actions=True``, the policy also observes every expert's proposal.
METHODS: tuple[str, ...] = ("PPO", "MRMEL", "MRMEL-nominal")
RUN_FIELDS: tuple[str, ...] = ("task", "method", "seed", "timesteps", "mean_return", "std_return", "shares", "seconds")


# Experts ------------------------------------------------------------------------------------------------
def mountaincar_experts() -> list[Any]:
    """Zero, +1, −1 and "push along the velocity" (the one that solves the task) for MountainCarContinuous."""
    from mrmel_sb3.experts import ConstantExpert, FunctionExpert, ZeroExpert

    def push(obs: np.ndarray) -> np.ndarray:
        velocity = obs[:, 1:2]
        return np.where(velocity >= 0.0, 1.0, -1.0)

    return [
        ZeroExpert(1),
        ConstantExpert(1.0, "plus"),
        ConstantExpert(-1.0, "minus"),
        FunctionExpert("push", push),
    ]


def pendulum_experts() -> list[Any]:
    """The pool of :mod:`mrmel_sb3.experts_pendulum` (swing-up, balance, zero, constant full torque)."""
    from mrmel_sb3.experts_pendulum import make_pendulum_experts

    return make_pendulum_experts()


def lunar_hover(obs: np.ndarray) -> np.ndarray:
    """Main engine only: hold the descent speed that gymnasium's heuristic lander aims for, no side thrust.

    The altitude/speed loop of ``gymnasium.envs.box2d.lunar_lander.heuristic``, rewritten vectorised.
    """
    x, y, vy = obs[:, 0], obs[:, 1], obs[:, 3]
    legs = (obs[:, 6] > 0) | (obs[:, 7] > 0)
    hover_target = 0.55 * np.abs(x)
    hover = (hover_target - y) * 0.5 - vy * 0.5
    hover = np.where(legs, -vy * 0.5, hover)  # touching down: only brake the fall
    main = np.clip(hover * 20.0 - 1.0, -1.0, 1.0)
    return np.stack([main, np.zeros_like(main)], axis=1)


def lunar_attitude(obs: np.ndarray) -> np.ndarray:
    """Side engines only: steer the angle towards the pad as the heuristic does, main engine off."""
    x, vx, angle, angular_velocity = obs[:, 0], obs[:, 2], obs[:, 4], obs[:, 5]
    legs = (obs[:, 6] > 0) | (obs[:, 7] > 0)
    angle_target = np.clip(x * 0.5 + vx * 1.0, -0.4, 0.4)
    turn = (angle_target - angle) * 0.5 - angular_velocity * 1.0
    turn = np.where(legs, 0.0, turn)
    lateral = np.clip(-turn * 20.0, -1.0, 1.0)
    return np.stack([-np.ones_like(lateral), lateral], axis=1)


def lunar_experts() -> list[Any]:
    """Hover, attitude and zero for LunarLanderContinuous: each half of a lander, never both at once."""
    from mrmel_sb3.experts import FunctionExpert, ZeroExpert

    return [FunctionExpert("hover", lunar_hover), FunctionExpert("attitude", lunar_attitude), ZeroExpert(2)]


# Tasks --------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Task:
    """One gymnasium task of the benchmark.

    :param env_id: gymnasium id
    :param experts: factory of the expert pool (called in the worker: experts need not pickle)
    :param timesteps: training budget in env steps, both methods
    :param solved: a deterministic mean return at or above it counts as solved
    :param ppo_kwargs: PPO hyperparameters shared by both methods
    :param n_envs: parallel envs
    :param net_arch: actor and critic hidden layers, both methods
    """

    env_id: str
    experts: Callable[[], list[Any]]
    timesteps: int
    solved: float
    ppo_kwargs: dict[str, Any] = field(default_factory=dict)
    n_envs: int = 4
    net_arch: tuple[int, ...] = (64, 64)


TASKS: dict[str, Task] = {
    # The settings a new user tries first: SB3's defaults except a shorter rollout.
    "mountaincar": Task(
        "MountainCarContinuous-v0", mountaincar_experts, 30_000, 90.0, {"n_steps": 256, "batch_size": 256}
    ),
    # rl-zoo's tuned PPO Pendulum-v1 setting without gSDE (MRMELPolicy refuses it).
    "pendulum": Task(
        "Pendulum-v1",
        pendulum_experts,
        60_000,
        -200.0,
        {**PENDULUM_PPO_KWARGS, "batch_size": 64},
    ),
    # rl-zoo's PPO LunarLanderContinuous setting at a smaller budget and 4 envs.
    "lunarlander": Task(
        "LunarLanderContinuous-v3",
        lunar_experts,
        150_000,
        200.0,
        {"n_steps": 1024, "batch_size": 64, "gae_lambda": 0.98, "gamma": 0.999, "n_epochs": 4, "ent_coef": 0.01},
    ),
}


# One run ------------------------------------------------------------------------------------------------
def run_one(task_name: str, method: str, seed: int, timesteps: int | None = None, n_eval_episodes: int = 10) -> dict:
    """Train one method on one task with one seed, then evaluate it deterministically.

    :param task_name: a key of :data:`TASKS`
    :param method: ``"PPO"`` or ``"MRMEL"``
    :param seed: seed of the model, the training envs and (offset by 10 000) the evaluation env
    :param timesteps: override of the task's budget (smoke runs)
    :param n_eval_episodes: deterministic evaluation episodes
    :return: a row of ``runs.csv``
    """
    import torch as th
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.evaluation import evaluate_policy

    from mrmel_sb3 import MRMELPolicy, MRMELVecEnv

    if task_name not in TASKS:
        raise ValueError(f"run_one: task={task_name!r} is invalid; allowed: {sorted(TASKS)}")
    if method not in METHODS:
        raise ValueError(f"run_one: method={method!r} is invalid; allowed: {METHODS}")
    th.set_num_threads(1)  # tiny nets; the workers share the cores
    task = TASKS[task_name]
    start = time.perf_counter()

    def make(env_seed: int, n_envs: int) -> Any:
        venv = make_vec_env(task.env_id, n_envs=n_envs, seed=env_seed)
        if method == "PPO":
            return venv
        return MRMELVecEnv(venv, task.experts(), append_nominal_actions=method == "MRMEL-nominal")

    env, eval_env = make(seed, task.n_envs), make(seed + 10_000, 1)
    policy = "MlpPolicy" if method == "PPO" else MRMELPolicy
    arch = list(task.net_arch)
    model = PPO(policy, env, seed=seed, policy_kwargs={"net_arch": arch}, verbose=0, **task.ppo_kwargs)
    budget = task.timesteps if timesteps is None else timesteps
    model.learn(total_timesteps=budget)
    returns, _ = evaluate_policy(
        model, eval_env, n_eval_episodes=n_eval_episodes, deterministic=True, return_episode_rewards=True
    )
    shares = ""
    if method != "PPO":
        usage = eval_env.expert_usage()
        shares = " ".join(f"{k.split('/', 1)[1]}={v:.2f}" for k, v in usage.items() if k.startswith("expert_share/"))
    env.close()
    eval_env.close()
    return {
        "task": task_name,
        "method": method,
        "seed": seed,
        "timesteps": int(model.num_timesteps),
        "mean_return": float(np.mean(returns)),
        "std_return": float(np.std(returns)),
        "shares": shares,
        "seconds": round(time.perf_counter() - start, 1),
    }


def _run_star(args: tuple[str, str, int, int | None]) -> dict:
    return run_one(*args)


# Tables -------------------------------------------------------------------------------------------------
def read_runs(path: Path) -> list[dict[str, Any]]:
    """Rows of ``runs.csv`` with numbers parsed (empty list when the file does not exist)."""
    if not path.exists():
        return []
    with path.open(newline="") as f:
        rows = list(csv.DictReader(f))
    for row in rows:
        row["seed"] = int(row["seed"])
        row["timesteps"] = int(row["timesteps"])
        for key in ("mean_return", "std_return", "seconds"):
            row[key] = float(row[key])
    return rows


def summarise(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Median, quartiles and solved share of the final deterministic return, per task and method.

    :param rows: rows of ``runs.csv``
    :return: one dict per (task, method) present, in :data:`TASKS` and :data:`METHODS` order
    """
    table = []
    for task_name, task in TASKS.items():
        for method in METHODS:
            mine = [r for r in rows if r["task"] == task_name and r["method"] == method]
            if not mine:
                continue
            returns = np.asarray([r["mean_return"] for r in mine])
            q25, median, q75 = np.percentile(returns, [25, 50, 75])
            table.append(
                {
                    "task": task.env_id,
                    "method": method,
                    "timesteps": max(int(r["timesteps"]) for r in mine),
                    "n_seeds": len(returns),
                    "median": round(float(median), 1),
                    "q25": round(float(q25), 1),
                    "q75": round(float(q75), 1),
                    "solved_share": round(float(np.mean(returns >= task.solved)), 2),
                    "solved_at": task.solved,
                }
            )
    return table


def markdown(table: list[dict[str, Any]]) -> str:
    """The summary as a markdown table (the README's generic-benchmark block shows it)."""
    lines = [
        "| task | method | steps | seeds | median return | IQR | solved |",
        "|---|---|---:|---:|---:|---:|---:|",
    ]
    for row in table:
        lines.append(
            f"| {row['task']} | {row['method']} | {row['timesteps'] // 1000} k | {row['n_seeds']} "
            f"| {row['median']:.1f} | {row['q25']:.1f} – {row['q75']:.1f} "
            f"| {row['solved_share']:.0%} (≥ {row['solved_at']:g}) |"
        )
    return "\n".join(lines) + "\n"


def plot(rows: list[dict[str, Any]], path: Path) -> None:
    """Final returns per seed (dots) and medians (bars), one panel per task."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [name for name in TASKS if any(r["task"] == name for r in rows)]
    methods = [m for m in METHODS if any(r["method"] == m for r in rows)]
    fig, axes = plt.subplots(1, len(names), figsize=(4.2 * len(names), 3.6), squeeze=False)
    for ax, name in zip(axes[0], names):
        for i, method in enumerate(methods):
            returns = [r["mean_return"] for r in rows if r["task"] == name and r["method"] == method]
            if not returns:
                continue
            colour = ("tab:grey", "tab:blue", "tab:orange")[i]
            ax.bar(i, np.median(returns), color=colour, alpha=0.35, width=0.6)
            jitter = np.linspace(-0.15, 0.15, len(returns)) if len(returns) > 1 else [0.0]
            ax.scatter(i + np.asarray(jitter), returns, color=colour, zorder=3, s=18)
        ax.axhline(TASKS[name].solved, color="tab:green", ls="--", lw=1, label="solved")
        ax.set_xticks(range(len(methods)), methods)
        ax.set_title(f"{TASKS[name].env_id}\n{TASKS[name].timesteps // 1000} k steps", fontsize=9)
        ax.set_ylabel("deterministic return")
        ax.legend(fontsize=8, loc="center right", framealpha=0.6)
    fig.suptitle("MRMEL vs PPO, equal budget and hyperparameters (dots: seeds, bars: median)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def write_report(rows: list[dict[str, Any]], out: Path, command: str) -> list[dict[str, Any]]:
    """Write ``table.csv``, ``table.md``, ``report.md`` and ``returns.png`` from the runs."""
    table = summarise(rows)
    with (out / "table.csv").open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(table[0]))
        writer.writeheader()
        writer.writerows(table)
    (out / "table.md").write_text(markdown(table))
    per_seed = [
        "| task | method | seed | return | expert shares (deterministic eval) | seconds |",
        "|---|---|---:|---:|---|---:|",
    ]
    for r in sorted(rows, key=lambda r: (list(TASKS).index(r["task"]), METHODS.index(r["method"]), r["seed"])):
        per_seed.append(
            f"| {r['task']} | {r['method']} | {r['seed']} | {r['mean_return']:.1f} | {r['shares']} "
            f"| {r['seconds']:.0f} |"
        )
    (out / "report.md").write_text(
        "# MRMEL on gymnasium tasks\n\n"
        f"Command: `{command}`\n\n"
        "Final deterministic return (10 episodes on separate seeds) after the budget; MRMEL and PPO share the "
        "PPO hyperparameters, `net_arch` and number of envs of each task (see `benchmarks/generic_tasks.py`).\n\n"
        + markdown(table)
        + "\n## Per seed\n\n"
        + "\n".join(per_seed)
        + "\n\n![returns](returns.png)\n"
    )
    plot(rows, out / "returns.png")
    return table


# CLI ----------------------------------------------------------------------------------------------------
def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--tasks", nargs="+", default=list(TASKS), choices=list(TASKS))
    parser.add_argument("--methods", nargs="+", default=["PPO", "MRMEL"], choices=list(METHODS))
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2, 3, 4])
    parser.add_argument("--timesteps", type=int, default=None, help="override every task's budget (smoke runs)")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT)
    parser.add_argument("--report-only", action="store_true", help="only rebuild tables and figure from runs.csv")
    args = parser.parse_args(argv)
    from tqdm.auto import tqdm

    args.out.mkdir(parents=True, exist_ok=True)
    runs_path = args.out / "runs.csv"
    rows = read_runs(runs_path)
    done = {(r["task"], r["method"], r["seed"]) for r in rows}
    todo = [
        (t, m, s, args.timesteps)
        for t in args.tasks
        for s in args.seeds
        for m in args.methods
        if (t, m, s) not in done and not args.report_only
    ]
    if todo:
        new_file = not runs_path.exists()
        with runs_path.open("a", newline="") as f, mp.get_context("spawn").Pool(args.workers) as pool:
            writer = csv.DictWriter(f, fieldnames=list(RUN_FIELDS))
            if new_file:
                writer.writeheader()
            for row in tqdm(pool.imap_unordered(_run_star, todo), total=len(todo), desc="runs"):
                writer.writerow(row)
                f.flush()  # a killed benchmark keeps every finished run
                rows.append(row)
                tqdm.write(
                    f"{row['task']} {row['method']} seed {row['seed']}: {row['mean_return']:.1f} {row['shares']}"
                )
    command = "python benchmarks/generic_tasks.py " + " ".join(sys.argv[1:] if argv is None else argv)
    table = write_report(rows, args.out, command.strip())
    print(markdown(table))


if __name__ == "__main__":
    main()
