"""Simulations in local worker processes against Ray actors, side by side in one run; bytes on the wire.

Both sides are :class:`~mrmel_sb3.ecodriving.vec_env.EcoDrivingVecEnv` over the same real Salt Lake City
training tasks, seeds and GLOSA actions (so the traffic is the same and the sides are bit-identical):

- **local**: ``backend="local"``, one worker process per simulation, commands and replies through pipes;
- **ray**: ``backend="ray"``, one Ray actor per simulation on a Ray instance on this machine (127.0.0.1).

The machine may be shared and its load drifts, so the sides are *interleaved*: each repetition steps
local, then ray, ``--chunk`` steps at a time, for ``--steps`` steps. Reported per side: env steps per
second, AV decisions per second (occupied slots) and the time of one step; the ratio ray / local is
taken per repetition and the median over ``--reps`` is reported with its range. Then the step reply
of one simulation is pickled as the workers send it (occupied rows, empty slots' infos as bits) and as
it was sent before (the full observation array and one dict per slot), over the same steps.

    python benchmarks/ray_vs_local.py --reps 5 --write benchmarks/results/ray_vs_local/ray_vs_local.md
"""

from __future__ import annotations

import argparse
import os
import pickle
import platform
import statistics
import time
from pathlib import Path

import numpy as np


def _sides(args: argparse.Namespace, scenarios: list) -> dict:
    from mrmel_sb3.ecodriving.vec_env import EcoDrivingVecEnv

    common = dict(n_sims=args.n_sims, slots_per_sim=args.slots, horizon=args.horizon, warmup=25.0, seed=0)
    return {backend: EcoDrivingVecEnv(scenarios, backend=backend, **common) for backend in ("local", "ray")}


