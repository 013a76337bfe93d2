"""Sample efficiency on ``Pendulum-v1``: MRMEL vs plain PPO at equal budget, seeds and hyperparameters.

Both methods use the same PPO hyperparameters (rl-zoo's tuned Pendulum setting, without gSDE since
``MRMELPolicy`` refuses it, so plain PPO gets none either) and the same ``net_arch``. MRMEL mixes the
experts of ``mrmel_sb3.experts_pendulum``. Every ``--eval-every`` steps each run is evaluated
deterministically on a separate env; the script prints both learning curves (mean ± std over seeds),
the steps each method needs to reach ``--threshold`` and their ratio, and writes a CSV, a markdown
report and a PNG to ``--out``.

Usage::

    python benchmarks/pendulum_sample_efficiency.py            # defaults: 3 seeds, 100k steps, 2 workers
    python benchmarks/pendulum_sample_efficiency.py --timesteps 50000 --seeds 0 1 --threshold -400
"""

from __future__ import annotations

import argparse
import csv
import multiprocessing as mp
import queue
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

# The experts live next to the example, which is not a package.
EXAMPLES_DIR = Path(__file__).resolve().parents[1] / "examples"
if str(EXAMPLES_DIR) not in sys.path:
    sys.path.insert(0, str(EXAMPLES_DIR))

from pendulum_mrmel import PPO_KWARGS as EXAMPLE_PPO_KWARGS  # noqa: E402

METHODS: tuple[str, ...] = ("PPO", "MRMEL")
ENV_ID = "Pendulum-v1"
#: rl-zoo's tuned PPO Pendulum-v1 setting, shared with the example (gSDE off: MRMEL refuses it), with
#: SB3's default minibatch of 64 spelled out.
PPO_KWARGS: dict[str, Any] = {**EXAMPLE_PPO_KWARGS, "batch_size": 64, "use_sde": False}
N_ENVS = 4
NET_ARCH: dict[str, list[int]] = {"pi": [64, 64], "vf": [64, 64]}
DEFAULT_OUT = Path(__file__).resolve().parent / "results" / "pendulum"


