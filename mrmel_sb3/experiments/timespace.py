"""Record the trajectories of one approach for a time–space diagram (the paper's Figure 3).

:class:`TimeSpaceRecorder` is an ``on_step`` hook of :func:`~mrmel_sb3.ecodriving.rollout.run_controller`:
after every step it reads, for the vehicles on the chosen approach, the signed position relative to the
stop line (negative before it), whether the vehicle is an AV, and the approach's signal state.
"""

from __future__ import annotations

from collections import defaultdict
from typing import Any

from mrmel_sb3.ecodriving.rollout import run_controller


class TimeSpaceRecorder:
    """Trajectories of the vehicles entering the stop line of one approach.

    :param approach: approach name (``"A"``..``"D"``); ``None`` picks the approach with the most demand
        among those with inflow (a single-approach task's own approach)
    :param keep_after: metres recorded past the stop line
    """

    def __init__(self, approach: str | None = None, keep_after: float = 100.0) -> None:
        self.approach = approach
        self.keep_after = keep_after
        self.trajectories: dict[str, dict[str, Any]] = defaultdict(lambda: {"t": [], "x": [], "av": False})
        self.signal: list[tuple[float, str]] = []
        self._stop_odometer: dict[str, float] = {}
        self._ready = False

    def _setup(self, sim: Any) -> None:
        context = sim.context
        if self.approach is None:
            # a single-approach task (IntersectionZoo) has inflow on its approach only: the others stay empty
            self.approach = max(context.inflow_approaches, key=lambda a: a.flow).name
        context.approach(self.approach)  # a one-line error for an unknown approach
        edges = tuple(sim.built.approach_edges.get(self.approach, (f"{self.approach}2TL",)))
        self._edges = edges
        self._links = context.signal.link_indices(self.approach, "s") or context.signal.link_indices(self.approach)
        self._ready = True

    def __call__(self, sim: Any) -> None:
        import libsumo as traci  # the simulation of this process

        if not self._ready:
            self._setup(sim)
        t = float(sim.time)
        state = traci.trafficlight.getRedYellowGreenState(sim.tl_id)[self._links[0]].lower()
        self.signal.append((t, "g" if state == "g" else "y" if state == "y" else "r"))
        lengths = {e: traci.lane.getLength(f"{e}_0") for e in self._edges}
        for vid in traci.vehicle.getIDList():
            road = traci.vehicle.getRoadID(vid)
            odometer = traci.vehicle.getDistance(vid)
            if road in self._edges:
                # Distance still to drive to the stop line: rest of this edge plus the edges after it.
                i = self._edges.index(road)
                rest = (
                    lengths[road] - traci.vehicle.getLanePosition(vid) + sum(lengths[e] for e in self._edges[i + 1 :])
                )
                self._stop_odometer[vid] = odometer + rest
                x = -rest
            elif vid in self._stop_odometer:
                x = odometer - self._stop_odometer[vid]
                if x > self.keep_after:
                    continue
            else:
                continue
            traj = self.trajectories[vid]
            if not traj["t"]:
                traj["av"] = traci.vehicle.getTypeID(vid).startswith("av")
            traj["t"].append(t)
            traj["x"].append(x)


def record_time_space(
    context: Any, controller: Any, seed: int, horizon: float, warmup: float = 25.0, approach: str | None = None
) -> tuple[TimeSpaceRecorder, Any]:
    """Run one episode in this process and record one approach's trajectories.

    :param context: scenario context (with its penetration)
    :param controller: what drives the AVs (``None``, ``"idm"``, ``"glosa"``, a policy function)
    :param seed: episode seed
    :param horizon: episode length (s)
    :param warmup: warm-up (s)
    :param approach: approach to record (default: the busiest)
    :return: the recorder and the episode's metrics
    """

    recorder = TimeSpaceRecorder(approach)
    metrics = run_controller(context, controller, seed=seed, horizon=horizon, warmup=warmup, on_step=recorder)
    return recorder, metrics
