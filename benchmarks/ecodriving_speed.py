"""Speed of the eco-driving VecEnv against raw libsumo stepping, measured side by side in one run.

Every simulation runs the same network, demand and SUMO seed at 100 % AV penetration:

- **raw**: libsumo ``simulationStep()`` only (no Python per vehicle), in its own process;
- **env**: :class:`~mrmel_sb3.ecodriving.vec_env.EcoDrivingVecEnv` with every AV in a slot, all slots
  stepping (observations, rewards, emissions, metrics), actions from ``--actions`` (IDM expert by
  default: realistic traffic and it includes the expert's cost; ``zero`` freezes stopped vehicles),
  once per ``--modes`` entry: ``inprocess`` (the simulation in this process) and/or a multiprocessing
  start method (the simulation in a worker process, observations and infos sent through a pipe).

Vehicle-steps per second: vehicles in the network (raw) or active slots (env) summed over steps,
divided by wall time; the warm-up is excluded. The machine may be shared and its load drifts, so the
simulations are *interleaved*: each repetition advances raw, then every env mode, by ``--chunk`` steps
at a time until the horizon, so all of them see the same load. The ratio env/raw is computed per
repetition and the median over ``--reps`` repetitions is reported (min and max beside it).

    python benchmarks/ecodriving_speed.py --horizon 600 --reps 5 --write benchmarks/results/ecodriving_speed/speed.md
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import platform
import statistics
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


def _raw_worker(conn, net: str, routes: str, step: float) -> None:
    """Raw libsumo in its own process: ``("load", (seed, warmup))`` then ``("steps", k)`` chunks."""
    from mrmel_sb3.ecodriving.sumo_home import ensure_sumo_home

    ensure_sumo_home()
    import libsumo

    started = False
    while True:
        cmd, data = conn.recv()
        if cmd == "close":
            if started:
                libsumo.close()
            conn.send(None)
            return
        if cmd == "load":
            seed, warmup = data
            args = ["-n", net, "-r", routes, "--step-length", f"{step:g}", "--time-to-teleport", "-1"]
            args += ["--collision.check-junctions", "--seed", str(seed), "--no-step-log", "--no-warnings"]
            if started:
                libsumo.load(args)
            else:
                libsumo.start(["sumo", *args])
                started = True
            for _ in range(round(warmup / step)):
                libsumo.simulationStep()
            conn.send(None)
        elif cmd == "steps":
            vehicle_steps = 0
            start = time.perf_counter()
            for _ in range(data):
                libsumo.simulationStep()
                vehicle_steps += libsumo.vehicle.getIDCount()
            conn.send((vehicle_steps, time.perf_counter() - start))


class _Raw:
    def __init__(self, net: str, routes: str, step: float) -> None:
        ctx = mp.get_context("spawn")
        self.conn, child = ctx.Pipe()
        self.proc = ctx.Process(target=_raw_worker, args=(child, net, routes, step), daemon=True)
        self.proc.start()
        child.close()

    def call(self, cmd: str, data=None):
        self.conn.send((cmd, data))
        return self.conn.recv()

    def close(self) -> None:
        self.call("close")
        self.proc.join(timeout=10)


class _Env:
    """One env mode: reset per repetition, stepped by chunks, timing only ``env.step``."""

    def __init__(self, built, mode: str, args, step: float) -> None:
        from mrmel_sb3.ecodriving.experts import IDMExpert
        from mrmel_sb3.ecodriving.vec_env import EcoDrivingVecEnv

        self.mode = mode
        self.actions = args.actions
        self.env = EcoDrivingVecEnv(
            [built],
            n_sims=1,
            slots_per_sim=args.slots,
            horizon=args.horizon + 100.0,  # the timed run never reaches the restart
            warmup=args.warmup,
            step_length=step,
            seed=args.seed,
            start_method=mode,
            lane_change_guard=not args.no_lane_change_guard,
        )
        self.env.set_scenario(built)
        self.idm = IDMExpert(self.env.layout)
        self.active = self.env.layout.index("active")
        self.rng = np.random.default_rng(args.seed)

    def reset(self, rep: int) -> int:
        self.env.seed(rep)
        self.obs = self.env.reset()
        return int(self.env.get_attr("episode_seed", indices=[0])[0])

    def steps(self, k: int) -> tuple[int, float]:
        env, obs = self.env, self.obs
        vehicle_steps = 0
        elapsed = 0.0
        for _ in range(k):
            if self.actions == "idm":
                actions = self.idm.act(obs)
            elif self.actions == "zero":
                actions = np.zeros((env.num_envs, 1), dtype=np.float32)
            else:
                actions = self.rng.uniform(-1.0, 1.0, size=(env.num_envs, 1)).astype(np.float32)
            start = time.perf_counter()
            obs, _, _, _ = env.step(actions)
            elapsed += time.perf_counter() - start
            vehicle_steps += int(obs[:, self.active].sum())
        self.obs = obs
        return vehicle_steps, elapsed


def main(argv: list[str] | None = None) -> dict[str, dict[str, float]]:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--horizon", type=float, default=600.0, help="simulated seconds incl. warm-up")
    parser.add_argument("--warmup", type=float, default=25.0)
    parser.add_argument("--demand", type=float, default=600.0, help="veh/h/lane")
    parser.add_argument("--slots", type=int, default=512, help="slots per simulation (enough for every AV)")
    parser.add_argument("--actions", choices=("idm", "zero", "random"), default="idm")
    parser.add_argument(
        "--modes",
        default=None,
        help="comma-separated env modes: 'inprocess' and/or a start method (default: inprocess and forkserver/spawn)",
    )
    parser.add_argument("--reps", type=int, default=5, help="repetitions (the median ratio is reported)")
    parser.add_argument("--chunk", type=int, default=25, help="steps each simulation runs before the next one's turn")
    parser.add_argument(
        "--no-lane-change-guard", action="store_true", help="disable the lane-change guard (saves its subscription)"
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--cache-dir", type=Path, default=None)
    parser.add_argument("--write", type=Path, default=None, help="write a markdown table to this file")
    parser.add_argument("--label", default="", help="label of the table in --write")
    args = parser.parse_args(argv)

    from mrmel_sb3.ecodriving.builder import build_scenario

    if args.modes is None:
        worker = "forkserver" if "forkserver" in mp.get_all_start_methods() else "spawn"
        modes = ["inprocess", worker]
    else:
        modes = [m.strip() for m in args.modes.split(",") if m.strip()]
    context = benchmark_context(1.0, args.demand)
    built = build_scenario(context, seed=args.seed, horizon=args.horizon, cache_dir=args.cache_dir)
    step = 0.5
    n_steps = round((args.horizon - args.warmup) / step)

    raw = _Raw(str(built.net_file), str(built.route_file), step)
    envs = [_Env(built, mode, args, step) for mode in modes]
    per_rep: list[dict[str, tuple[int, float]]] = []
    try:
        for rep in range(args.reps):
            seeds = {e.mode: e.reset(rep) for e in envs}
            raw.call("load", (seeds[modes[0]], args.warmup))
            acc = {name: [0, 0.0] for name in ["raw", *modes]}
            done = 0
            while done < n_steps:
                k = min(args.chunk, n_steps - done)
                results = [("raw", raw.call("steps", k))] + [(e.mode, e.steps(k)) for e in envs]
                for name, (vs, el) in results:
                    acc[name][0] += vs
                    acc[name][1] += el
                done += k
            per_rep.append({name: (vs, el) for name, (vs, el) in acc.items()})
            line = "  ".join(
                f"{name} {vs / el:8.0f}/s"
                + ("" if name == "raw" else f" (x{(vs / el) / (acc['raw'][0] / acc['raw'][1]):.3f})")
                for name, (vs, el) in acc.items()
            )
            print(f"rep {rep}: {line}", flush=True)
    finally:
        for e in envs:
            e.env.close()
        raw.close()

    def rate(r: dict, name: str) -> float:
        vs, el = r[name]
        return vs / el

    summary: dict[str, dict[str, float]] = {}
    raw_rates = [rate(r, "raw") for r in per_rep]
    for mode in modes:
        ratios = [rate(r, mode) / rate(r, "raw") for r in per_rep]
        env_rates = [rate(r, mode) for r in per_rep]
        summary[mode] = {
            "ratio": statistics.median(ratios),
            "ratio_min": min(ratios),
            "ratio_max": max(ratios),
            "env_rate": statistics.median(env_rates),
            "raw_rate": statistics.median(raw_rates),
            "us_per_vehicle_step": 1e6 / statistics.median(env_rates),
        }
    guard = "off" if args.no_lane_change_guard else "on"
    print(
        f"scenario: {context.name}, seed {args.seed}, {args.horizon:g} s ({n_steps} timed steps), 100% AVs, "
        f"actions {args.actions}, lane-change guard {guard}, {args.reps} reps of {args.chunk}-step chunks"
    )
    print(f"raw libsumo : median {statistics.median(raw_rates):9.0f} vehicle-steps/s")
    for mode, s in summary.items():
        print(
            f"env {mode:11s}: median {s['env_rate']:9.0f} vehicle-steps/s, "
            f"ratio env/raw median {s['ratio']:.3f} (min {s['ratio_min']:.3f}, max {s['ratio_max']:.3f})"
        )
    if args.write is not None:
        _write(args, context, n_steps, guard, summary, statistics.median(raw_rates))
    return summary


def _write(args, context, n_steps: int, guard: str, summary: dict, raw_rate: float) -> None:
    lines = [
        f"### {args.label or 'ecodriving_speed'}",
        "",
        f"`python benchmarks/ecodriving_speed.py --horizon {args.horizon:g} --reps {args.reps} --chunk {args.chunk}"
        f" --actions {args.actions}{' --no-lane-change-guard' if guard == 'off' else ''}`",
        "",
        f"scenario {context.name} (seed {args.seed}, {n_steps} timed steps, 100% AVs, lane-change guard {guard}),"
        f" Python {platform.python_version()}, {time.strftime('%Y-%m-%d')}; raw libsumo median {raw_rate:.0f}"
        " vehicle-steps/s (shared machine: compare ratios, not rates)",
        "",
        "| mode | env vehicle-steps/s (median) | µs / vehicle-step | ratio env/raw (median) | min | max |",
        "| --- | ---: | ---: | ---: | ---: | ---: |",
    ]
    for mode, s in summary.items():
        lines.append(
            f"| {mode} | {s['env_rate']:.0f} | {s['us_per_vehicle_step']:.1f} | **{s['ratio']:.3f}** "
            f"| {s['ratio_min']:.3f} | {s['ratio_max']:.3f} |"
        )
    args.write.parent.mkdir(parents=True, exist_ok=True)
    text = args.write.read_text() if args.write.exists() else "# Eco-driving env speed\n"
    args.write.write_text(text.rstrip("\n") + "\n\n" + "\n".join(lines) + "\n")
    print(f"wrote {args.write}")


if __name__ == "__main__":
    main(sys.argv[1:])
