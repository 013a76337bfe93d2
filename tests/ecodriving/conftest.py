"""Shared fixtures of the eco-driving tests: a tiny scenario context and its built SUMO files."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import pytest

from mrmel_sb3.ecodriving.context import ApproachContext, ScenarioContext, VehicleMixEntry, make_context


def make_tiny_context(name: str = "tiny", penetration: float = 0.5) -> ScenarioContext:
    """A small 4-approach intersection that simulates in well under a second per 100 s.

    Approaches 100-150 m, 1-2 lanes, 13.4 m/s, small grades, 200-400 veh/h/lane, 2-phase 40 s cycle.

    :param name: scenario name
    :param penetration: AV penetration rate
    """
    approaches = (
        ApproachContext("A", lanes=2, length=150.0, speed_limit=13.4, grade=0.02, demand=400.0),
        ApproachContext("B", lanes=1, length=100.0, speed_limit=11.2, grade=0.0, demand=300.0),
        ApproachContext("C", lanes=2, length=150.0, speed_limit=13.4, grade=-0.01, demand=400.0),
        ApproachContext("D", lanes=1, length=100.0, speed_limit=11.2, grade=0.0, demand=200.0),
    )
    return make_context(
        name,
        approaches,
        cycle=40.0,
        n_green_phases=2,
        offset=0.0,
        penetration=penetration,
        temperature=20.0,
        humidity=50.0,
        vehicle_mix=(VehicleMixEntry("passenger", "gasoline", 5, 0.8), VehicleMixEntry("passenger", "diesel", 12, 0.2)),
        electric_share=0.1,
    )


@pytest.fixture(scope="session")
def tiny_context_factory() -> Callable[..., ScenarioContext]:
    """:func:`make_tiny_context` itself, for tests that need variants (``factory(name, penetration)``)."""
    return make_tiny_context


@pytest.fixture(scope="session")
def tiny_context() -> ScenarioContext:
    """A small validated :class:`ScenarioContext` (see :func:`make_tiny_context`)."""
    return make_tiny_context()


@pytest.fixture(scope="session")
def scenario_cache(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A cache directory shared by the test run's builds (keeps ``~/.cache`` clean)."""
    return tmp_path_factory.mktemp("mrmel-sb3-cache")


@pytest.fixture(scope="session")
def tiny_built_scenario(tiny_context: ScenarioContext, scenario_cache: Path):
    """:class:`~mrmel_sb3.ecodriving.builder.BuiltScenario` of :func:`tiny_context`, seed 0, horizon 300 s."""
    pytest.importorskip("sumo")
    from mrmel_sb3.ecodriving.builder import build_scenario

    return build_scenario(tiny_context, seed=0, horizon=300.0, cache_dir=scenario_cache)
