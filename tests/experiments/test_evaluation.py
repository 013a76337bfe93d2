"""Evaluation tasks: determinism, local worker pool and the Ray backend give bit-identical rows."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from mrmel_sb3.ecodriving.scenarios import ScenarioSet
from mrmel_sb3.experiments.evaluation import EvalTask, make_tasks, run_tasks


@pytest.fixture(scope="module")
def tasks(tmp_path_factory: pytest.TempPathFactory) -> list[EvalTask]:
    scenarios = ScenarioSet.from_profile("salt-lake-city", 2, seed=3, length_scale=0.3)
    glosa = make_tasks(
        scenarios,
        method="glosa",
        city="slc",
        controller="glosa",
        penetrations=[0.3, 1.0],
        seeds=[0, 1],
        horizon=90.0,
        warmup=25.0,
    )
    base = make_tasks(
        scenarios,
        method="idm",
        city="slc",
        controller="baseline",
        penetrations=[0.3, 1.0],
        seeds=[0, 1],
        horizon=90.0,
        warmup=25.0,
    )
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
    """Every kind of controller (GLOSA, the human baseline, AVs left to SUMO, a trained MRMEL model) gives
    the same rows on Ray as in the local pool."""
    pytest.importorskip("ray")
    from dataclasses import replace

    from mrmel_sb3.experiments import factory
    from mrmel_sb3.experiments.config import load_config

    monkeypatch.setenv("MRMEL_SB3_CACHE", str(tmp_path))
    config = Path(__file__).resolve().parents[2] / "configs" / "mrmel.yaml"
    cfg = load_config(
        config,
        [
            "env.n_sims=1",
            "env.slots_per_sim=6",
            "env.horizon=60",
            "policy.net_arch=[16]",
            "env.penetration=[1.0]",
            "ppo.batch_size=64",
        ],
    )
    raw = factory.make_env(cfg, ScenarioSet.from_profile("salt-lake-city", 1, seed=3, length_scale=0.3), seed=0)
    try:
        factory.make_model(cfg, factory.wrap_env(cfg, raw), None, seed=0).save(tmp_path / "model.zip")
    finally:
        raw.close()
    glosa = next(t for t in tasks if t.controller == "glosa")
    subset = [
        glosa,
        next(t for t in tasks if t.controller == "baseline"),
        replace(glosa, method="sumo", controller="sumo"),
        replace(
            glosa,
            method="mrmel",
            controller="model",
            model_path=str(tmp_path / "model.zip"),
            experts=tuple(cfg.experts),
        ),
    ]
    local = run_tasks(subset, workers=2, progress=False)
    remote = run_tasks(subset, backend="ray", progress=False)  # a local Ray instance on 127.0.0.1
    assert remote == local
    assert [r["method"] for r in local] == ["glosa", "idm", "sumo", "mrmel"]
    assert local[3]["expert_shares"]  # the model drove (its expert shares are in the row)


def test_ray_tasks_pin_torch_threads_like_local_workers() -> None:
    """A Ray task runs single-threaded torch like a local pool worker, also where the cluster's environment
    sets OMP_NUM_THREADS (here 2, on which torch would use 2 threads unpinned)."""
    ray = pytest.importorskip("ray")
    from tqdm.auto import tqdm

    from mrmel_sb3.experiments.evaluation import _run_ray

    if ray.is_initialized():  # pragma: no cover - another test left Ray running
        ray.shutdown()
    ray.init(
        include_dashboard=False,
        num_cpus=2,
        log_to_driver=False,
        _node_ip_address="127.0.0.1",
        runtime_env={"env_vars": {"OMP_NUM_THREADS": "2"}},
    )
    try:
        unpinned = ray.get(ray.remote(num_cpus=1)(lambda: __import__("torch").get_num_threads()).remote())
        assert unpinned == 2  # the premise: without pinning a task would use the environment's 2 threads
        with tqdm(disable=True) as bar:
            threads = _run_ray([0, 1, 2], None, bar, fn=lambda _task: __import__("torch").get_num_threads())
        assert threads == [1, 1, 1]
    finally:
        ray.shutdown()


def test_bad_backend_and_workers(tasks: list[EvalTask]) -> None:
    with pytest.raises(ValueError, match="backend='spark' is invalid"):
        run_tasks(tasks[:1], backend="spark")
    with pytest.raises(ValueError, match="workers=0 is invalid"):
        run_tasks(tasks[:1], workers=0)
    with pytest.raises(ValueError, match="controller='pid' is invalid"):
        EvalTask("m", "c", 0, {}, 0.3, 0, 90.0, 25.0, "pid")


@pytest.mark.parametrize("gating", ["hard", "soft"])
def test_evaluated_model_drives_as_in_training(gating: str, tmp_path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Evaluation equals training: for the same saved model and the same raw observations, the controller
    that evaluation builds (``make_controller``: ``PPO.load`` + ``make_mixer``) applies exactly the actions
    the training env stack (``factory.wrap_env``) applies (deterministic policy, hard and soft gating; a
    soft-gating model observes the nominal actions)."""
    import numpy as np
    import torch as th

    from mrmel_sb3 import find_mrmel_wrapper
    from mrmel_sb3.experiments import factory
    from mrmel_sb3.experiments.config import load_config
    from mrmel_sb3.experiments.evaluation import make_controller

    monkeypatch.setenv("MRMEL_SB3_CACHE", str(tmp_path / "cache"))
    config = Path(__file__).resolve().parents[2] / "configs" / "mrmel.yaml"
    cfg = load_config(
        config,
        [
            f"gating={gating}",
            "env.n_sims=1",
            "env.slots_per_sim=6",
            "env.horizon=60",
            "policy.net_arch=[16]",
            "env.penetration=[1.0]",
            "ppo.batch_size=64",
        ],
    )
    scenarios = ScenarioSet.from_profile("salt-lake-city", 1, seed=3, length_scale=0.3)
    raw = factory.make_env(cfg, factory.with_penetrations(scenarios, [1.0]), seed=0)
    try:
        env = factory.wrap_env(cfg, raw)
        model = factory.make_model(cfg, env, None, seed=0)
        with th.no_grad():  # a head whose most likely expert and residual vary with the observation
            model.policy.action_net.weight.normal_(0.0, 0.3, generator=th.Generator().manual_seed(0))
        model.save(tmp_path / "model.zip")
        task = EvalTask(
            "m",
            "slc",
            0,
            scenarios[0].to_dict(),
            1.0,
            0,
            60.0,
            25.0,
            "model",
            str(tmp_path / "model.zip"),
            tuple(cfg.experts),
            cfg.gating,
        )
        controller = make_controller(task)
        mixed = find_mrmel_wrapper(env)
        obs = env.reset()
        active = raw.layout.index("active")
        compared = 0
        for _ in range(40):
            raw_obs = mixed.raw_observation.copy()
            actions, _ = model.predict(obs, deterministic=True)
            obs, _, _, _ = env.step(actions)
            np.testing.assert_array_equal(controller(raw_obs), mixed.last_applied_action)
            np.testing.assert_array_equal(controller.last.expert, mixed.last_expert)
            compared += int((raw_obs[:, active] > 0.5).sum())
        assert compared > 0  # AVs were driven, not only empty slots
    finally:
        raw.close()


