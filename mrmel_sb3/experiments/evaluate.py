"""Evaluate a trained run or a built-in controller on a config's scenarios into a per-scenario CSV.

What is evaluated (``what``) is a run folder or model ``.zip`` (the model drives the AVs), a fixed
controller (``idm``: the all-human baseline; ``glosa``; ``sumo``: AVs
left to SUMO) or ``expert:<name>``, one built-in expert driving every AV. The episodes are the
:class:`~mrmel_sb3.experiments.evaluation.EvalTask` of :mod:`~mrmel_sb3.experiments.evaluation`; this
module resolves ``what`` and the config into them.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

from mrmel_sb3.experiments import factory
from mrmel_sb3.experiments.config import EXPERT_NAMES, EnvSection, ExperimentConfig, load_config
from mrmel_sb3.experiments.evaluation import make_tasks, model_tasks, run_tasks, write_rows
from mrmel_sb3.experiments.runs import RunPaths, default_configs_dir, model_and_config

#: ``expert:<name>``: one built-in expert drives every AV
EXPERT_PREFIX = "expert:"
#: The fixed controllers, each with a packaged config of the same name.
FIXED_CONTROLLERS = ("idm", "glosa", "sumo")
SPLITS = ("test", "train", "all")


def fixed_expert(command: str, what: str, config: str | Path | None = None) -> tuple[str, ExperimentConfig]:
    """The expert of ``expert:<name>`` and the config whose tasks it drives.

    :param command: the CLI command, for the message
    :param what: ``expert:<name>``
    :param config: a config (``None``: the recipe's, the tasks, slots and horizon of the learned configs)
    :raises ValueError: an unknown expert
    """
    name = what[len(EXPERT_PREFIX) :]
    if name not in EXPERT_NAMES:
        raise ValueError(
            f"{command} {what!r}: expert {name!r} is unknown; allowed: expert:<one of {list(EXPERT_NAMES)}>"
        )
    return name, load_config(config if config else default_configs_dir() / "mrmel.yaml")


def fixed_controller_config(name: str, config: str | Path | None = None) -> ExperimentConfig:
    """The config of a fixed controller: ``config``, or the controller's packaged one.

    The packaged configs of the fixed controllers have the tasks, slots and horizon of the packaged
    configs of the learned methods, so their rows compare.

    :param name: ``idm``, ``glosa`` or ``sumo``
    :param config: a config file (``None``: the packaged ``<name>.yaml``)
    """
    return load_config(config if config else default_configs_dir() / f"{name}.yaml")


def env_with_source(env_cfg: EnvSection, profile: str | None = None, dataset: str | None = None) -> EnvSection:
    """The env section with another scenario source (validated); unchanged without one.

    :param env_cfg: the config's env section
    :param profile: a built-in scenario profile
    :param dataset: an IntersectionZoo city or intersection folder (wins over ``profile``)
    """
    if not (profile or dataset):
        return env_cfg
    env_cfg = replace(env_cfg, dataset=dataset, profile=None if dataset else profile)
    env_cfg.validate("env")
    return env_cfg


def evaluate(
    what: str,
    out: str | Path,
    *,
    config: str | Path | None = None,
    profile: str | None = None,
    dataset: str | None = None,
    split: str = "test",
    n_scenarios: int | None = None,
    penetrations: Sequence[float] | None = None,
    seeds: Sequence[int] | None = None,
    horizon: float | None = None,
    method: str | None = None,
    emission_model: str | None = None,
    residual_scale: float = 1.0,
    workers: int = 1,
    backend: str = "local",
    ray_address: str | None = None,
) -> Path:
    """Scenario × penetration × seed episodes of a model or a controller into a per-scenario CSV.

    Rows of a model carry its config's ``train.seed`` as ``model_seed``, so rows of independently
    trained models of one method pool into one cell of :func:`~mrmel_sb3.experiments.compare.compare`.

    :param what: a run folder / model ``.zip``, ``idm``, ``glosa``, ``sumo`` or ``expert:<name>``
    :param out: CSV to write
    :param config: the model's training config (default: its run folder's), or a controller's config
        (default: the packaged one)
    :param profile: a built-in scenario profile instead of the config's scenarios
    :param dataset: an IntersectionZoo city or folder instead of the config's scenarios
    :param split: ``test`` (the config's held-out split, ``env.eval_split``), ``train`` or ``all``
    :param n_scenarios: only the first scenarios of the split
    :param penetrations: AV penetrations (default: the config's ``evaluate.penetration``)
    :param seeds: simulation seeds (default: the config's ``evaluate.seeds``)
    :param horizon: episode length in s (default: the config's)
    :param method: method name of the rows (default: the config's, or the controller's)
    :param emission_model: CO2 model (default: the config's)
    :param residual_scale: factor on a trained model's residual (0: its chosen experts alone, an ablation)
    :param workers: local worker processes
    :param backend: ``local`` or ``ray``
    :param ray_address: Ray cluster address (``None``: a local instance)
    :return: the CSV written
    :raises ValueError: an invalid argument, before any episode runs
    """
    experts: tuple[str, ...]
    is_expert = str(what).startswith(EXPERT_PREFIX)
    fixed = what in FIXED_CONTROLLERS or is_expert
    if fixed and residual_scale != 1.0:
        raise ValueError(
            f"--residual-scale={residual_scale} is invalid for {what!r}: it has no residual; "
            "use it with a trained model"
        )
    if split not in SPLITS:
        raise ValueError(f"split={split!r} is invalid; allowed: {list(SPLITS)}")
    model_path: str | None = None
    model_seed = 0
    if is_expert:
        name, cfg = fixed_expert("evaluate", what, config)
        experts, controller = (name,), "expert"
        method = method or f"{name}_expert"
    elif what in FIXED_CONTROLLERS:
        cfg = fixed_controller_config(what, config)
        experts = ()
        # The table's IDM row is the baseline: everyone a human SUMO-IDM driver (penetration 0); "sumo" is the
        # reference of AVs with the AV vehicle type left to SUMO.
        controller = "baseline" if what == "idm" else what
        method = method or what
    else:
        model, cfg = model_and_config(what, config)
        model_path, experts, controller = str(model), (), "model"  # model_tasks takes the experts from cfg
        model_seed = cfg.train.seed  # rows of independently trained models pool into one cell of compare
        method = method or cfg.method
    env_cfg = env_with_source(cfg.env, profile, dataset)
    train_set, test_set, city = factory.scenario_sets(env_cfg)
    scenarios = {"test": test_set, "train": train_set, "all": [*train_set, *test_set]}[split]
    if n_scenarios is not None:
        if n_scenarios < 1:
            raise ValueError(f"--n-scenarios={n_scenarios} is invalid; must be >= 1")
        scenarios = list(scenarios)[:n_scenarios]
    seeds = list(seeds) if seeds is not None else cfg.evaluate.seeds
    pens = list(penetrations) if penetrations is not None else cfg.evaluate.penetration
    for p in pens:
        if not 0.0 <= p <= 1.0:
            raise ValueError(f"--penetration={p} is invalid; must be in [0, 1]")
    common: dict[str, Any] = dict(city=city, seeds=seeds, horizon=horizon if horizon is not None else env_cfg.horizon,
                  warmup=env_cfg.warmup, n_slots=env_cfg.slots_per_sim,
                  scenario_source=factory.scenario_source(env_cfg),
                  emission_model=emission_model or env_cfg.emission_model, model_seed=model_seed,
                  residual_scale=residual_scale)  # fmt: skip
    if model_path is not None:
        tasks = model_tasks(cfg, scenarios, model_path, pens, method=method, **common)
    else:
        tasks = make_tasks(scenarios, method=method, controller=controller, penetrations=pens, experts=experts,
                           **common)  # fmt: skip
    rows = run_tasks(tasks, backend=backend, workers=workers, ray_address=ray_address)
    return write_rows(rows, out)


def evaluate_method(cfg: ExperimentConfig, run_dir: Path | None, out_csv: Path, workers: int) -> Path:
    """Evaluate one method of a reproduction on its config's held-out scenarios (the baseline for ``idm``).

    The rows' ``model_seed`` is the config's ``train.seed``, so rows of independently trained models of
    one method pool into one table cell whose CI spans them.

    :param cfg: the method's config
    :param run_dir: its run folder (``None`` for a fixed controller)
    :param out_csv: CSV to write
    :param workers: local worker processes
    :return: the CSV written
    """
    _, test_set, city = factory.scenario_sets(cfg.env)
    common: dict[str, Any] = dict(city=city, seeds=cfg.evaluate.seeds, horizon=cfg.env.horizon,
                  warmup=cfg.env.warmup, n_slots=cfg.env.slots_per_sim,
                  scenario_source=factory.scenario_source(cfg.env), emission_model=cfg.env.emission_model,
                  model_seed=cfg.train.seed if cfg.trains else 0)  # fmt: skip
    pens = cfg.evaluate.penetration
    if cfg.trains:
        if run_dir is None:
            raise ValueError(f"{cfg.method!r} is a learned method: evaluating it needs its run folder")
        tasks = model_tasks(cfg, test_set, str(RunPaths(run_dir).model), pens, **common)
    else:
        controller = "baseline" if cfg.controller == "idm" else str(cfg.controller)
        tasks = make_tasks(test_set, method=cfg.method, controller=controller, penetrations=pens, **common)
    return write_rows(run_tasks(tasks, workers=workers), out_csv)
