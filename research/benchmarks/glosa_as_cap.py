"""GLOSA through SUMO's own driver: its advised speed as the AV's maximum speed (a one-off diagnostic).

Our control path commands each AV's speed for the next step (``slowDown`` to ``v + a·dt``, bounded by
SUMO's safe speed). Here GLOSA's advised speed is instead set as the AV's maximum speed
(``setMaxSpeed``; the speed limit where GLOSA would stop, since SUMO stops at a red light itself), and
SUMO's driver of the AV vType drives below it, with its own car following, junction and lane-change
logic. If every commanded controller paid for the control path, this would show it on GLOSA.

It drives the 32 validation tasks of the configs at 30 % and 100 % AVs, traffic seed 0, and writes the
episodes as an evaluation CSV (the rows of ``--like``, with this driver's outcome), which
``research/benchmarks/pool_headroom.py`` scores against the references::

    python research/benchmarks/glosa_as_cap.py --like results/sweep-validation-32/ref_glosa.csv \\
        --out research/benchmarks/results/control_path/glosa_as_cap.csv
"""

from __future__ import annotations

import argparse
import csv
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

import numpy as np

from mrmel_sb3.ecodriving.experts import GLOSAExpert
from mrmel_sb3.ecodriving.metrics import EpisodeMetrics
from mrmel_sb3.ecodriving.scenarios import ScenarioSet
from mrmel_sb3.ecodriving.simulation import SlotSimulation


class CappedGLOSASimulation(SlotSimulation):
    """A simulation whose controlled AVs get GLOSA's advised speed as their maximum speed, every step."""

    def _apply_actions(self, actions: np.ndarray) -> None:
        occ = self._occ
        if len(occ) == 0:
            return
        obs = self._obs[occ]
        target, must_stop = self.glosa.target_speed(obs)
        cap = np.where(must_stop, self.layout.raw(obs, "speed_limit"), np.maximum(target, 0.5))
        ids = self.vehicles.ids
        for row, value in zip(self.slots.slot_row[occ].tolist(), cap.tolist()):
            self._sumo.vehicle.setMaxSpeed(ids[row], float(value))


def run(item: tuple[str, float]) -> tuple[str, float, EpisodeMetrics]:
    """One 1000 s episode of a validation task at a penetration, traffic seed 0."""
    name, penetration = item
    task = next(t for t in _tasks() if t.name == name)
    sim = CappedGLOSASimulation(
        [task.replace(penetration=penetration)], n_slots=512, horizon=1000.0, seed=0, auto_restart=False
    )
    sim.glosa = GLOSAExpert(sim.layout)
    try:
        sim.reset(episode_seed=0)
        while True:
            _, _, _, infos = sim.step(np.zeros((sim.n_slots, 1)))
            if "sim_episode" in infos[0]:
                return name, penetration, infos[0]["sim_episode"]
    finally:
        sim.close()


def _tasks() -> ScenarioSet:
    full = ScenarioSet.from_intersectionzoo("salt-lake-city", tasks="approach")
    return full.split_by_intersection()["validation"].subsample(32, seed=0)  # the configs' validation tasks


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--like", required=True, help="an evaluation CSV of the same tasks (seed 0 rows are used)")
    parser.add_argument("--out", required=True)
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args()
    with open(args.like, newline="") as fh:
        template = {(r["scenario"], float(r["penetration"])): r for r in csv.DictReader(fh) if r["seed"] == "0"}
    items = [(t.name, p) for p in (0.3, 1.0) for t in _tasks()]
    rows = []
    with ProcessPoolExecutor(args.workers) as pool:
        for name, penetration, m in pool.map(run, items):
            row = dict(template[(name, penetration)])
            row.update(
                method="glosa_as_cap",
                co2_per_vehicle=m.co2_per_vehicle,
                throughput=m.throughput,
                travel_time=m.mean_travel_time,
                stops_per_vehicle=m.stops_per_vehicle,
                vehicles=m.vehicles,
                collisions=m.collisions,
                teleports=m.teleports,
            )
            rows.append(row)
            print(f"{name} {penetration}: {m.co2_per_vehicle:.1f} g, throughput {m.throughput}", flush=True)
    with open(args.out, "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)


if __name__ == "__main__":
    main()
