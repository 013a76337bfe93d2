"""Episode metrics and the one-call evaluation loop (real SUMO)."""

from __future__ import annotations

import math

import numpy as np
import pytest

pytest.importorskip("libsumo")

from mrmel_sb3.ecodriving.metrics import EpisodeMetrics, MetricsRecorder
from mrmel_sb3.ecodriving.observation import ObservationLayout
from mrmel_sb3.ecodriving.rollout import run_controller


@pytest.mark.parametrize("controller", ["idm", "glosa", None])
def test_run_controller_metrics(tiny_context, scenario_cache, controller):
    m = run_controller(tiny_context, controller, seed=4, horizon=150.0, cache_dir=scenario_cache)
    assert isinstance(m, EpisodeMetrics)
    assert m.scenario == tiny_context.name and m.seed == 4 and m.end_time == pytest.approx(150.0)
    assert 0 < m.throughput <= m.n_departed
    # Physical bounds of the tiny intersection: every route is feeder (100 m) + approach (>= 100 m) + exit
    # (>= 100 m); no vehicle is faster than 2x the highest limit (SUMO truncates speedFactor at 2), and a
    # 100 kW passenger-car engine at full load burns about 6.5 g/s of fuel: 20 g/s of CO2 at most.
    min_route, v_max = 300.0, 2 * 13.4
    assert min_route / v_max < m.travel_time < 150.0  # completed within the 150 s horizon
    assert 0 < m.co2_per_vehicle < m.co2_total_per_vehicle < 20.0 * m.travel_time
    assert m.stops_per_vehicle >= 0 and m.teleports >= 0 and m.collisions >= 0
    if controller is None:
        assert m.guard_skips == 0
    assert m.n_av_controlled > 0 and m.n_av_uncontrolled == 0
    assert set(m.to_dict()) >= {"throughput", "co2_per_vehicle", "travel_time", "stops_per_vehicle"}


def test_baseline_has_no_avs(tiny_context, scenario_cache):
    m = run_controller(tiny_context, "glosa", seed=4, horizon=120.0, penetration=0.0, cache_dir=scenario_cache)
    assert m.n_av_controlled == 0 and m.throughput > 0


def test_callable_controller_and_errors(tiny_built_scenario):
    seen = []

    def policy(obs: np.ndarray) -> np.ndarray:
        seen.append(obs.shape)
        return np.full((obs.shape[0], 1), 0.5)

    m = run_controller(tiny_built_scenario, policy, seed=0, horizon=60.0, n_slots=64)
    assert seen and seen[0][0] == 64 and m.end_time == pytest.approx(60.0)
    with pytest.raises(ValueError, match="controller"):
        run_controller(tiny_built_scenario, "mpc", seed=0, horizon=60.0)
    with pytest.raises(ValueError, match="seed"):
        run_controller(tiny_built_scenario, None, seed=-1, horizon=60.0)
    with pytest.raises(ValueError, match="penetration"):
        run_controller(tiny_built_scenario, None, seed=0, horizon=60.0, penetration=0.0)


def test_a_stateful_controller_learns_which_slots_vehicles_left(tiny_built_scenario):
    """``end_episodes`` (a controller with per-slot state) receives every slot whose vehicle left."""
    active = ObservationLayout().index("active")

    class Recorder:
        def __init__(self) -> None:
            self.before: set[int] = set()
            self.announced: set[int] = set()
            self.left = self.missed = 0

        def act(self, obs: np.ndarray) -> np.ndarray:
            now = set(np.flatnonzero(obs[:, active] > 0.5).tolist())
            gone = self.before - now  # had a vehicle at the last step, empty now
            self.left += len(gone)
            self.missed += len(gone - self.announced)
            self.before, self.announced = now, set()
            return np.zeros((obs.shape[0], 1))

        def end_episodes(self, rows: np.ndarray) -> None:
            self.announced |= set(rows.tolist())

    rec = Recorder()
    run_controller(tiny_built_scenario, rec, seed=0, horizon=150.0, n_slots=64)
    assert rec.left > 0 and rec.missed == 0


def test_run_controller_in_subprocess(tiny_context, scenario_cache):
    a = run_controller(tiny_context, "idm", seed=1, horizon=100.0, cache_dir=scenario_cache, in_subprocess=True)
    b = run_controller(tiny_context, "idm", seed=1, horizon=100.0, cache_dir=scenario_cache)
    assert a == b and a.throughput > 0


def test_recorder_counts_only_completed_non_warmup_vehicles():
    rec = MetricsRecorder("x", seed=0, horizon=100.0, warmup=10.0, step_length=0.5)
    rec.on_departed(0, 5.0, warm=True, is_av=False)  # warm-up vehicle: excluded
    rec.on_departed(1, 12.0, warm=False, is_av=True)
    rec.on_departed(2, 13.0, warm=False, is_av=False)  # never arrives: excluded
    speeds = [5.0, 0.05, 0.0, 2.0, 0.05, 3.0]  # two stops (hysteresis: 0.1 in, 1.0 out)
    for v in speeds:
        rec.on_step(
            np.array([0, 1, 2]), np.array([v, v, v]), np.array([1.0, 2.0, 3.0]), np.array([True, False, True]), False
        )
    rec.on_arrived(0, 20.0)
    rec.on_arrived(1, 30.0)
    m = rec.finish(40.0, gridlock=False)
    assert m.throughput == 1 and m.n_departed == 2
    assert m.co2_total_per_vehicle == pytest.approx(12.0) and m.co2_per_vehicle == 0.0
    assert m.travel_time == pytest.approx(18.0) and m.stops_per_vehicle == 2.0
    empty = MetricsRecorder("y", 0, 10.0, 1.0, 0.5).finish(10.0, gridlock=False)
    assert empty.throughput == 0 and math.isnan(empty.co2_per_vehicle)
