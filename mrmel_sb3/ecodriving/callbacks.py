"""``SimMetricsCallback``: the simulations' traffic metrics in TensorBoard, for any training script.

SB3 logs returns and losses; what an eco-driving user watches is the traffic: CO2 and travel time per
vehicle, throughput, stops, collisions, AVs left to SUMO for lack of a slot, sentinel readings and
simulation faults. :class:`~mrmel_sb3.ecodriving.vec_env.EcoDrivingVecEnv` records one
:class:`~mrmel_sb3.ecodriving.metrics.EpisodeMetrics` per finished simulation episode; this callback
logs the mean over the simulation episodes that finished since the last rollout (``sim/...``) and the
running fault counts (``env/...``). The experiment CLI uses it; with the Python API::

    model.learn(1_000_000, callback=SimMetricsCallback())

Held-out evaluation during training (benefits against the all-human baseline) is
:class:`mrmel_sb3.experiments.train.HeldOutEvalCallback`.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback

__all__ = ["SIM_METRICS", "SimMetricsCallback"]

#: EpisodeMetrics fields logged as ``sim/<name>`` (means over the simulation episodes of the window).
SIM_METRICS: tuple[str, ...] = (
    "co2_per_vehicle",
    "travel_time",
    "throughput",
    "stops_per_vehicle",
    "collisions",
    "teleports",
    "sentinel_readings",
)


class SimMetricsCallback(BaseCallback):
    """Log traffic metrics of the finished simulation episodes at the end of every rollout.

    :param window: also average at most this many of the most recent episodes when none finished in
        the rollout (``sim/`` values then repeat the last window instead of disappearing); ``0`` logs
        only rollouts in which an episode finished
    :param verbose: SB3 verbosity
    """

    def __init__(self, window: int = 0, verbose: int = 0) -> None:
        super().__init__(verbose)
        if window < 0:
            raise ValueError(f"SimMetricsCallback: window={window!r} is invalid; must be >= 0")
        self.window = int(window)
        self._seen = 0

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
        self._seen = len(self._env().episode_metrics)

    def _on_step(self) -> bool:
        return True

    def _on_rollout_end(self) -> None:
        raw = self._env()
        done = raw.episode_metrics
        new = done[self._seen :]
        self._seen = len(done)
        if not new and self.window:
            new = done[-self.window :]
        if new:
            for name in SIM_METRICS:
                values = [float(getattr(m, name)) for m in new]
                finite = [v for v in values if np.isfinite(v)]
                if finite:
                    self.logger.record(f"sim/{name}", float(np.mean(finite)))
            controlled = sum(m.av_steps_controlled for m in new)
            uncontrolled = sum(m.av_steps_uncontrolled for m in new)
            if controlled + uncontrolled:
                # every AV in the control region should be driven by the policy: a reached slot cap shows here
                self.logger.record("env/uncontrolled_av_share", uncontrolled / (controlled + uncontrolled))
            self.logger.record("env/sentinel_readings", sum(m.sentinel_readings for m in new))
            self.logger.record("sim/episodes", len(new))
        self.logger.record("env/faults", len(getattr(raw, "fault_log", ())))
        self.logger.record("env/excluded_scenarios", len(getattr(raw, "excluded_scenarios", ())))
