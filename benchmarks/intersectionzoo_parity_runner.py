"""IntersectionZoo's side of ``benchmarks/intersectionzoo_parity.py``: runs IntersectionZoo's own env.

Runs under the Python of a scratch IntersectionZoo checkout (its ``venv``, see
``intersectionzoo_parity.py --help``), never under this project's environment, and imports nothing of
this project. ``bench/izoo_path.py`` of the checkout is imported first: it binds the name ``sumo`` to
IntersectionZoo's ``code/sumo`` and changes to the checkout root (IntersectionZoo reads ``resources/``
relative to the working directory).

Two modes:

- episodes (default): per (condition, task, seed) one 1000 s episode of ``IntersectionZooEnv`` stepped
  with no actions (``env.step({})``): ``all_human`` at penetration 0 (IntersectionZoo's baseline),
  ``av_sumo`` at penetration 1 (every vehicle gets IntersectionZoo's AV vType and SUMO drives it). The
  metrics are computed from the env's own per-vehicle series after the episode (``_filtered_metrics``:
  completed vehicles that were never in the control region during the 50 + 1 warm-up steps), with the
  env's ``get_metrics`` values beside them as a cross-check. One CSV row per episode is appended (and
  flushed) as soon as it ends; rows already in ``--out`` are skipped, so an interrupted run resumes.
- ``--flags FILE``: per task, what IntersectionZoo's own route generator makes of it, captured by
  replacing its ``gen_routes`` with a recorder: demand per lane, number of demand lanes and the share per
  destination. Run under several ``PYTHONHASHSEED`` values, it shows which tasks' turn shares depend on
  the string-hash seed.
"""

from __future__ import annotations

import argparse
import csv
import os
import sys
import time
from pathlib import Path
from typing import Any

FIELDS = [
    "env",
    "task",
    "seed",
    "condition",
    "penetration",
    "horizon",
    "throughput",
    "time_in_control_region",
    "stopped_time",
    "co2_approach_per_vehicle",
    "co2_moves_type",
    "vehicle_set",
    "n_departed",
    "n_warmup_excluded",
    "n_rl",
    "end_time",
    "early_end",
    "iz_num_vehicle_completed",
    "iz_stopping_time",
    "iz_regular_approach_vehicle_emission_68_46",
    "agent_steps",
    "wall_s",
    "pythonhashseed",
]
CONDITIONS = {"all_human": 0.0, "av_sumo": 1.0}
EMISSION_CONDITION = "68_46"
DATASET = "dataset/intersectionzoo-salt-lake-city"


def _setup(izoo: Path) -> None:
    sys.path.insert(0, str(izoo / "bench"))
    import izoo_path  # noqa: F401  # binds `sumo` to IZ's code/sumo and chdirs to the checkout


def _task_context(task: str, penetration: float) -> Any:
    from env.task_context import PathTaskContext
    from sumo.constants import REGULAR

    intersection, approach = task.split("_")
    return PathTaskContext(
        dir=Path(DATASET) / intersection,
        single_approach=approach,
        penetration_rate=penetration,
        temperature_humidity=EMISSION_CONDITION,
        electric_or_regular=REGULAR,
    )


def _done_keys(out: Path) -> set[tuple[str, str, str]]:
    if not out.is_file():
        return set()
    with out.open(newline="") as f:
        return {(r["task"], r["seed"], r["condition"]) for r in csv.DictReader(f)}


