"""``SimMetricsCallback``: the simulations' traffic metrics in TensorBoard, for any training script.

SB3 logs returns and losses; what an eco-driving user watches is the traffic: CO2 and travel time per
vehicle, throughput, stops, collisions, AVs left to SUMO for lack of a slot, sentinel readings and
simulation faults. A simulated episode lasts 1000 s (tens of minutes of training on a laptop), so the
per-vehicle metrics do not wait for it: :class:`~mrmel_sb3.ecodriving.vec_env.EcoDrivingVecEnv` hands
every vehicle that completes its trip to this callback, which logs at the end of every rollout:

==================================  ===================================================================
``sim/co2_per_vehicle``             mean approach CO2 (g) of the last ``vehicle_window`` completed vehicles
``sim/travel_time``                 their mean travel time (s)
``sim/stops_per_vehicle``           their mean number of stops
``sim/completed_vehicles``          vehicles completed since training started (all simulations)
``env/uncontrolled_av_share``       share of the rollout's AV-steps in the control region that SUMO drove
                                    for lack of a free slot (a reached slot cap shows here)
``sim/throughput``                  completed vehicles per simulated episode (mean over the episodes that
                                    ended since the last rollout); also ``sim/collisions``,
                                    ``sim/teleports``, ``sim/sentinel_readings``: counts per episode
``sim/episodes``                    simulated episodes that ended since the last rollout
``env/sentinel_readings``           sentinel readings of those episodes, summed
``env/faults``                      simulation faults since the env started
``env/excluded_scenarios``          scenarios excluded after repeated faults
==================================  ===================================================================

The per-vehicle values come from the first vehicles to complete (within the first minutes of a quick
start); the per-episode ones, whole-episode counts, from the first episode's end. The experiment CLI
uses it; with the Python API::

    model.learn(1_000_000, callback=SimMetricsCallback())

Held-out evaluation during training (benefits against the all-human baseline) is
:class:`mrmel_sb3.experiments.train.HeldOutEvalCallback`.
"""

from __future__ import annotations

import itertools
from typing import Any

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback

__all__ = ["EPISODE_METRICS", "SIM_METRICS", "VEHICLE_METRICS", "SimMetricsCallback"]

#: Per completed vehicle, logged as ``sim/<name>``: means over the rolling window of the latest vehicles.
VEHICLE_METRICS: tuple[str, ...] = ("co2_per_vehicle", "travel_time", "stops_per_vehicle")
#: EpisodeMetrics counts logged as ``sim/<name>``: means over the simulation episodes that ended.
EPISODE_METRICS: tuple[str, ...] = ("throughput", "collisions", "teleports", "sentinel_readings")
#: Every ``sim/<name>`` metric.
SIM_METRICS: tuple[str, ...] = VEHICLE_METRICS + EPISODE_METRICS


class SimMetricsCallback(BaseCallback):
    """Log the simulations' traffic metrics at the end of every rollout (see the module docstring).

    :param window: episode counts: also average at most this many of the most recent episodes when none
        finished in the rollout (the values then repeat instead of disappearing); ``0`` logs them only
        for rollouts in which an episode finished
    :param vehicle_window: per-vehicle metrics: the number of latest completed vehicles averaged
    :param verbose: SB3 verbosity
    """

    def __init__(self, window: int = 0, vehicle_window: int = 200, verbose: int = 0) -> None:
        super().__init__(verbose)
        if window < 0:
            raise ValueError(f"SimMetricsCallback: window={window!r} is invalid; must be >= 0")
        if vehicle_window < 1:
            raise ValueError(f"SimMetricsCallback: vehicle_window={vehicle_window!r} is invalid; must be >= 1")
        self.window = int(window)
        self.vehicle_window = int(vehicle_window)
        self._seen = 0
        self._av_steps = np.zeros(2, dtype=np.int64)

    def _env(self) -> Any:
        env = self.model.get_env()
        raw = getattr(env, "unwrapped", env)
        if not hasattr(raw, "episode_metrics"):
            raise ValueError(
                f"SimMetricsCallback: the training env {type(raw).__name__} has no episode_metrics; "
                "use it with mrmel_sb3.ecodriving.vec_env.EcoDrivingVecEnv (under any VecEnv wrappers)"
            )
        return raw

    def _on_training_start(self) -> None:
        raw = self._env()
        self._seen = len(raw.episode_metrics)
        self._av_steps = np.array(getattr(raw, "av_steps", (0, 0)), dtype=np.int64)

    def _on_step(self) -> bool:
        return True

    def _on_rollout_end(self) -> None:
        raw = self._env()
        vehicles = getattr(raw, "completed_vehicles", ())
        if vehicles:
            start = max(len(vehicles) - self.vehicle_window, 0)
            latest = np.array(list(itertools.islice(vehicles, start, None)), dtype=np.float64)
            for k, name in enumerate(VEHICLE_METRICS):
                finite = latest[np.isfinite(latest[:, k]), k]
                if len(finite):
                    self.logger.record(f"sim/{name}", float(finite.mean()))
            self.logger.record("sim/completed_vehicles", int(raw.completed_count))
        av_steps = np.array(getattr(raw, "av_steps", (0, 0)), dtype=np.int64)
        controlled, uncontrolled = (av_steps - self._av_steps).tolist()
        self._av_steps = av_steps
        if controlled + uncontrolled:
            # every AV in the control region should be driven by the policy: a reached slot cap shows here
            self.logger.record("env/uncontrolled_av_share", uncontrolled / (controlled + uncontrolled))
        done = raw.episode_metrics
        new = done[self._seen :]
        self._seen = len(done)
        if not new and self.window:
            new = done[-self.window :]
        if new:
            for name in EPISODE_METRICS:
                values = [float(getattr(m, name)) for m in new]
                finite_values = [v for v in values if np.isfinite(v)]
                if finite_values:
                    self.logger.record(f"sim/{name}", float(np.mean(finite_values)))
            self.logger.record("env/sentinel_readings", sum(m.sentinel_readings for m in new))
            self.logger.record("sim/episodes", len(new))
        self.logger.record("env/faults", len(getattr(raw, "fault_log", ())))
        self.logger.record("env/excluded_scenarios", len(getattr(raw, "excluded_scenarios", ())))
