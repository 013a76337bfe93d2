"""Does the training reward rank controllers as the evaluation does? (a one-off diagnostic)

For GLOSA and trained models, drive every AV of the same held-out tasks (same seeds) and report side by
side, per controller: the mean per-AV return under the training config's reward (undiscounted, completed
AVs only), the CO2 per vehicle, the throughput and the travel time of the episode. A learned controller
with a higher return than GLOSA but worse metrics means the reward is misaligned with the evaluation; a
lower return means the optimiser did not find what GLOSA does.

    python research/benchmarks/reward_alignment.py runs/mrmel --config runs/mrmel/config.yaml --n-tasks 8 \\
        --penetration 1.0 --out research/benchmarks/results/reward_alignment/table.md
"""

from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from mrmel_sb3.ecodriving.reward import RewardConfig
from mrmel_sb3.ecodriving.simulation import SlotSimulation
from mrmel_sb3.experiments import factory
from mrmel_sb3.experiments.config import load_config
from mrmel_sb3.experiments.evaluation import EvalTask, make_controller


def episode(context: Any, controller: Any, cfg: Any, penetration: float, seed: int) -> dict[str, float]:
    """One episode: mean return of the AVs that completed their trip, and the episode's metrics.

    :param context: the task
    :param controller: ``"glosa"`` or a callable ``obs -> actions``
    :param cfg: the experiment config (reward, slots, horizon)
    :param penetration: AV penetration
    :param seed: episode seed
    """
    reward = RewardConfig(**cfg.env.reward.__dict__)  # the config section has the same fields
    sim = SlotSimulation(
        [context],
        n_slots=cfg.env.slots_per_sim,
        horizon=cfg.env.horizon,
        warmup=cfg.env.warmup,
        seed=seed,
        reward_config=reward,
        penetration=penetration,
        auto_restart=False,
    )
    from mrmel_sb3.ecodriving.rollout import _make_controller

    act = _make_controller(controller, sim.layout)
    end_episodes = getattr(controller, "end_episodes", None)
    returns: list[float] = []
    try:
        obs = sim.reset(episode_seed=seed)
        while True:
            obs, _, dones, infos = sim.step(np.asarray(act(obs), dtype=np.float64).reshape(sim.n_slots, 1))
            for k in np.flatnonzero(dones):
                info = infos[k]
                if "episode" in info and not info.get("TimeLimit.truncated", False):
                    returns.append(float(info["episode"]["r"]))
            if end_episodes is not None and dones.any():
                end_episodes(np.flatnonzero(dones))
            if "sim_episode" in infos[0]:
                m = infos[0]["sim_episode"]
                return {
                    "return": float(np.mean(returns)) if returns else float("nan"),
                    "completed_avs": len(returns),
                    "co2_per_vehicle": m.co2_per_vehicle,
                    "throughput": m.throughput,
                    "travel_time": m.travel_time,
                }
    finally:
        sim.close()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("runs", nargs="+", help="trained run folders (model.zip, config.yaml)")
    p.add_argument("--config", required=True, help="config giving the tasks and the reward (a run's config.yaml)")
    p.add_argument("--n-tasks", type=int, default=8, help="held-out tasks (the config's split, first N)")
    p.add_argument("--penetration", type=float, default=1.0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True, help="markdown table to write (a CSV is written next to it)")
    args = p.parse_args(argv)
    cfg = load_config(args.config)
    _, held_out, _ = factory.scenario_sets(cfg.env)
    tasks = list(held_out)[: args.n_tasks]
    controllers: dict[str, Any] = {"glosa": lambda: "glosa"}
    for run in args.runs:
        run_cfg = load_config(Path(run) / "config.yaml")
        task = EvalTask(
            Path(run).name,
            "",
            0,
            {},
            args.penetration,
            args.seed,
            cfg.env.horizon,
            cfg.env.warmup,
            "model",
            str(Path(run) / "model.zip"),
            tuple(run_cfg.experts),
            run_cfg.gating,
        )
        controllers[Path(run).name] = lambda task=task: make_controller(task)
    rows = []
    for name, make in controllers.items():
        per = [episode(ctx, make(), cfg, args.penetration, args.seed) for ctx in tasks]
        row = {"controller": name, **{k: float(np.nanmean([e[k] for e in per])) for k in per[0]}}
        rows.append(row)
        print(row, flush=True)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    keys = list(rows[0])
    with out.with_suffix(".csv").open("w", newline="") as fh:
        w = csv.DictWriter(fh, keys)
        w.writeheader()
        w.writerows(rows)
    lines = [
        f"Reward vs. metrics, {len(tasks)} tasks of `{cfg.env.eval_split}`, {args.penetration:.0%} AVs, seed "
        f"{args.seed}; reward of `{args.config}` (w_emission {cfg.env.reward.w_emission:g}); means over tasks",
        "",
        "| controller | mean AV return | completed AVs | CO2 per vehicle (g) | throughput | travel time (s) |",
        "| --- | ---: | ---: | ---: | ---: | ---: |",
    ]
    for r in rows:
        lines.append(
            f"| {r['controller']} | {r['return']:.1f} | {r['completed_avs']:.1f} | {r['co2_per_vehicle']:.1f} "
            f"| {r['throughput']:.1f} | {r['travel_time']:.1f} |"
        )
    out.write_text("\n".join(lines) + "\n")
    print(out.read_text())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
