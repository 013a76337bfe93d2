"""All-human baseline of a few IntersectionZoo tasks with IntersectionZoo's metric definitions.

The metrics are computed here from the simulation's own state (not from :class:`EpisodeMetrics`), so the
same definitions apply to any version of the builder and the simulation:

- vehicle set: vehicles that left the network and were never in the control region (the approach
  ``X2TL*``, inside ``TL``, the exit ``TL2X``) during the warm-up steps plus one (IntersectionZoo's
  reset runs 50 + 1 steps without control);
- ``throughput``: size of that set;
- ``control_time``: mean time in the control region (s); ``stopped_time``: mean time there below 1 m/s;
- ``co2``: mean CO2 on the approach lanes ``X2TL*`` (g) with the simulation's emission model
  (NeuralMOVES: the vehicles' own types), ``co2_hbefa``: the same with SUMO's emission classes.

Run: ``python tools/baseline_izmetric.py --out results.json`` (tasks 0_A ... 10_B, 1000 s, seeds 0 and 1).
"""

from __future__ import annotations

import argparse
import json
import math
from typing import Any

import numpy as np

from mrmel_sb3.ecodriving.intersectionzoo import load_intersectionzoo
from mrmel_sb3.ecodriving.simulation import SlotSimulation

TASKS = ("0/A", "0/B", "0/D", "1/A", "1/B", "1/D", "10/A", "10/B")


def run(context: Any, seed: int, horizon: float, cache_dir: str | None) -> dict[str, float]:
    """One all-human episode with the metric of the module docstring.

    :param context: task context (penetration 0)
    :param seed: episode seed
    :param horizon: episode length (s)
    :param cache_dir: builder cache
    """
    sim = SlotSimulation(
        [context], n_slots=8, horizon=horizon, seed=seed, emission_model="neuralmoves", cache_dir=cache_dir,
        penetration=0.0, auto_restart=False,
    )  # fmt: skip
    rec: dict[str, Any] = {"warm": set(), "done": set(), "ctl": {}, "stop": {}, "co2": {}, "hb": {}}
    n_warm = round(sim.warmup / sim.step_length) + 1
    original = sim._advance

    def advance(control: bool) -> None:
        original(control)
        state, veh, tables = sim.state, sim.vehicles, sim.tables
        assert state is not None
        rec["done"].update(sim._arrived_rows)
        if len(state) == 0:
            return
        lanes = np.maximum(state.lanes, 0)
        region = tables.lane_controlled[lanes] & (state.lanes >= 0)
        approach = tables.lane_on_approach[lanes] & (state.lanes >= 0)
        rows = state.rows
        if sim._steps <= n_warm:
            rec["warm"].update(rows[region].tolist())
        hb = np.array([sim._sumo.vehicle.getCO2Emission(veh.ids[r]) for r in rows.tolist()]) * sim.step_length / 1e3
        for i, r in enumerate(rows.tolist()):
            if region[i]:
                rec["ctl"][r] = rec["ctl"].get(r, 0) + 1
                if state.speed[i] < 1.0:
                    rec["stop"][r] = rec["stop"].get(r, 0) + 1
            if approach[i]:
                rec["co2"][r] = rec["co2"].get(r, 0.0) + float(sim._emission[i])
                rec["hb"][r] = rec["hb"].get(r, 0.0) + float(hb[i])

    sim._advance = advance  # type: ignore[method-assign]
    try:
        sim.reset(episode_seed=seed)
        while not sim.finished:
            sim.step(None)
    finally:
        sim.close()
    chosen = sorted(rec["done"] - rec["warm"])
    n = len(chosen)

    def mean(table: dict[int, float], scale: float = 1.0) -> float:
        return float(sum(table.get(r, 0) for r in chosen) * scale / n) if n else math.nan

    return {
        "throughput": n,
        "control_time": mean(rec["ctl"], sim.step_length),
        "stopped_time": mean(rec["stop"], sim.step_length),
        "co2": mean(rec["co2"]),
        "co2_hbefa": mean(rec["hb"]),
    }


def main() -> None:
    """Command line."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", required=True)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    parser.add_argument("--horizon", type=float, default=1000.0)
    parser.add_argument("--cache-dir", default=None)
    parser.add_argument("--tasks", nargs="+", default=list(TASKS))
    args = parser.parse_args()
    contexts = {c.name.split("/", 1)[1]: c for c in load_intersectionzoo("salt-lake-city", cache_dir=args.cache_dir)}
    rows = []
    for task in args.tasks:
        # IntersectionZoo's evaluation weather, 68 degF / 46 %
        context = contexts[task].replace(temperature=20.0, humidity=46.0)
        for seed in args.seeds:
            row = {"task": task, "seed": seed, **run(context, seed, args.horizon, args.cache_dir)}
            print(json.dumps(row), flush=True)
            rows.append(row)
    keys = ("throughput", "control_time", "stopped_time", "co2", "co2_hbefa")
    total = {k: float(np.sum([r[k] for r in rows])) for k in keys}
    print("SUM", json.dumps(total), flush=True)
    with open(args.out, "w", encoding="utf-8") as f:
        json.dump({"rows": rows, "sum": total}, f, indent=1)


if __name__ == "__main__":
    main()
