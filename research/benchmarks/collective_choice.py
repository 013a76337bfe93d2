"""Is the pool's headroom individual or collective? A share ``q`` of the AVs driven by SUMO, the rest by GLOSA.

The per-task oracle "GLOSA or AVs left to SUMO" is a choice for all AVs of a task at once, while MRMEL's gate
chooses per vehicle. On a task where SUMO beats GLOSA, this hands a random share ``q`` of the AVs (by
vehicle id, for their whole trip) to SUMO's own driver and drives the others with GLOSA, and prints the
approach CO2 per completed vehicle of each group: if a SUMO-driven AV among GLOSA-driven ones does no
better than they do, a per-vehicle choice cannot find what the per-task choice gains::

    python research/benchmarks/collective_choice.py > research/benchmarks/results/collective/validation.md
"""

from __future__ import annotations

import sys
import zlib
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

import numpy as np

from mrmel_sb3.ecodriving.experts import GLOSAExpert
from mrmel_sb3.ecodriving.scenarios import ScenarioSet
from mrmel_sb3.ecodriving.simulation import SLOWDOWN_DURATION, SlotSimulation

#: validation tasks where AVs left to SUMO emit far less than GLOSA-driven ones (pool_headroom), at 100 % AVs
TASKS = ("salt-lake-city/182/D", "salt-lake-city/40/B", "salt-lake-city/235/C")
SHARES = (0.0, 0.25, 0.5, 0.75, 1.0)


class SplitSimulation(SlotSimulation):
    """AVs whose id hashes below ``q`` are left to SUMO for their whole trip; the others are driven by GLOSA."""

    q = 0.0

    def _to_sumo(self, vid: str) -> bool:
        return zlib.crc32(vid.encode()) % 1000 < self.q * 1000

    def _apply_actions(self, actions: np.ndarray) -> None:
        occ = self._occ
        if len(occ) == 0:
            return
        accel = self.glosa.act(self._obs[occ])[:, 0]
        v = self._slot_speed[occ]
        lanes = self._slot_lane[occ]
        limit = np.where(lanes >= 0, self.tables.lane_speed[np.maximum(lanes, 0)], np.inf)
        target = np.clip(v + accel * self.step_length, 0.0, limit)
        ids = self.vehicles.ids
        for row, value in zip(self.slots.slot_row[occ].tolist(), target.tolist()):
            vid = ids[row]
            self.group[row] = 1 if self._to_sumo(vid) else 0
            if self.group[row] == 0:
                self._sumo.vehicle.slowDown(vid, float(value), SLOWDOWN_DURATION)


def run(name: str, q: float) -> tuple[str, float, dict[str, tuple[float, int]]]:
    tasks = ScenarioSet.from_intersectionzoo("salt-lake-city", tasks="approach")
    task = next(t for t in tasks if t.name == name)
    sim = SplitSimulation(
        [task.replace(penetration=1.0)],
        n_slots=512,
        horizon=1000.0,
        seed=0,
        auto_restart=False,
        lane_change_guard=False,
    )
    sim.q, sim.glosa, sim.group = q, GLOSAExpert(sim.layout), {}
    try:
        sim.reset(episode_seed=0)
        while True:
            _, _, _, infos = sim.step(np.zeros((sim.n_slots, 1)))
            if "sim_episode" in infos[0]:
                break
        rec = sim.metrics_recorder
        n = rec._cap
        done = ~np.isnan(rec.depart[:n]) & ~np.isnan(rec.arrive[:n]) & ~rec.warm[:n]
        out = {}
        for label, g in (("GLOSA-driven", 0), ("SUMO-driven", 1)):
            rows = np.array([r for r, k in sim.group.items() if k == g and r < n and done[r]], dtype=np.int64)
            out[label] = (float(rec.co2_approach[rows].mean()) if len(rows) else float("nan"), len(rows))
        out["all"] = (float(rec.co2_approach[:n][done].mean()), int(done.sum()))
        return name, q, out
    finally:
        sim.close()


def main() -> None:
    items = [(name, q) for name in TASKS for q in SHARES]
    print(
        "| task (100 % AVs, seed 0) | share q left to SUMO | CO2 per vehicle, all (g) | GLOSA-driven AVs (g, n) "
        "| SUMO-driven AVs (g, n) |"
    )
    print("| --- | ---: | ---: | ---: | ---: |")
    with ProcessPoolExecutor(2) as pool:
        for name, q, out in pool.map(run, *zip(*items)):
            cells = [f"{out['all'][0]:.1f}"] + [
                f"{out[k][0]:.1f} ({out[k][1]})" for k in ("GLOSA-driven", "SUMO-driven")
            ]
            print(f"| {name} | {q:.2f} | " + " | ".join(cells) + " |", flush=True)


if __name__ == "__main__":
    main()