def _wire_bytes(args: argparse.Namespace, scenarios: list) -> tuple[float, float, float]:
    """Mean pickled bytes of one simulation's step reply: packed (today), unpacked (before); mean AVs."""
    from mrmel_sb3.ecodriving.experts import GLOSAExpert
    from mrmel_sb3.ecodriving.simulation import SlotSimulation
    from mrmel_sb3.ecodriving.vec_env import _PackedInfos, _PackedObs

    sim = SlotSimulation(scenarios, n_slots=args.slots, horizon=args.horizon, warmup=25.0, seed=0)
    glosa = GLOSAExpert(sim.layout)
    active = sim.layout.index("active")
    packed, unpacked, avs = [], [], []
    try:
        obs = sim.reset()
        for _ in range(args.skip):
            obs, _, _, _ = sim.step(glosa.act(obs))
        for _ in range(args.steps):
            obs, rewards, dones, infos = sim.step(glosa.act(obs))
            before = ("ok", (obs, rewards, dones, infos, None))
            after = ("ok", (_PackedObs(obs), rewards, dones, _PackedInfos(infos, sim._empty_obs), None))
            unpacked.append(len(pickle.dumps(before, protocol=pickle.HIGHEST_PROTOCOL)))
            packed.append(len(pickle.dumps(after, protocol=pickle.HIGHEST_PROTOCOL)))
            avs.append(float((obs[:, active] > 0.5).sum()))
    finally:
        sim.close()
    return float(np.mean(packed)), float(np.mean(unpacked)), float(np.mean(avs))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--n-sims", type=int, default=2, help="simulations per side (default: %(default)s)")
    parser.add_argument("--slots", type=int, default=128, help="AV slots per simulation (default: %(default)s)")
    parser.add_argument("--steps", type=int, default=600, help="env steps per repetition (default: %(default)s)")
    parser.add_argument("--chunk", type=int, default=50, help="steps per side before switching (default: %(default)s)")
    parser.add_argument("--reps", type=int, default=5, help="repetitions (default: %(default)s)")
    parser.add_argument(
        "--skip",
        type=int,
        default=300,
        help="steps run before measuring, so the approach has filled with traffic (default: %(default)s)",
    )
    parser.add_argument("--horizon", type=float, default=1000.0, help="sim episode length, s (default: %(default)s)")
    parser.add_argument("--tasks", type=int, default=8, help="training tasks drawn from (default: %(default)s)")
    parser.add_argument("--write", default=None, help="markdown report to write")
    args = parser.parse_args()

    import ray

    from mrmel_sb3.ecodriving.experts import GLOSAExpert
    from mrmel_sb3.ecodriving.ray_backend import init_ray
    from mrmel_sb3.experiments import factory
    from mrmel_sb3.experiments.config import load_config

    cfg = load_config(
        Path(factory.__file__).parents[1] / "configs" / "mrmel.yaml", [f"env.n_train_scenarios={args.tasks}"]
    )
    train, _, _ = factory.scenario_sets(cfg.env)
    scenarios = list(factory.with_penetrations(train, cfg.env.penetration))
    init_ray(None)
    envs = _sides(args, scenarios)
    glosa = GLOSAExpert(envs["local"].layout)
    active = envs["local"].layout.index("active")
    obs = {name: env.reset() for name, env in envs.items()}
    for name, env in envs.items():
        for _ in range(args.skip):
            obs[name], _, _, _ = env.step(glosa.act(obs[name]))
    rates: dict[str, list[tuple[float, float, float]]] = {name: [] for name in envs}
    identical = True
    try:
        for _ in range(args.reps):
            wall = dict.fromkeys(envs, 0.0)
            decisions = dict.fromkeys(envs, 0.0)
            done = 0
            while done < args.steps:
                n = min(args.chunk, args.steps - done)
                chunk_obs = {}
                for name, env in envs.items():
                    o = obs[name]
                    start = time.perf_counter()
                    for _ in range(n):
                        o, _, _, _ = env.step(glosa.act(o))
                        decisions[name] += float((o[:, active] > 0.5).sum())
                    wall[name] += time.perf_counter() - start
                    obs[name] = chunk_obs[name] = o
                identical &= bool(np.array_equal(chunk_obs["local"], chunk_obs["ray"]))
                done += n
            for name in envs:
                rates[name].append(
                    (args.steps / wall[name], decisions[name] / wall[name], 1e3 * wall[name] / args.steps)
                )
    finally:
        for env in envs.values():
            env.close()
        ray.shutdown()
    packed, unpacked, avs = _wire_bytes(args, scenarios)
    ratios = [r[0] / loc[0] for r, loc in zip(rates["ray"], rates["local"])]
    lines = [
        "# Local worker processes vs Ray actors",
        "",
        f"{platform.node()} ({os.cpu_count()} cores), {time.strftime('%Y-%m-%d')}; {args.n_sims} simulations × "
        f"{args.slots} slots, {len(scenarios)} Salt Lake City training tasks, GLOSA actions, {args.reps} interleaved "
        f"repetitions of {args.steps} steps (chunks of {args.chunk}) after {args.skip} steps of filling. "
        f"Observations identical on both sides: {identical}.",
        "",
        "| side | env steps/s | AV decisions/s | ms per step (all simulations) |",
        "|---|---|---|---|",
    ]
    for name in envs:
        med = [statistics.median(r[i] for r in rates[name]) for i in range(3)]
        lines.append(f"| {name} | {med[0]:.1f} | {med[1]:.0f} | {med[2]:.2f} |")
    med_ratio = statistics.median(ratios)
    lines += [
        "",
        f"**ray / local steps per second: {med_ratio:.2f}** (median; range {min(ratios):.2f}–{max(ratios):.2f}). "
        "Extra time per step with Ray: "
        f"{statistics.median(r[2] - loc[2] for r, loc in zip(rates['ray'], rates['local'])):.2f} ms.",
        "",
        f"Bytes pickled per step reply of one simulation ({args.slots} slots, {avs:.1f} AVs on average): "
        f"**{packed:.0f} B** packed (occupied rows only, empty slots' infos as bits) against {unpacked:.0f} B "
        f"unpacked (the full observation array and one info dict per slot) — {unpacked / packed:.1f}× fewer.",
        "",
    ]
    report = "\n".join(lines)
    print(report)
    if args.write:
        Path(args.write).parent.mkdir(parents=True, exist_ok=True)
        Path(args.write).write_text(report)


if __name__ == "__main__":
    main()
