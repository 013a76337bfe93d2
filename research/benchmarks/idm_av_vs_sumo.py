"""AVs left to SUMO against the same AVs driven by our ``idm_av`` expert (a one-off diagnostic).

``idm_av`` is IDM with the AV vType's parameters, what SUMO's own driver of that vType computes; it
matches SUMO's IDM on a one-lane follower trace. This drives every sixth of the 32 validation tasks at
100 % AVs, seed 0, six ways: SUMO's own driving, ``idm_av`` through our control path, the same without
the lane-change guard, with a yellow light read as green, with no gap to keep at the stop line (s0 = 0),
and GLOSA; and prints CO2 per vehicle, throughput, travel time and stops per vehicle of each episode.

    python research/benchmarks/idm_av_vs_sumo.py > research/benchmarks/results/idm_av_vs_sumo/validation.txt
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

import numpy as np

from mrmel_sb3.ecodriving.experts import IDMExpert
from mrmel_sb3.ecodriving.rollout import run_controller
from mrmel_sb3.ecodriving.scenarios import ScenarioSet
from mrmel_sb3.registry import make_expert


class YellowAsGreen(IDMExpert):
    """``idm_av`` that drives on at yellow: is its yellow rule (stop if ``d ≥ v²/2b``) the difference?"""

    def acceleration(self, obs: np.ndarray) -> np.ndarray:
        phase = self.layout.slice("phase")
        obs = np.array(obs, dtype=np.float32, copy=True)
        yellow = obs[:, phase.start + 1] > 0.5
        obs[yellow, phase.start] = 1.0  # green
        obs[yellow, phase.start + 1] = 0.0
        return super().acceleration(obs)


def main() -> None:
    full = ScenarioSet.from_intersectionzoo("salt-lake-city", tasks="approach")
    tasks = full.split_by_intersection()["validation"].subsample(32, seed=0)  # the configs' validation tasks
    expert = make_expert("idm_av")
    yellow = YellowAsGreen(name="idm_av_yellow_as_green", **expert.params)
    no_gap = IDMExpert(name="idm_av_s0_0", **{**expert.params, "min_gap": 0.0})
    ways = (
        ("sumo", None, True),
        ("idm_av", expert, True),
        ("idm_av, no lane-change guard", expert, False),
        ("idm_av, yellow as green", yellow, True),
        ("idm_av, s0 = 0", no_gap, True),
        ("glosa", "glosa", True),
    )
    print("| task | driver | CO2 per vehicle (g) | throughput | travel time (s) | stops per vehicle |")
    print("| --- | --- | ---: | ---: | ---: | ---: |")
    for i in range(0, len(tasks), 6):
        for name, controller, guard in ways:
            m = run_controller(
                tasks[i], controller, seed=0, penetration=1.0, in_subprocess=True, lane_change_guard=guard
            )
            print(
                f"| {i} {tasks[i].name} | {name} | {m.co2_per_vehicle:.1f} | {m.throughput} | {m.travel_time:.1f} | "
                f"{m.stops_per_vehicle:.2f} |",
                flush=True,
            )


if __name__ == "__main__":
    main()