def run_one(
    method: str,
    seed: int,
    timesteps: int,
    eval_every: int,
    n_eval_episodes: int,
    progress: Any = None,
    ppo_kwargs: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Train one method with one seed and evaluate it periodically (also before training).

    :param method: ``"PPO"`` or ``"MRMEL"``
    :param seed: seed of the model, the training envs and (offset by 10 000) the eval env
    :param timesteps: training budget in env steps
    :param eval_every: evaluate every this many env steps
    :param n_eval_episodes: deterministic episodes per evaluation
    :param progress: optional queue receiving the number of new env steps after each rollout
    :param ppo_kwargs: override of :data:`PPO_KWARGS` (tests use a small ``n_steps``)
    :return: ``{"method", "seed", "timesteps": [...], "mean": [...], "std": [...], "expert_share": {...}, "seconds"}``
    """
    import torch as th
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.evaluation import evaluate_policy
    from stable_baselines3.common.vec_env import VecEnv

    from mrmel_sb3 import MRMELPolicy, MRMELVecEnv
    from mrmel_sb3.experts_pendulum import make_pendulum_experts

    # One thread per process: the nets are tiny and two runs share the two cores.
    th.set_num_threads(1)
    start = time.perf_counter()

    def make(env_seed: int, n_envs: int) -> VecEnv:
        venv = make_vec_env(ENV_ID, n_envs=n_envs, seed=env_seed)
        return MRMELVecEnv(venv, make_pendulum_experts()) if method == "MRMEL" else venv

    if method not in METHODS:
        raise ValueError(f"run_one: method={method!r} is invalid; allowed: {METHODS}")
    env, eval_env = make(seed, N_ENVS), make(seed + 10_000, 1)
    policy = MRMELPolicy if method == "MRMEL" else "MlpPolicy"
    kwargs = {**PPO_KWARGS, **(ppo_kwargs or {})}
    model = PPO(policy, env, seed=seed, policy_kwargs={"net_arch": NET_ARCH}, verbose=0, **kwargs)

    curve: dict[str, list[float]] = {"timesteps": [], "mean": [], "std": []}

    def evaluate() -> None:
        # The same initial states at every eval point (and for both methods): less noisy, paired curves.
        eval_env.seed(seed + 10_000)
        returns, _ = evaluate_policy(
            model, eval_env, n_eval_episodes=n_eval_episodes, deterministic=True, return_episode_rewards=True
        )
        curve["timesteps"].append(model.num_timesteps)
        curve["mean"].append(float(np.mean(returns)))
        curve["std"].append(float(np.std(returns)))

    class PeriodicEval(BaseCallback):
        """Deterministic evaluation at step 0 and every ``eval_every`` steps; reports progress per rollout."""

        def __init__(self) -> None:
            super().__init__()
            self.next_eval = 0
            self.reported = 0

        def _on_training_start(self) -> None:
            evaluate()
            self.next_eval = eval_every

        def _on_step(self) -> bool:
            if self.num_timesteps >= self.next_eval:
                evaluate()
                self.next_eval += eval_every
            return True

        def _on_rollout_end(self) -> None:
            if progress is not None:
                progress.put(self.num_timesteps - self.reported)
                self.reported = self.num_timesteps

    model.learn(total_timesteps=timesteps, callback=PeriodicEval())
    if curve["timesteps"][-1] < model.num_timesteps:
        evaluate()  # always end on the final policy, whatever the budget's remainder

    shares: dict[str, float] = {}
    if method == "MRMEL":
        # Expert shares of the final deterministic policy, on fresh eval episodes.
        wrapper: MRMELVecEnv = eval_env  # type: ignore[assignment]
        wrapper.reset_expert_usage()
        evaluate_policy(model, eval_env, n_eval_episodes=n_eval_episodes, deterministic=True)
        shares = {k.split("/", 1)[1]: v for k, v in wrapper.expert_usage().items() if k.startswith("expert_share/")}
    env.close()
    eval_env.close()
    return {"method": method, "seed": seed, **curve, "expert_share": shares, "seconds": time.perf_counter() - start}


# Aggregation --------------------------------------------------------------------------------------------
def aggregate(runs: list[dict[str, Any]]) -> dict[str, dict[str, np.ndarray]]:
    """Stack each method's curves over seeds (runs share the eval grid, which only depends on the budget).

    :param runs: outputs of :func:`run_one`
    :return: ``{method: {"timesteps": (T,), "returns": (n_seeds, T), "seeds": (n_seeds,)}}``
    """
    out: dict[str, dict[str, np.ndarray]] = {}
    for method in METHODS:
        mine = sorted((r for r in runs if r["method"] == method), key=lambda r: r["seed"])
        if not mine:
            continue
        length = min(len(r["timesteps"]) for r in mine)
        out[method] = {
            "timesteps": np.asarray(mine[0]["timesteps"][:length]),
            "returns": np.asarray([r["mean"][:length] for r in mine]),
            "seeds": np.asarray([r["seed"] for r in mine]),
        }
    return out


def steps_to_threshold(timesteps: np.ndarray, returns: np.ndarray, threshold: float) -> float | None:
    """First eval step at which ``returns`` reaches ``threshold`` (``None`` when it never does).

    :param timesteps: eval grid, shape ``(T,)``
    :param returns: one curve, shape ``(T,)``
    :param threshold: return to reach
    """
    hits = np.flatnonzero(returns >= threshold)
    return float(timesteps[hits[0]]) if len(hits) else None


def format_steps(steps: float | None) -> str:
    """``12,000`` or ``not reached``."""
    return "not reached" if steps is None else f"{steps:,.0f}"


def format_ratio(ppo: float | None, mrmel: float | None, budget: float) -> str:
    """``steps_PPO / steps_MRMEL`` with honest bounds when one of them never reached the threshold."""
    if mrmel is None and ppo is None:
        return "n/a (neither reached)"
    if mrmel is None:
        return f"< {ppo / budget:.2f} (MRMEL not reached)"
    if mrmel == 0:
        return "1.00 (both before training)" if ppo == 0 else "inf (MRMEL before training)"
    if ppo is None:
        return f"> {budget / mrmel:.2f} (PPO not reached)"
    return f"{ppo / mrmel:.2f}"


def threshold_rows(curves: dict[str, dict[str, np.ndarray]], thresholds: list[float]) -> list[list[str]]:
    """Rows ``[threshold, PPO steps, MRMEL steps, ratio, per-seed ratios]`` for the report.

    The headline uses the seed-mean curve; the per-seed column pairs runs of equal seed.
    """
    rows: list[list[str]] = []
    budget = float(max(c["timesteps"][-1] for c in curves.values()))
    for threshold in thresholds:
        mean_steps = {
            m: steps_to_threshold(c["timesteps"], c["returns"].mean(axis=0), threshold) for m, c in curves.items()
        }
        per_seed: list[str] = []
        if set(METHODS) <= set(curves):
            ppo, mrmel = curves["PPO"], curves["MRMEL"]
            for seed in sorted(set(ppo["seeds"].tolist()) & set(mrmel["seeds"].tolist())):
                i, j = ppo["seeds"].tolist().index(seed), mrmel["seeds"].tolist().index(seed)
                a = steps_to_threshold(ppo["timesteps"], ppo["returns"][i], threshold)
                b = steps_to_threshold(mrmel["timesteps"], mrmel["returns"][j], threshold)
                per_seed.append(f"s{seed}: {format_steps(a)} / {format_steps(b)} = {format_ratio(a, b, budget)}")
        rows.append(
            [
                f"{threshold:g}",
                format_steps(mean_steps.get("PPO")),
                format_steps(mean_steps.get("MRMEL")),
                format_ratio(mean_steps.get("PPO"), mean_steps.get("MRMEL"), budget),
                "; ".join(per_seed),
            ]
        )
    return rows


def markdown_table(header: list[str], rows: list[list[str]]) -> str:
    """A GitHub-flavoured markdown table."""
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return "\n".join(lines)


def curve_rows(curves: dict[str, dict[str, np.ndarray]]) -> tuple[list[str], list[list[str]]]:
    """Learning-curve table: one row per eval point, ``mean ± std`` over seeds per method."""
    methods = [m for m in METHODS if m in curves]
    grid = curves[methods[0]]["timesteps"]
    length = min(len(curves[m]["timesteps"]) for m in methods)
    header = ["timesteps", *[f"{m} (mean ± std)" for m in methods]]
    rows = []
    for t in range(length):
        cells = [f"{grid[t]:,}"]
        for m in methods:
            col = curves[m]["returns"][:, t]
            cells.append(f"{col.mean():8.1f} ± {col.std():6.1f}")
        rows.append(cells)
    return header, rows


def final_rows(curves: dict[str, dict[str, np.ndarray]], runs: list[dict[str, Any]]) -> list[list[str]]:
    """Final and best return per method, mean ± std over seeds, plus wall time per run."""
    rows = []
    for m, c in curves.items():
        final, best = c["returns"][:, -1], c["returns"].max(axis=1)
        seconds = np.mean([r["seconds"] for r in runs if r["method"] == m])
        rows.append(
            [m, f"{final.mean():.1f} ± {final.std():.1f}", f"{best.mean():.1f} ± {best.std():.1f}", f"{seconds:.0f} s"]
        )
    return rows


def write_outputs(
    runs: list[dict[str, Any]],
    thresholds: list[float],
    out: Path,
    references: dict[str, tuple[float, float]],
    command: str,
    wall_seconds: float,
) -> dict[str, Path]:
    """Write ``curves_per_seed.csv``, ``curves.csv``, ``report.md`` and ``learning_curves.png`` to ``out``.

    :param runs: outputs of :func:`run_one`
    :param thresholds: return thresholds for the steps-to-threshold table
    :param out: output folder (created)
    :param references: standalone returns (mean, std) of the experts, for the report and the plot
    :param command: the command line, for the report
    :param wall_seconds: wall time of the whole benchmark
    :return: the paths written, by kind
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    curves = aggregate(runs)
    paths = {
        "per_seed_csv": out / "curves_per_seed.csv",
        "csv": out / "curves.csv",
        "markdown": out / "report.md",
        "png": out / "learning_curves.png",
    }
    with paths["per_seed_csv"].open("w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["method", "seed", "timesteps", "eval_return_mean", "eval_return_std"])
        for r in sorted(runs, key=lambda r: (r["method"], r["seed"])):
            for t, mean, std in zip(r["timesteps"], r["mean"], r["std"]):
                writer.writerow([r["method"], r["seed"], t, f"{mean:.3f}", f"{std:.3f}"])
    header, rows = curve_rows(curves)
    with paths["csv"].open("w", newline="") as f:
        writer = csv.writer(f)
        methods = [m for m in METHODS if m in curves]
        writer.writerow(["timesteps", *[f"{m}_{s}" for m in methods for s in ("mean", "std", "n_seeds")]])
        for t in range(len(rows)):
            cells: list[Any] = [int(curves[methods[0]]["timesteps"][t])]
            for m in methods:
                col = curves[m]["returns"][:, t]
                cells += [f"{col.mean():.3f}", f"{col.std():.3f}", len(col)]
            writer.writerow(cells)

    seeds = sorted({r["seed"] for r in runs})
    report = [
        "# Pendulum-v1: MRMEL vs PPO sample efficiency",
        "",
        f"Command: `{command}`  ",
        f"Seeds: {seeds}; budget {max(r['timesteps'][-1] for r in runs):,} env steps per run; "
        f"wall time {wall_seconds / 60:.1f} min.",
        "",
        "Both methods: SB3 PPO with rl-zoo's Pendulum hyperparameters without gSDE "
        f"({', '.join(f'{k}={v}' for k, v in PPO_KWARGS.items())}, n_envs={N_ENVS}), net_arch={NET_ARCH}. "
        "MRMEL: `PPO(MRMELPolicy, MRMELVecEnv(venv, experts))`, hard gating, residual bounds ±2. "
        "Evaluation: deterministic, separate env, returns are per-run means over the eval episodes, "
        "then mean ± std over seeds.",
        "",
        "## Experts alone (fixed controllers, 100 episodes)",
        "",
        markdown_table(["controller", "return"], [[name, f"{m:.1f} ± {s:.1f}"] for name, (m, s) in references.items()]),
        "",
        "`hand_switch` (balance when |θ| < 0.5 rad, else swing up) is not in MRMEL's pool: it shows what a "
        "well-chosen switch between two experts reaches.",
        "",
        "## Final returns",
        "",
        markdown_table(["method", "final return", "best eval return", "time per run"], final_rows(curves, runs)),
        "",
        "## Steps to reach the threshold",
        "",
        "First eval step at which the seed-mean curve reaches the threshold; ratio = steps_PPO / steps_MRMEL "
        "(> 1: MRMEL needs fewer steps). Per seed: PPO / MRMEL = ratio.",
        "",
        markdown_table(
            ["threshold", "PPO steps", "MRMEL steps", "ratio", "per seed"], threshold_rows(curves, thresholds)
        ),
        "",
    ]
    shares = [r for r in runs if r["expert_share"]]
    if shares:
        names = list(shares[0]["expert_share"])
        report += [
            "## MRMEL expert shares of the final deterministic policy",
            "",
            markdown_table(
                ["seed", *names],
                [[str(r["seed"]), *[f"{r['expert_share'][n]:.2f}" for n in names]] for r in shares],
            ),
            "",
        ]
    report += ["## Learning curves", "", markdown_table(header, rows), "", "![curves](learning_curves.png)", ""]
    paths["markdown"].write_text("\n".join(report))

    fig, ax = plt.subplots(figsize=(7, 4.2))
    for m, color in zip(METHODS, ("tab:blue", "tab:orange")):
        if m not in curves:
            continue
        c = curves[m]
        mean, std = c["returns"].mean(axis=0), c["returns"].std(axis=0)
        ax.plot(c["timesteps"], mean, color=color, label=f"{m} ({len(c['seeds'])} seeds)")
        ax.fill_between(c["timesteps"], mean - std, mean + std, color=color, alpha=0.2)
    for threshold in thresholds:
        ax.axhline(threshold, color="grey", ls="--", lw=0.8)
    if "hand_switch" in references:
        ax.axhline(references["hand_switch"][0], color="green", ls=":", lw=1, label="hand switch (reference)")
    singles = {k: v for k, v in references.items() if k != "hand_switch"}
    if singles:
        best = max(singles, key=lambda k: singles[k][0])
        ax.axhline(singles[best][0], color="red", ls=":", lw=1, label=f"best single expert ({best})")
    ax.set_xlabel("environment steps")
    ax.set_ylabel("deterministic eval return")
    ax.set_title("Pendulum-v1: MRMEL vs PPO (mean ± std over seeds)")
    ax.legend(loc="lower right", fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(paths["png"], dpi=120)
    plt.close(fig)
    return paths


def expert_references(n_episodes: int = 100) -> dict[str, tuple[float, float]]:
    """Standalone returns (mean, std) of each pool expert and of the hand-made switch."""
    from mrmel_sb3.experts_pendulum import SwitchingController, make_pendulum_experts, rollout_controller

    refs = {}
    for controller in [*make_pendulum_experts(), SwitchingController()]:
        returns = rollout_controller(controller, n_episodes=n_episodes, seed=123)
        refs[controller.name] = (float(returns.mean()), float(returns.std()))
    return refs


# Driver ---------------------------------------------------------------------------------------------------
class _DirectProgress:
    """Queue-like sink updating a tqdm bar, for in-process runs."""

    def __init__(self, bar: Any) -> None:
        self.bar = bar

    def put(self, n: int) -> None:
        self.bar.update(n)


def run_all(
    seeds: list[int],
    timesteps: int,
    eval_every: int,
    n_eval_episodes: int,
    workers: int,
    ppo_kwargs: dict[str, Any] | None = None,
) -> list[dict[str, Any]]:
    """Run both methods for every seed, in ``workers`` processes (1: in this process).

    :return: outputs of :func:`run_one`
    """
    from tqdm.auto import tqdm

    # Longest first (MRMEL steps cost more), so two workers finish close together.
    jobs = [(m, s) for m in ("MRMEL", "PPO") for s in seeds]
    rollout = (ppo_kwargs or {}).get("n_steps", PPO_KWARGS["n_steps"]) * N_ENVS
    total = len(jobs) * -(-timesteps // rollout) * rollout
    runs: list[dict[str, Any]] = []
    with tqdm(total=total, unit="step", desc=f"{len(jobs)} runs", smoothing=0.05) as bar:
        if workers <= 1:
            sink = _DirectProgress(bar)
            for method, seed in jobs:
                runs.append(run_one(method, seed, timesteps, eval_every, n_eval_episodes, sink, ppo_kwargs))
            return runs
        from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

        # spawn: no forked torch/OpenMP state in the children.
        ctx = mp.get_context("spawn")
        with ctx.Manager() as manager, ProcessPoolExecutor(workers, mp_context=ctx) as pool:
            progress = manager.Queue()
            pending = {
                pool.submit(run_one, m, s, timesteps, eval_every, n_eval_episodes, progress, ppo_kwargs)
                for m, s in jobs
            }
            while pending:
                done, pending = wait(pending, timeout=0.5, return_when=FIRST_COMPLETED)
                for future in done:
                    result = future.result()
                    runs.append(result)
                    bar.write(f"done: {result['method']} seed {result['seed']} in {result['seconds']:.0f} s")
                while True:
                    try:
                        bar.update(progress.get_nowait())
                    except queue.Empty:
                        break
    return runs


def main(argv: list[str] | None = None) -> dict[str, Path]:
    """Run the benchmark, print its tables and write its outputs.

    :param argv: command-line arguments (default ``sys.argv[1:]``)
    :return: the paths written
    """
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--timesteps", type=int, default=200_000, help="training budget per run (env steps)")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2], help="seeds, shared by both methods")
    parser.add_argument(
        "--threshold", type=float, nargs="+", default=[-400.0, -250.0], help="return threshold(s) to reach"
    )
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT, help="output folder")
    parser.add_argument("--eval-every", type=int, default=5_000, help="evaluate every this many env steps")
    parser.add_argument("--eval-episodes", type=int, default=10, help="deterministic episodes per evaluation")
    parser.add_argument("--workers", type=int, default=2, help="parallel processes (1 thread each)")
    parser.add_argument("--reference-episodes", type=int, default=100, help="episodes per standalone expert")
    parser.add_argument("--n-steps", type=int, default=None, help="override PPO n_steps (tiny smoke runs)")
    args = parser.parse_args(argv)

    start = time.perf_counter()
    ppo_kwargs = None if args.n_steps is None else {"n_steps": args.n_steps, "batch_size": min(64, args.n_steps)}
    references = expert_references(args.reference_episodes)
    print("Experts alone:", ", ".join(f"{k} {m:.1f} ± {s:.1f}" for k, (m, s) in references.items()))
    runs = run_all(args.seeds, args.timesteps, args.eval_every, args.eval_episodes, args.workers, ppo_kwargs)
    wall = time.perf_counter() - start

    curves = aggregate(runs)
    header, rows = curve_rows(curves)
    print("\nLearning curves (deterministic eval return, mean ± std over seeds)")
    print(markdown_table(header, rows))
    print("\nFinal returns")
    print(markdown_table(["method", "final return", "best eval return", "time per run"], final_rows(curves, runs)))
    print("\nSteps to threshold (seed-mean curve; ratio = steps_PPO / steps_MRMEL)")
    print(markdown_table(["threshold", "PPO", "MRMEL", "ratio", "per seed"], threshold_rows(curves, args.threshold)))
    command = "python benchmarks/pendulum_sample_efficiency.py " + " ".join(argv if argv is not None else sys.argv[1:])
    paths = write_outputs(runs, args.threshold, args.out, references, command.strip(), wall)
    print(f"\nwall time {wall / 60:.1f} min; wrote", ", ".join(str(p) for p in paths.values()))
    return paths


if __name__ == "__main__":
    main()