def run_episode(task: str, seed: int, condition: str, horizon: float, work: Path) -> dict[str, Any]:
    """One episode of IntersectionZoo's env with no actions, and its metrics.

    :param task: ``"<intersection>_<approach>"``
    :param seed: IntersectionZoo's reset seed (route generation and SUMO)
    :param condition: ``all_human`` or ``av_sumo``
    :param horizon: ``simulation_duration`` (s, warm-up included)
    :param work: IntersectionZoo's working directory
    """
    from env.config import IntersectionZooEnvConfig
    from env.environment import IntersectionZooEnv
    from sumo.constants import REGULAR

    penetration = CONDITIONS[condition]
    config = IntersectionZooEnvConfig(
        task_context=_task_context(task, penetration),
        working_dir=work,
        logging=False,
        moves_emissions_models=[EMISSION_CONDITION],
        moves_emissions_models_conditions=[REGULAR],
        simulation_duration=int(horizon),
    )
    t0 = time.time()
    env = IntersectionZooEnv({"intersectionzoo_env_config": config})
    env.reset(seed=seed)
    agent_steps = 0
    try:
        while True:
            _, _, terminated, _, _ = env.step({})
            agent_steps += len(env.traffic_state.current_vehicles)
            if terminated["__all__"]:
                break
        end_time = float(env.traci.simulation.getTime())
        series = env._filtered_metrics()  # completed, never in the control region during warm-up
        step = config.sim_step_duration
        key = f"approach_emission_{EMISSION_CONDITION}_{REGULAR}"
        n = len(series)
        control = [len(s["speed"]) * step for s in series.values()]
        stopped = [sum(1 for v in s["speed"] if v < 1) * step for s in series.values()]
        co2 = [sum(s[key]) for s in series.values()]
        iz = env.get_metrics() if n else {}
        n_departed = len(env.traffic_state.vehicles)
        n_rl = sum(1 for v in env.traffic_state.vehicles if v.startswith("rl"))
        excluded = len(env.warmup_vehicles)
    finally:
        env.close()
    mean = lambda xs: sum(xs) / len(xs) if xs else float("nan")  # noqa: E731
    return {
        "env": "intersectionzoo",
        "task": task,
        "seed": seed,
        "condition": condition,
        "penetration": penetration,
        "horizon": horizon,
        "throughput": n,
        "time_in_control_region": mean(control),
        "stopped_time": mean(stopped),
        "co2_approach_per_vehicle": mean(co2),
        "co2_moves_type": "own",
        "vehicle_set": "iz",
        "n_departed": n_departed,
        "n_warmup_excluded": excluded,
        "n_rl": n_rl,
        "end_time": end_time,
        "early_end": int(end_time < horizon),
        "iz_num_vehicle_completed": iz.get("num_vehicle_completed", 0),
        "iz_stopping_time": iz.get("stopping_time", float("nan")),
        "iz_regular_approach_vehicle_emission_68_46": iz.get(
            f"regular_approach_vehicle_emission_{EMISSION_CONDITION}", float("nan")
        ),
        "agent_steps": agent_steps,
        "wall_s": round(time.time() - t0, 2),
        "pythonhashseed": os.environ.get("PYTHONHASHSEED", ""),
    }


def flags(tasks: list[str], out: Path) -> None:
    """Per task, IntersectionZoo's own demand and turn shares (its ``gen_routes`` replaced by a recorder).

    :param tasks: tasks
    :param out: CSV to write
    """
    import sumo.generate_files as gf
    from env.config import IntersectionZooEnvConfig

    captured: dict[str, Any] = {}

    def record(penetration_rate: float, rl_veh_params: Any, routes_inflows: dict, **kwargs: Any) -> None:
        captured["routes"] = routes_inflows

    gf.gen_routes = record
    rows = []
    for task in tasks:
        captured.clear()
        context = _task_context(task, 0.0)
        gf._create_routes_from_pathtask(context, IntersectionZooEnvConfig(working_dir=Path("/tmp")), "")
        routes = captured.get("routes", {})
        per_dest: dict[str, float] = {}
        lanes: set[int] = set()
        total = 0.0
        for name, (_, route_lanes, inflow) in routes.items():
            dest = name.split("_")[1]
            per_dest[dest] = per_dest.get(dest, 0.0) + inflow
            lanes.update(route_lanes)
            total += inflow
        rows.append(
            {
                "task": task,
                "iz_vph_per_lane": round(total, 6),
                "iz_demand_lanes": len(lanes),
                "iz_shares": ";".join(f"{d}:{v / total:.4f}" for d, v in sorted(per_dest.items())) if total else "",
                "pythonhashseed": os.environ.get("PYTHONHASHSEED", ""),
            }
        )
    with out.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--izoo", required=True, help="IntersectionZoo checkout (with bench/izoo_path.py)")
    parser.add_argument("--tasks", nargs="+", required=True)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--conditions", nargs="+", default=list(CONDITIONS), choices=list(CONDITIONS))
    parser.add_argument("--horizon", type=float, default=1000.0)
    parser.add_argument("--out", help="episode rows CSV (appended, resumed)")
    parser.add_argument("--flags", help="write IntersectionZoo's demand and turn shares per task to this CSV instead")
    args = parser.parse_args()
    izoo = Path(args.izoo).resolve()
    out = Path(args.out).resolve() if args.out else None
    flags_out = Path(args.flags).resolve() if args.flags else None
    _setup(izoo)
    if flags_out is not None:
        flags(args.tasks, flags_out)
        return
    if out is None:
        parser.error("--out is needed to run episodes")
    work = izoo / "wd" / f"parity_{os.getpid()}"
    work.mkdir(parents=True, exist_ok=True)
    done = _done_keys(out)
    # every all-human row first (the baseline is needed first); seed by seed, so that a run cut short has
    # every task at the same number of seeds
    for condition in args.conditions:
        for seed in args.seeds:
            for task in args.tasks:
                if (task, str(seed), condition) in done:
                    continue
                row = run_episode(task, seed, condition, args.horizon, work)
                new = not out.is_file()
                with out.open("a", newline="") as f:
                    writer = csv.DictWriter(f, fieldnames=FIELDS)
                    if new:
                        writer.writeheader()
                    writer.writerow(row)
                print(
                    f"{condition} {task} seed {seed}: throughput {row['throughput']}, "
                    f"CO2 {row['co2_approach_per_vehicle']:.2f} g, {row['wall_s']} s",
                    flush=True,
                )


if __name__ == "__main__":
    main()
