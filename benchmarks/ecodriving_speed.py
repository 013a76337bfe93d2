"""Speed of the eco-driving VecEnv against raw libsumo stepping, measured in one run.

Both sides simulate the same network, demand and SUMO seed at 100 % AV penetration:

- **raw**: libsumo ``simulationStep()`` only (no Python per vehicle), in a fresh process;
- **env**: :class:`~mrmel_sb3.ecodriving.vec_env.EcoDrivingVecEnv` with every AV in a slot, all slots
  stepping (observations, rewards, emissions, metrics), actions from ``--actions`` (IDM expert by
  default: realistic traffic and it includes the expert's cost; ``zero`` freezes stopped vehicles).

Vehicle-steps per second: vehicles in the network (raw) or active slots (env) summed over steps,
divided by wall time. The warm-up is excluded from both. The raw run is timed before and after the
env run and averaged (the machine load may drift). Prints both rates and their ratio.

    python benchmarks/ecodriving_speed.py --horizon 600 --actions idm
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import sys
import time
from pathlib import Path

import numpy as np

from mrmel_sb3.ecodriving.context import ApproachContext, make_context


def benchmark_context(penetration: float = 1.0, demand: float = 600.0):
    """A busy 4-approach intersection: 2-3 lanes, 250-300 m, 13.4 m/s, 60 s cycle.

    :param penetration: AV penetration rate
    :param demand: arrivals per lane (veh/h/lane)
    """
    approaches = (
        ApproachContext("A", lanes=3, length=300.0, speed_limit=13.4, grade=0.02, demand=demand),
        ApproachContext("B", lanes=2, length=250.0, speed_limit=13.4, grade=0.0, demand=demand),
        ApproachContext("C", lanes=3, length=300.0, speed_limit=13.4, grade=-0.01, demand=demand),
        ApproachContext("D", lanes=2, length=250.0, speed_limit=13.4, grade=0.0, demand=demand),
    )
    return make_context("speed-benchmark", approaches, cycle=60.0, n_green_phases=2, penetration=penetration)


def _raw(net: str, routes: str, seed: int, horizon: float, warmup: float, step: float, out: mp.Queue) -> None:
    from mrmel_sb3.ecodriving.sumo_home import ensure_sumo_home

    ensure_sumo_home()
    import libsumo

    libsumo.start(
        [
            "sumo",
            "-n",
            net,
            "-r",
            routes,
            "--step-length",
            f"{step:g}",
            "--time-to-teleport",
            "-1",
            "--collision.check-junctions",
            "--seed",
            str(seed),
            "--no-step-log",
            "--no-warnings",
        ]
    )
    for _ in range(round(warmup / step)):
        libsumo.simulationStep()
    n_steps = round((horizon - warmup) / step)
    vehicle_steps = 0
    start = time.perf_counter()
    for _ in range(n_steps):
        libsumo.simulationStep()
        vehicle_steps += libsumo.vehicle.getIDCount()
    elapsed = time.perf_counter() - start
    libsumo.close()
    out.put((vehicle_steps, elapsed, n_steps))


def main(argv: list[str] | None = None) -> dict[str, float]:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--horizon", type=float, default=600.0, help="simulated seconds incl. warm-up")
    parser.add_argument("--warmup", type=float, default=25.0)
    parser.add_argument("--demand", type=float, default=600.0, help="veh/h/lane")
    parser.add_argument("--slots", type=int, default=512, help="slots per simulation (enough for every AV)")
    parser.add_argument("--actions", choices=("idm", "zero", "random"), default="idm")
    parser.add_argument("--start-method", default=None, help="'inprocess' or a multiprocessing start method")
    parser.add_argument(
        "--no-lane-change-guard", action="store_true", help="disable the lane-change guard (saves its subscription)"
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--cache-dir", type=Path, default=None)
    args = parser.parse_args(argv)

    from mrmel_sb3.ecodriving.builder import build_scenario
    from mrmel_sb3.ecodriving.experts import IDMExpert
    from mrmel_sb3.ecodriving.vec_env import EcoDrivingVecEnv

    context = benchmark_context(1.0, args.demand)
    built = build_scenario(context, seed=args.seed, horizon=args.horizon, cache_dir=args.cache_dir)
    step = 0.5

    def raw_run() -> tuple[int, float]:
        ctx = mp.get_context("spawn")
        queue = ctx.Queue()
        proc = ctx.Process(
            target=_raw,
            args=(str(built.net_file), str(built.route_file), args.seed, args.horizon, args.warmup, step, queue),
        )
        proc.start()
        vehicle_steps, elapsed, _ = queue.get()
        proc.join()
        return vehicle_steps, elapsed

    # raw before and after the env run, averaged: the machine load may drift during the run
    raw_before = raw_run()
    env = EcoDrivingVecEnv(
        [built],
        n_sims=1,
        slots_per_sim=args.slots,
        horizon=args.horizon + 100.0,  # the timed run never reaches the restart
        warmup=args.warmup,
        step_length=step,
        seed=args.seed,
        start_method=args.start_method,
        lane_change_guard=not args.no_lane_change_guard,
    )
    env.set_scenario(built)
    obs = env.reset()
    idm = IDMExpert(env.layout)
    rng = np.random.default_rng(args.seed)
    active = env.layout.index("active")
    n_steps = round((args.horizon - args.warmup) / step)
    vehicle_steps = 0
    start = time.perf_counter()
    for _ in range(n_steps):
        if args.actions == "idm":
            actions = idm.act(obs)
        elif args.actions == "zero":
            actions = np.zeros((env.num_envs, 1), dtype=np.float32)
        else:
            actions = rng.uniform(-1.0, 1.0, size=(env.num_envs, 1)).astype(np.float32)
        obs, _, _, _ = env.step(actions)
        vehicle_steps += int(obs[:, active].sum())
    env_elapsed = time.perf_counter() - start
    current = env.current_metrics()[0]
    env.close()
    raw_after = raw_run()
    raw_vehicle_steps = raw_before[0]
    raw_elapsed = 0.5 * (raw_before[1] + raw_after[1])
    raw_rate = raw_vehicle_steps / raw_elapsed
    env_rate = vehicle_steps / env_elapsed
    print(f"scenario: {context.name}, seed {args.seed}, {args.horizon:g} s ({n_steps} timed steps), 100% AVs")
    print(f"raw libsumo : {raw_vehicle_steps:9d} vehicle-steps in {raw_elapsed:7.2f} s = {raw_rate:10.0f} /s")
    print(
        f"env ({args.actions:6s}): {vehicle_steps:9d} vehicle-steps in {env_elapsed:7.2f} s = {env_rate:10.0f} /s "
        f"(uncontrolled AVs: {current.n_av_uncontrolled})"
    )
    guard = "off" if args.no_lane_change_guard else "on"
    print(f"ratio env/raw: {env_rate / raw_rate:.3f} (lane-change guard {guard}, start method {env.start_method})")
    return {"raw_rate": raw_rate, "env_rate": env_rate, "ratio": env_rate / raw_rate}


if __name__ == "__main__":
    main(sys.argv[1:])
