"""Features of one eco-driving task at one penetration, on a real task of the packaged dataset."""

from __future__ import annotations

import pytest

from mrmel_sb3.ecodriving.scenarios import ScenarioSet
from research.task_features import TASK_FEATURES, task_features


@pytest.fixture(scope="module")
def tasks() -> ScenarioSet:
    return ScenarioSet.from_intersectionzoo("salt-lake-city")


def test_task_features_of_a_real_task(tasks: ScenarioSet) -> None:
    ctx = tasks[0]
    a = ctx.inflow_approaches[0]
    f = dict(zip(TASK_FEATURES, task_features(ctx, 0.3), strict=True))
    assert f["penetration"] == 0.3 and f["lanes"] == a.lanes and f["speed_limit"] == pytest.approx(a.speed_limit)
    assert f["cycle"] == pytest.approx(ctx.signal.cycle / 100) and 0 < f["green_share"] <= 1
    assert f["saturation"] == pytest.approx(min(a.demand / (1800 * f["green_share"]), 5.0))
    static = TASK_FEATURES[1 : 1 + (len(TASK_FEATURES) - 1) // 2]
    assert len(TASK_FEATURES) == 1 + 2 * len(static)
    for name in static:  # each static feature has its penetration interaction
        assert f[f"penetration*{name}"] == pytest.approx(0.3 * f[name])
    assert task_features(ctx.replace(penetration=1.0))[0] == 1.0  # default: the context's own penetration
    with pytest.raises(ValueError, match=r"penetration=1\.5 is invalid"):
        task_features(ctx, 1.5)
