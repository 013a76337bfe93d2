"""Per-step cost of the NeuralMOVES emission model beside SUMO's HBEFA4, measured side by side in one run.

Two simulations of the same network, demand and SUMO seed (all-human traffic, so the traffic is
identical) run in two worker processes (libsumo holds one simulation per process), one with
``emission_model="sumo"`` (SUMO's HBEFA4 CO2 read per vehicle and step) and one with
``emission_model="neuralmoves"`` (:mod:`mrmel_sb3.ecodriving.neuralmoves`). The machine may be
shared and its load drifts, so the two are *interleaved*: each repetition advances one, then the
other, by ``--chunk`` steps at a time until the horizon. Reported per repetition, median over
``--reps`` (min and max beside it):

- **step**: wall time of ``SlotSimulation.step`` per simulation step (SUMO stepping included), and
  the ratio neuralmoves / sumo;
- **model**: the emission model's own time per step: for NeuralMOVES its ``__call__`` (inside the
  step), for SUMO the CO2 getters of every vehicle, re-read after the step outside the timed section
  (what the simulation's fast path costs; SUMO computes the emission when asked).

    nice python benchmarks/emission_model_speed.py --horizon 600 --reps 5 \
        --write benchmarks/results/emission_model_speed/speed.md
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import platform
import statistics
import sys
import time
from pathlib import Path

from mrmel_sb3.ecodriving.context import ApproachContext, VehicleMixEntry, make_context
from mrmel_sb3.ecodriving.neuralmoves import NeuralMOVESEmissionModel

MODELS = ("sumo", "neuralmoves")


def benchmark_context(demand: float = 600.0):
    """A busy 4-approach intersection (2-3 lanes, 250-300 m, 13.4 m/s, 60 s cycle) with a mixed fleet.

    :param demand: arrivals per lane (veh/h/lane)
    """
    approaches = (
        ApproachContext("A", lanes=3, length=300.0, speed_limit=13.4, grade=0.02, demand=demand),
        ApproachContext("B", lanes=2, length=250.0, speed_limit=13.4, grade=0.0, demand=demand),
        ApproachContext("C", lanes=3, length=300.0, speed_limit=13.4, grade=-0.01, demand=demand),
        ApproachContext("D", lanes=2, length=250.0, speed_limit=13.4, grade=0.0, demand=demand),
    )
    mix = (
        VehicleMixEntry("passenger", "gasoline", 5, 0.5),
        VehicleMixEntry("passenger", "gasoline", 13, 0.25),
        VehicleMixEntry("passenger", "diesel", 8, 0.05),
        VehicleMixEntry("delivery", "gasoline", 8, 0.12),
        VehicleMixEntry("truck", "diesel", 10, 0.05),
        VehicleMixEntry("bus", "diesel", 10, 0.03),
    )
    return make_context(
        "emission-speed-benchmark",
        approaches,
        cycle=60.0,
        n_green_phases=2,
        penetration=0.0,
        vehicle_mix=mix,
        electric_share=0.05,
    )


class _TimedNeuralMOVES(NeuralMOVESEmissionModel):
    """NeuralMOVES with a stopwatch around each call."""

    seconds = 0.0

    def __call__(self, inputs):  # type: ignore[no-untyped-def]
        start = time.perf_counter()
        out = super().__call__(inputs)
        self.seconds += time.perf_counter() - start
        return out


def _worker(conn, model_name: str, horizon: float, warmup: float, seed: int) -> None:
    """One simulation: ``("reset", None)`` then ``("steps", k)`` chunks; replies with timings."""
    from mrmel_sb3.ecodriving.simulation import SlotSimulation

    model = _TimedNeuralMOVES() if model_name == "neuralmoves" else "sumo"
    sim = SlotSimulation(
        [benchmark_context()],
        n_slots=8,
        horizon=horizon,
        warmup=warmup,
        seed=seed,
        emission_model=model,
        auto_restart=False,
    )
    steps_total = round((horizon - warmup) / sim.step_length) - 1
    done = 0
    try:
        while True:
            cmd, k = conn.recv()
            if cmd == "close":
                return
            if cmd == "reset":
                sim.reset(episode_seed=seed)
                done = 0
                conn.send(steps_total)
                continue
            step_s = model_s = vehicles = 0.0
            before = model.seconds if isinstance(model, _TimedNeuralMOVES) else 0.0
            for _ in range(min(k, steps_total - done)):
                start = time.perf_counter()
                sim.step(None)
                step_s += time.perf_counter() - start
                vehicles += len(sim._current["rows"])
                if model_name == "sumo" and sim._native is not None:
                    # what the simulation's fast path spends on SUMO's CO2 (re-read, outside the step timing)
                    native, ids = sim._native, sim._alive_ids
                    start = time.perf_counter()
                    for vid in ids:
                        native.vehicle_getCO2Emission(vid)
                    model_s += time.perf_counter() - start
                done += 1
            if isinstance(model, _TimedNeuralMOVES):
                model_s = model.seconds - before
            conn.send((step_s, model_s, vehicles, done))
    finally:
        sim.close()


def run(horizon: float, warmup: float, reps: int, chunk: int, seed: int) -> dict[str, list[dict[str, float]]]:
    """Interleaved repetitions; per model and repetition: µs per step, model µs per step, vehicles per step.

    :param horizon: episode length (s)
    :param warmup: warm-up (s), not timed
    :param reps: repetitions
    :param chunk: steps per turn
    :param seed: scenario and SUMO seed
    """
    ctx = mp.get_context("forkserver" if "forkserver" in mp.get_all_start_methods() else "spawn")
    pipes, procs = {}, []
    for name in MODELS:
        parent, child = ctx.Pipe()
        proc = ctx.Process(target=_worker, args=(child, name, horizon, warmup, seed), daemon=True)
        proc.start()
        pipes[name], _ = parent, procs.append(proc)
    results: dict[str, list[dict[str, float]]] = {name: [] for name in MODELS}
    try:
        for _ in range(reps):
            totals = {name: [0.0, 0.0, 0.0, 0] for name in MODELS}
            n_steps = 0
            for name in MODELS:
                pipes[name].send(("reset", None))
                n_steps = pipes[name].recv()
            while min(t[3] for t in totals.values()) < n_steps:
                for name in MODELS:
                    pipes[name].send(("steps", chunk))
                    step_s, model_s, vehicles, done = pipes[name].recv()
                    t = totals[name]
                    t[0], t[1], t[2], t[3] = t[0] + step_s, t[1] + model_s, t[2] + vehicles, done
            for name, (step_s, model_s, vehicles, done) in totals.items():
                results[name].append(
                    {
                        "step_us": 1e6 * step_s / done,
                        "model_us": 1e6 * model_s / done,
                        "vehicles": vehicles / done,
                        "steps": done,
                    }
                )
    finally:
        for name in MODELS:
            pipes[name].send(("close", None))
        for proc in procs:
            proc.join(timeout=30)
    return results


def report(results: dict[str, list[dict[str, float]]], command: str) -> str:
    """Markdown table of the medians and the ratios.

    :param results: output of :func:`run`
    :param command: the command line, printed above the table
    """
    sumo, moves = results["sumo"], results["neuralmoves"]
    ratios = [m["step_us"] / s["step_us"] for s, m in zip(sumo, moves)]
    model_ratios = [m["model_us"] / s["model_us"] for s, m in zip(sumo, moves)]
    lines = [
        f"`{command}`",
        "",
        f"scenario emission-speed-benchmark (all human, mixed fleet, {sumo[0]['steps']:.0f} timed steps, "
        f"{statistics.median(r['vehicles'] for r in sumo):.0f} vehicles per step on average), "
        f"{len(sumo)} interleaved repetitions, Python {platform.python_version()}, {time.strftime('%Y-%m-%d')}; "
        "shared machine: compare ratios, not absolute times",
        "",
        "| emission model | µs / step (median) | min | max | model µs / step (median) | model µs / vehicle |",
        "| --- | ---: | ---: | ---: | ---: | ---: |",
    ]
    for name, rows in results.items():
        step = [r["step_us"] for r in rows]
        model = statistics.median(r["model_us"] for r in rows)
        per_vehicle = model / statistics.median(r["vehicles"] for r in rows)
        lines.append(
            f"| {name} | {statistics.median(step):.0f} | {min(step):.0f} | {max(step):.0f} | "
            f"{model:.0f} | {per_vehicle:.2f} |"
        )
    lines += [
        "",
        f"step time neuralmoves / sumo: **{statistics.median(ratios):.3f}** (median; min {min(ratios):.3f}, "
        f"max {max(ratios):.3f})",
        f"model time neuralmoves / sumo: **{statistics.median(model_ratios):.2f}** (median; min "
        f"{min(model_ratios):.2f}, max {max(model_ratios):.2f})",
    ]
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--horizon", type=float, default=600.0, help="episode length (s)")
    parser.add_argument("--warmup", type=float, default=25.0, help="untimed warm-up (s)")
    parser.add_argument("--reps", type=int, default=5, help="interleaved repetitions")
    parser.add_argument("--chunk", type=int, default=25, help="steps per turn")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--write", type=Path, default=None, help="also write the table to this file")
    args = parser.parse_args()
    command = "python benchmarks/emission_model_speed.py " + " ".join(sys.argv[1:])
    text = report(run(args.horizon, args.warmup, args.reps, args.chunk, args.seed), command.strip())
    print(text, end="")
    if args.write is not None:
        args.write.parent.mkdir(parents=True, exist_ok=True)
        args.write.write_text("# Emission model speed: NeuralMOVES beside SUMO's HBEFA4\n\n" + text)
        print(f"wrote {args.write}")


if __name__ == "__main__":
    main()
