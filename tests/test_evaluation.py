"""Evaluation tasks: determinism, local worker pool and the Ray backend give bit-identical rows."""

from __future__ import annotations

import math

import pytest

from mrmel_sb3.ecodriving.scenarios import ScenarioSet
from mrmel_sb3.experiments.evaluation import EvalTask, make_tasks, run_tasks


@pytest.fixture(scope="module")
def tasks(tmp_path_factory: pytest.TempPathFactory) -> list[EvalTask]:
    scenarios = ScenarioSet.from_profile("salt-lake-city", 2, seed=3, length_scale=0.3)
    glosa = make_tasks(scenarios, method="glosa", city="slc", controller="glosa", penetrations=[0.3, 1.0],
                       seeds=[0, 1], horizon=90.0, warmup=25.0)  # fmt: skip
    base = make_tasks(scenarios, method="idm", city="slc", controller="baseline", penetrations=[0.3, 1.0],
                      seeds=[0, 1], horizon=90.0, warmup=25.0)  # fmt: skip
    return glosa + base


def test_task_product_and_baseline_once(tasks: list[EvalTask]) -> None:
    glosa = [t for t in tasks if t.controller == "glosa"]
    base = [t for t in tasks if t.controller == "baseline"]
    assert len(glosa) == 2 * 2 * 2 and len(base) == 2 * 2  # the baseline runs once per scenario and seed
    assert {t.penetration for t in base} == {0.0}


def test_local_workers_agree_and_rows_are_complete(
    tasks: list[EvalTask], monkeypatch: pytest.MonkeyPatch, tmp_path
) -> None:
    monkeypatch.setenv("MRMEL_SB3_CACHE", str(tmp_path))
    one = run_tasks(tasks, workers=1, progress=False)
    two = run_tasks(tasks, workers=2, progress=False)
    assert one == two  # deterministic, whatever the number of workers
    assert all(r["vehicles"] > 0 for r in one)
    assert all(r["throughput"] == 0 or math.isfinite(r["co2_per_vehicle"]) for r in one)
    base = {(r["scenario"], r["seed"]): r for r in one if r["method"] == "idm"}
    assert all(r["penetration"] == 0.0 for r in base.values())


def test_ray_backend_is_bit_identical_to_local(
    tasks: list[EvalTask], monkeypatch: pytest.MonkeyPatch, tmp_path
) -> None:
    pytest.importorskip("ray")
    monkeypatch.setenv("MRMEL_SB3_CACHE", str(tmp_path))
    subset = tasks[:3]
    local = run_tasks(subset, workers=2, progress=False)
    remote = run_tasks(subset, backend="ray", progress=False)  # a local Ray instance on 127.0.0.1
    assert remote == local


def test_bad_backend_and_workers(tasks: list[EvalTask]) -> None:
    with pytest.raises(ValueError, match="backend='spark' is invalid"):
        run_tasks(tasks[:1], backend="spark")
    with pytest.raises(ValueError, match="workers=0 is invalid"):
        run_tasks(tasks[:1], workers=0)
    with pytest.raises(ValueError, match="controller='pid' is invalid"):
        EvalTask("m", "c", 0, {}, 0.3, 0, 90.0, 25.0, "pid")
