"""Per-episode evaluation metrics of one simulation (:mod:`~mrmel_sb3.ecodriving.rollout` runs an episode).

Only *completed* vehicles count, as IntersectionZoo counts them: vehicles that left the network before the
episode ended and were never in the control region (approach, junction, exit) during the warm-up and the
step after it (IntersectionZoo's reset runs 50 + 1 uncontrolled steps; a vehicle still on a feeder then
counts). For them:

- ``co2_per_vehicle``: mean over vehicles of the CO2 (g) emitted on the approach (the edges from the
  ghost junction to the stop line, ``X2TL`` and ``X2TL_intern``), the paper's emission metric (with the
  default NeuralMOVES model and IntersectionZoo's fleet, its ``regular_approach_vehicle_emission``);
- ``control_time``: mean time in the control region (s); ``stopped_time``: mean time there below 1 m/s
  (IntersectionZoo's ``stopping_time``);
- ``co2_total_per_vehicle``: the same over the whole trip;
- ``throughput``: number of completed vehicles;
- ``travel_time``: mean time from departure to arrival (s);
- ``stops_per_vehicle``: mean number of stops (speed falling below 0.1 m/s, counted again only after
  the vehicle exceeded 1 m/s).

Counts over the whole episode: ``teleports``, ``collisions`` (each collision once; SUMO's
``getCollidingVehiclesNumber`` counts both vehicles, kept as ``colliding_vehicles``), SUMO readings replaced
because they were sentinel values (``sentinel_readings``, a fault of the step), AVs that had a slot
(``n_av_controlled``), AVs that were in the control region without a free slot at some step
(``n_av_uncontrolled``) and the share of AV-steps in the control region that SUMO drove for lack of a slot
(``uncontrolled_av_share``, 0 when every AV was controlled).

The baseline of a scenario is the same scenario and seed with everyone human:
:func:`run_controller(context, None, seed, penetration=0.0) <mrmel_sb3.ecodriving.rollout.run_controller>`.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

#: Stop detection with hysteresis (m/s).
STOP_ENTER_SPEED = 0.1
STOP_LEAVE_SPEED = 1.0
#: IntersectionZoo's stopped time counts the steps in the control region below this speed (m/s).
SLOW_SPEED = 1.0


@dataclass(eq=False)
class EpisodeMetrics:
    """Metrics of one sim episode (see the module docstring).

    :param scenario: scenario name
    :param seed: episode seed (demand and SUMO)
    :param horizon: configured horizon (s)
    :param warmup: warm-up (s)
    :param end_time: simulation time at the end (s)
    :param gridlock: whether the episode ended early in a gridlock
    :param throughput: completed vehicles
    :param co2_per_vehicle: mean approach CO2 per completed vehicle (g)
    :param co2_total_per_vehicle: mean trip CO2 per completed vehicle (g)
    :param travel_time: mean travel time of completed vehicles (s)
    :param stops_per_vehicle: mean stops per completed vehicle
    :param n_departed: vehicles that departed after the warm-up
    :param n_av_controlled: AVs that were given a slot
    :param n_av_uncontrolled: AVs left to SUMO's driver for lack of a slot
    :param teleports: SUMO teleports
    :param collisions: SUMO collisions
    :param guard_skips: actions skipped by the lane-change guard
    :param colliding_vehicles: vehicles involved in collisions (two per collision)
    :param sentinel_readings: SUMO readings replaced because they were sentinel values
    :param av_steps_controlled: AV-steps in the control region with a slot
    :param av_steps_uncontrolled: AV-steps in the control region without one (SUMO drove)
    :param control_time: mean time of a completed vehicle in the control region (s)
    :param stopped_time: mean time of a completed vehicle in the control region below 1 m/s (s)
    """

    scenario: str
    seed: int
    horizon: float
    warmup: float
    end_time: float
    gridlock: bool
    throughput: int
    co2_per_vehicle: float
    co2_total_per_vehicle: float
    travel_time: float
    stops_per_vehicle: float
    n_departed: int
    n_av_controlled: int
    n_av_uncontrolled: int
    teleports: int
    collisions: int
    guard_skips: int = 0
    colliding_vehicles: int = 0
    sentinel_readings: int = 0
    av_steps_controlled: int = 0
    av_steps_uncontrolled: int = 0
    control_time: float = math.nan
    stopped_time: float = math.nan

    @property
    def uncontrolled_av_share(self) -> float:
        """Share of the AV-steps in the control region that SUMO drove for lack of a free slot."""
        total = self.av_steps_controlled + self.av_steps_uncontrolled
        return self.av_steps_uncontrolled / total if total else 0.0

    def to_dict(self) -> dict[str, Any]:
        """Plain dict (JSON-able), with :attr:`uncontrolled_av_share`."""
        return {**asdict(self), "uncontrolled_av_share": self.uncontrolled_av_share}

    @property
    def mean_travel_time(self) -> float:
        """Alias of :attr:`travel_time` (s)."""
        return self.travel_time

    @property
    def vehicles(self) -> int:
        """Vehicles that departed after the warm-up (alias of :attr:`n_departed`)."""
        return self.n_departed

    def __eq__(self, other: object) -> bool:
        # NaN (no completed vehicle) equals NaN here, so that identical runs compare equal
        if not isinstance(other, EpisodeMetrics):
            return NotImplemented
        a, b = self.to_dict(), other.to_dict()
        return a.keys() == b.keys() and all(
            a[k] == b[k]
            or (isinstance(a[k], float) and isinstance(b[k], float) and math.isnan(a[k]) and math.isnan(b[k]))
            for k in a
        )

    __hash__ = None  # type: ignore[assignment]  # mutable


@dataclass(frozen=True)
class StepProgress:
    """What one simulation step adds to the rolling traffic metrics of a training run.

    Vehicles that completed their trip in the step (those :class:`EpisodeMetrics` counts) and the AV-steps
    in the control region since the last report, so that ``sim/*`` and ``env/uncontrolled_av_share`` reach
    TensorBoard within minutes rather than after a whole simulated episode
    (:class:`~mrmel_sb3.ecodriving.callbacks.SimMetricsCallback`).

    :param co2_per_vehicle: approach CO2 of each completed vehicle (g)
    :param travel_time: its travel time (s)
    :param stops_per_vehicle: its stops
    :param av_steps_controlled: AV-steps in the control region with a slot, since the last report
    :param av_steps_uncontrolled: AV-steps there without one (SUMO drove), since the last report
    """

    co2_per_vehicle: tuple[float, ...] = ()
    travel_time: tuple[float, ...] = ()
    stops_per_vehicle: tuple[float, ...] = ()
    av_steps_controlled: int = 0
    av_steps_uncontrolled: int = 0


class MetricsRecorder:
    """Accumulates per-vehicle quantities during an episode (vectorised over vehicle rows).

    :param scenario: scenario name
    :param seed: episode seed
    :param horizon: horizon (s)
    :param warmup: warm-up (s)
    :param step_length: step (s)
    :param by_region: IntersectionZoo's vehicle set: exclude the vehicles in the control region at a warm-up
        step (given to :meth:`on_step`), not all the vehicles that departed during the warm-up
    """

    # per-row arrays, created (and grown) by ``_grow``
    depart: np.ndarray
    arrive: np.ndarray
    warm: np.ndarray
    co2_approach: np.ndarray
    co2_total: np.ndarray
    stops: np.ndarray
    stopped: np.ndarray
    region_steps: np.ndarray
    slow_steps: np.ndarray

    def __init__(
        self, scenario: str, seed: int, horizon: float, warmup: float, step_length: float, by_region: bool = False
    ) -> None:
        self.by_region = bool(by_region)
        self.scenario = scenario
        self.seed = int(seed)
        self.horizon = float(horizon)
        self.warmup = float(warmup)
        self.step_length = float(step_length)
        self.collisions = 0
        self.teleports = 0
        self.n_av_controlled = 0
        self.n_av_uncontrolled = 0
        self.guard_skips = 0
        self.colliding_vehicles = 0
        self.sentinel_readings = 0
        self.av_steps_controlled = 0
        self.av_steps_uncontrolled = 0
        self.warmup_end = 0.0
        self.completed_rows: list[int] = []  # vehicles counted by finish() that arrived since pop_completed()
        self._cap = 0
        self._grow(1024)

    def _grow(self, need: int) -> None:
        if need <= self._cap:
            return
        cap = max(need, 2 * self._cap)

        def grow(name: str, fill: Any, dtype: Any) -> None:
            out = np.full(cap, fill, dtype=dtype)
            old = getattr(self, name, None)
            if old is not None:
                out[: len(old)] = old
            setattr(self, name, out)

        grow("depart", np.nan, np.float64)
        grow("arrive", np.nan, np.float64)
        grow("warm", True, bool)
        grow("co2_approach", 0.0, np.float64)
        grow("co2_total", 0.0, np.float64)
        grow("stops", 0, np.int64)
        grow("stopped", False, bool)
        grow("region_steps", 0, np.int64)
        grow("slow_steps", 0, np.int64)
        self._cap = cap

    def on_departed(self, row: int, time: float, warm: bool, is_av: bool) -> None:
        """Register a departure.

        :param row: vehicle row
        :param time: simulation time (s)
        :param warm: departed during the warm-up (excluded unless the recorder counts ``by_region``: then only
            a vehicle in the control region at a warm-up step is)
        :param is_av: vehicle is an AV
        """
        self._grow(row + 1)
        self.depart[row] = time
        self.warm[row] = warm and not self.by_region
        # a vehicle departs at 5 m/s: not stopped
        self.stopped[row] = False

    def on_arrived(self, row: int, time: float) -> None:
        """Register an arrival.

        :param row: vehicle row
        :param time: simulation time (s)
        """
        self.arrive[row] = time
        if not self.warm[row] and not math.isnan(self.depart[row]):  # the vehicles finish() counts
            self.completed_rows.append(row)

    def pop_completed(self) -> tuple[tuple[float, ...], tuple[float, ...], tuple[float, ...]]:
        """Approach CO2 (g), travel time (s) and stops of the vehicles completed since the last call."""
        rows = np.asarray(self.completed_rows, dtype=np.int64)
        self.completed_rows = []
        return (
            tuple(self.co2_approach[rows].tolist()),
            tuple((self.arrive[rows] - self.depart[rows]).tolist()),
            tuple(self.stops[rows].astype(np.float64).tolist()),
        )

    def on_step(
        self,
        rows: np.ndarray,
        speed: np.ndarray,
        emission_g: np.ndarray,
        on_approach: np.ndarray,
        warm: bool,
        in_region: np.ndarray | None = None,
    ) -> None:
        """Accumulate one step of every vehicle in the network.

        :param rows: vehicle rows
        :param speed: speeds (m/s)
        :param emission_g: CO2 of the step (g)
        :param on_approach: vehicle is on the approach
        :param warm: the step belongs to the warm-up (IntersectionZoo's: its 50 + 1 uncontrolled steps)
        :param in_region: vehicle is in the control region (time there; with ``by_region`` a vehicle there at a
            warm-up step is excluded)
        """
        if len(rows) == 0:
            return
        if in_region is not None:
            if warm and self.by_region:
                self.warm[rows[in_region]] = True
            self.region_steps[rows] += in_region
            self.slow_steps[rows] += in_region & (speed < SLOW_SPEED)
        self.co2_total[rows] += emission_g
        self.co2_approach[rows] += np.where(on_approach, emission_g, 0.0)
        was = self.stopped[rows]
        now = np.where(was, speed <= STOP_LEAVE_SPEED, speed < STOP_ENTER_SPEED)
        self.stops[rows] += (now & ~was).astype(np.int64)
        self.stopped[rows] = now

    def finish(self, end_time: float, gridlock: bool, final: bool = True) -> EpisodeMetrics:
        """Metrics of the episode so far.

        :param end_time: simulation time (s)
        :param gridlock: ended by a gridlock
        :param final: unused, kept for clarity at call sites
        """
        n = self._cap
        departed = ~np.isnan(self.depart[:n])
        done = departed & ~np.isnan(self.arrive[:n]) & ~self.warm[:n]
        count = int(done.sum())

        def mean(values: np.ndarray) -> float:
            return float(values[done].mean()) if count else math.nan

        return EpisodeMetrics(
            scenario=str(self.scenario),
            seed=self.seed,
            horizon=self.horizon,
            warmup=self.warmup,
            end_time=float(end_time),
            gridlock=bool(gridlock),
            throughput=count,
            co2_per_vehicle=mean(self.co2_approach[:n]),
            co2_total_per_vehicle=mean(self.co2_total[:n]),
            travel_time=mean(self.arrive[:n] - self.depart[:n]),
            stops_per_vehicle=mean(self.stops[:n].astype(np.float64)),
            n_departed=int((departed & ~self.warm[:n]).sum()),
            n_av_controlled=int(self.n_av_controlled),
            n_av_uncontrolled=int(self.n_av_uncontrolled),
            teleports=int(self.teleports),
            collisions=int(self.collisions),
            guard_skips=int(self.guard_skips),
            colliding_vehicles=int(self.colliding_vehicles),
            sentinel_readings=int(self.sentinel_readings),
            av_steps_controlled=int(self.av_steps_controlled),
            av_steps_uncontrolled=int(self.av_steps_uncontrolled),
            control_time=mean(self.region_steps[:n] * self.step_length),
            stopped_time=mean(self.slow_steps[:n] * self.step_length),
        )