def test_evaluation_controller_takes_the_tasks_ablation_options(tmp_path, monkeypatch: pytest.MonkeyPatch) -> None:
    """``EvalTask.residual_scale`` (``evaluate --residual-scale``) reaches the controller that evaluation
    builds, and changes what it applies."""
    import numpy as np

    from mrmel_sb3.experiments import factory
    from mrmel_sb3.experiments.config import load_config
    from mrmel_sb3.experiments.evaluation import make_controller

    monkeypatch.setenv("MRMEL_SB3_CACHE", str(tmp_path / "cache"))
    config = Path(__file__).resolve().parents[2] / "configs" / "mrmel.yaml"
    cfg = load_config(
        config,
        [
            "env.n_sims=1",
            "env.slots_per_sim=6",
            "env.horizon=60",
            "policy.net_arch=[16]",
            "env.penetration=[1.0]",
            "ppo.batch_size=64",
        ],
    )
    scenarios = ScenarioSet.from_profile("salt-lake-city", 1, seed=3, length_scale=0.3)
    raw = factory.make_env(cfg, factory.with_penetrations(scenarios, [1.0]), seed=0)
    try:
        env = factory.wrap_env(cfg, raw)
        factory.make_model(cfg, env, None, seed=0).save(tmp_path / "model.zip")
    finally:
        raw.close()

    def controller(**options: float):
        task = EvalTask(
            "m",
            "slc",
            0,
            scenarios[0].to_dict(),
            1.0,
            0,
            60.0,
            25.0,
            "model",
            str(tmp_path / "model.zip"),
            tuple(cfg.experts),
            cfg.gating,
            **options,
        )
        return make_controller(task)

    plain, ablated = controller(), controller(residual_scale=0.0)
    assert (plain.residual_scale, ablated.residual_scale) == (1.0, 0.0)
    obs = np.zeros((6, raw.layout.size), dtype=np.float32)
    obs[:, raw.layout.index("active")] = 1.0
    ablated(obs)
    # residual 0: every row applies its chosen expert's nominal action alone
    np.testing.assert_array_equal(ablated.last.residual, 0.0)
    np.testing.assert_array_equal(ablated.last.applied, ablated.last.nominal)
