"""Evaluation protocol: scenario × penetration × seed episodes, run locally or on Ray, one CSV row each.

Every episode is an independent, deterministic :class:`EvalTask` (the scenario context, the seed and
the controller fully define it), so the local process pool and the Ray backend produce bit-identical
rows for the same tasks. The baseline (``controller="baseline"``) drives nobody: every vehicle is a
human SUMO-IDM driver (penetration 0), as IntersectionZoo's protocol prescribes. ``controller="sumo"`` is
the reference of AVs left to SUMO: AVs with IntersectionZoo's AV vehicle type and no control, which
separates the vehicle's effect from the controller's.

Every row records the settings that make rows comparable — horizon, warm-up, step length, slots per
simulation, penetration, scenario source and a hash of them (``settings_hash``) — and
:func:`~mrmel_sb3.experiments.compare.compare` refuses to compare rows whose settings differ.
"""

from __future__ import annotations

import csv
import functools
import hashlib
import math
import multiprocessing as mp
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from stable_baselines3 import PPO
from tqdm.auto import tqdm

from mrmel_sb3.ecodriving.context import ScenarioContext
from mrmel_sb3.ecodriving.emissions import EMISSION_MODEL_NAMES
from mrmel_sb3.ecodriving.observation import ObservationLayout
from mrmel_sb3.ecodriving.ray_backend import BACKENDS, init_ray
from mrmel_sb3.ecodriving.rollout import run_controller
from mrmel_sb3.experiments.config import ExperimentConfig
from mrmel_sb3.experiments.factory import make_experts, make_mixer
from mrmel_sb3.mixer import MRMELController

CONTROLLERS = ("baseline", "sumo", "idm", "glosa", "expert", "model")
#: Slots per simulation in evaluation when a config does not say (training and evaluation use the same).
DEFAULT_EVAL_SLOTS = 256
#: Row columns that must be equal for rows to be compared (see :func:`settings_hash`).
SETTINGS_FIELDS = ("horizon", "warmup", "step_length", "n_slots", "scenario_source", "emission_model")
ROW_FIELDS = (
    "method",
    "city",
    "penetration",
    "scenario",
    "scenario_index",
    "seed",
    "model_seed",
    "co2_per_vehicle",
    "throughput",
    "travel_time",
    "stops_per_vehicle",
    "vehicles",
    "teleports",
    "collisions",
    "colliding_vehicles",
    "sentinel_readings",
    "uncontrolled_av_share",
    "latitude",
    "longitude",
    "speed_limit",
    "cycle",
    "demand",
    "expert_shares",
    *SETTINGS_FIELDS,
    "settings_hash",
)


def _setting(value: Any) -> str:
    """A setting as text that is the same whether it came from a task (float) or a CSV (str)."""
    try:
        return f"{float(value):g}"
    except (TypeError, ValueError):
        return str(value)


def settings_hash(row: dict[str, Any]) -> str:
    """Short hash of a row's settings (:data:`SETTINGS_FIELDS`), equal for comparable rows.

    :param row: an evaluation row (or any mapping with those keys)
    """

    text = "|".join(f"{k}={_setting(row.get(k, ''))}" for k in SETTINGS_FIELDS)
    return hashlib.sha256(text.encode()).hexdigest()[:10]


@dataclass(frozen=True)
class EvalTask:
    """One evaluation episode.

    :param method: method name written in the row
    :param city: city / profile name written in the row
    :param scenario_index: position of the scenario in its set
    :param context: the scenario context as a dict (``ScenarioContext.to_dict()``), so tasks pickle cheaply
    :param penetration: AV penetration of the episode (ignored by the baseline, which uses 0)
    :param seed: simulation and demand seed
    :param horizon: episode length (s), warm-up included
    :param warmup: warm-up (s)
    :param controller: ``baseline``, ``sumo`` (AVs left to SUMO), ``idm``, ``glosa``, ``expert`` (the one
        built-in expert of ``experts`` drives every AV, as the pools build it) or ``model``
    :param model_path: saved model (``.zip``) for ``controller="model"``
    :param experts: expert names the model was trained with, in order
    :param gating: gating the model was trained with
    :param n_slots: slots per simulation (the training value: AVs beyond it are left to SUMO and counted)
    :param step_length: SUMO step (s)
    :param scenario_source: where the scenarios come from (dataset or profile name), written in the row
    :param model_seed: training seed of the model (rows of independently trained models differ here)
    :param emission_model: emission model name (``sumo`` or ``neuralmoves``)
    :param residual_scale: factor on the model's residual (``0``: its chosen experts alone, an ablation)
    """

    method: str
    city: str
    scenario_index: int
    context: dict[str, Any]
    penetration: float
    seed: int
    horizon: float
    warmup: float
    controller: str
    model_path: str | None = None
    experts: tuple[str, ...] = ()
    gating: str = "hard"
    n_slots: int = DEFAULT_EVAL_SLOTS
    step_length: float = 0.5
    scenario_source: str = ""
    model_seed: int = 0
    emission_model: str = "neuralmoves"
    residual_scale: float = 1.0

    def __post_init__(self) -> None:
        if self.controller not in CONTROLLERS:
            raise ValueError(f"EvalTask: controller={self.controller!r} is invalid; allowed: {list(CONTROLLERS)}")
        if self.controller == "model" and not self.model_path:
            raise ValueError("EvalTask: controller='model' needs model_path")
        if self.controller == "expert" and len(self.experts) != 1:
            raise ValueError(
                f"EvalTask: controller='expert' needs one expert name in experts, got {list(self.experts)}"
            )
        if self.emission_model not in EMISSION_MODEL_NAMES:
            raise ValueError(
                f"EvalTask: emission_model={self.emission_model!r} is invalid; allowed: {list(EMISSION_MODEL_NAMES)}"
            )
        if not (math.isfinite(self.residual_scale) and self.residual_scale >= 0):
            raise ValueError(f"EvalTask: residual_scale={self.residual_scale!r} is invalid; must be finite and >= 0")
        if self.residual_scale != 1.0 and self.controller != "model":
            raise ValueError(
                f"EvalTask: residual_scale={self.residual_scale!r} needs a trained model; "
                f"controller={self.controller!r} has no residual"
            )


@functools.lru_cache(maxsize=4)
def _load_model(path: str) -> Any:
    # One load per worker process and model, not one per episode.

    return PPO.load(path, device="cpu")


def make_controller(task: EvalTask) -> Callable[[Any], Any] | str | None:
    """The controller ``run_controller`` expects for a task: ``None`` (humans), a name, or a policy function.

    :param task: the evaluation task
    """
    if task.controller in ("baseline", "sumo"):
        return None
    if task.controller in ("idm", "glosa"):
        return task.controller

    if task.controller == "expert":
        return make_experts(task.experts, ObservationLayout())[0]  # an expert that hands over drives as "sumo"

    model = _load_model(str(task.model_path))
    layout = ObservationLayout()
    mixer = make_mixer(task.experts, task.gating, layout)
    return MRMELController(model, mixer, active_index=layout.index("active"), residual_scale=task.residual_scale)


def run_task(task: EvalTask) -> dict[str, Any]:
    """Run one episode and return its CSV row.

    :param task: the evaluation task
    """

    context = ScenarioContext.from_dict(task.context)
    penetration = 0.0 if task.controller == "baseline" else task.penetration
    controller = make_controller(task)
    metrics = run_controller(
        context.replace(penetration=penetration),
        controller,
        seed=task.seed,
        horizon=task.horizon,
        warmup=task.warmup,
        step_length=task.step_length,
        n_slots=task.n_slots,
        emission_model=task.emission_model,
    )
    row = {
        "method": task.method,
        "city": task.city,
        "penetration": task.penetration if task.controller != "baseline" else 0.0,
        "scenario": context.name,
        "scenario_index": task.scenario_index,
        "seed": task.seed,
        "co2_per_vehicle": metrics.co2_per_vehicle,
        "throughput": metrics.throughput,
        "travel_time": metrics.mean_travel_time,
        "stops_per_vehicle": metrics.stops_per_vehicle,
        "vehicles": metrics.vehicles,
        "teleports": metrics.teleports,
        "collisions": metrics.collisions,
        "colliding_vehicles": metrics.colliding_vehicles,
        "sentinel_readings": metrics.sentinel_readings,
        "uncontrolled_av_share": metrics.uncontrolled_av_share,
        "latitude": "" if context.latitude is None else context.latitude,
        "longitude": "" if context.longitude is None else context.longitude,
        # scenario features, for expert usage by scenario (the inflow approaches' mean)
        "speed_limit": round(float(np.mean([a.speed_limit for a in context.inflow_approaches])), 3),
        "cycle": round(float(context.signal.cycle), 3),
        "demand": round(float(np.mean([a.demand for a in context.inflow_approaches])), 3),
        # one built-in expert driving alone (``expert:<name>``) is that expert's whole share
        "expert_shares": f"{task.experts[0]}=1.0000" if task.controller == "expert" else _shares_text(controller),
        "model_seed": task.model_seed,
        "horizon": task.horizon,
        "warmup": task.warmup,
        "step_length": task.step_length,
        "n_slots": task.n_slots,
        "scenario_source": task.scenario_source or task.city,
        "emission_model": task.emission_model,
    }
    row["settings_hash"] = settings_hash(row)
    return row


def _shares_text(controller: Any) -> str:
    """``"glosa=0.8123 idm=0.1000 ..."`` for a model controller, ``""`` for the others."""
    shares = getattr(controller, "expert_shares", None)
    if shares is None:
        return ""
    return " ".join(f"{name}={share:.4f}" for name, share in shares().items())


def parse_shares(text: str) -> dict[str, float]:
    """Inverse of the ``expert_shares`` column: ``{expert: share}`` (empty for fixed controllers).

    :param text: the column's value
    """
    out: dict[str, float] = {}
    for item in str(text or "").split():
        name, _, value = item.partition("=")
        out[name] = float(value)
    return out


def _init_worker() -> None:
    # Episodes are single-threaded numpy/torch work: one thread per worker avoids oversubscription.

    torch.set_num_threads(1)


def _pinned(fn: Callable[[Any], Any], task: Any) -> Any:
    """``fn(task)`` with torch pinned to one thread, as in a local worker (what a Ray task runs)."""
    _init_worker()
    return fn(task)


def run_tasks(
    tasks: Sequence[EvalTask],
    backend: str = "local",
    workers: int = 1,
    ray_address: str | None = None,
    progress: bool = True,
) -> list[dict[str, Any]]:
    """Run tasks and return their rows in task order.

    :param tasks: evaluation tasks
    :param backend: ``local`` (worker processes on this machine) or ``ray`` (a Ray cluster)
    :param workers: local worker processes (``1`` runs them one after another in worker process)
    :param ray_address: Ray address (``None`` starts a local instance bound to loopback; ``"auto"`` joins
        the cluster this machine belongs to; ``ray://host:10001`` connects a client)
    :param progress: show a progress bar
    """
    if backend not in BACKENDS:
        raise ValueError(f"evaluate: backend={backend!r} is invalid; allowed: {list(BACKENDS)}")
    if workers < 1:
        raise ValueError(f"evaluate: workers={workers} is invalid; must be >= 1")
    bar = tqdm(total=len(tasks), desc="episodes", disable=not progress)
    try:
        if backend == "ray":
            return _run_ray(tasks, ray_address, bar)
        # libsumo holds one simulation per process: every episode runs in a worker, never in this process.
        ctx = mp.get_context("forkserver" if "forkserver" in mp.get_all_start_methods() else "spawn")
        rows: list[dict[str, Any]] = []
        with ctx.Pool(processes=workers, initializer=_init_worker, maxtasksperchild=50) as pool:
            for row in pool.imap(run_task, tasks):
                rows.append(row)
                bar.update()
        return rows
    finally:
        bar.close()


def _run_ray(
    tasks: Sequence[Any], address: str | None, bar: Any, fn: Callable[[Any], Any] = run_task
) -> list[dict[str, Any]]:
    started = init_ray(address)
    import ray

    try:
        # A Ray worker is not a local pool worker: pin its torch threads in the task itself (Ray's own
        # OMP_NUM_THREADS default does not apply where the cluster's environment sets that variable).
        remote = ray.remote(num_cpus=1)(_pinned)
        pending = {remote.remote(fn, t): i for i, t in enumerate(tasks)}
        rows: list[dict[str, Any] | None] = [None] * len(tasks)
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1)
            for ref in done:
                rows[pending.pop(ref)] = ray.get(ref)
                bar.update()
        return rows  # type: ignore[return-value]
    finally:
        if started:
            ray.shutdown()


def make_tasks(
    scenarios: Iterable[Any],
    *,
    method: str,
    city: str,
    controller: str,
    penetrations: Sequence[float],
    seeds: Sequence[int],
    horizon: float,
    warmup: float,
    model_path: str | None = None,
    experts: Sequence[str] = (),
    gating: str = "hard",
    n_slots: int = DEFAULT_EVAL_SLOTS,
    step_length: float = 0.5,
    scenario_source: str = "",
    model_seed: int = 0,
    emission_model: str = "neuralmoves",
    residual_scale: float = 1.0,
) -> list[EvalTask]:
    """The scenario × penetration × seed product (the baseline runs once per scenario and seed).

    :param scenarios: scenario contexts
    :param method: method name for the rows
    :param city: city / profile name for the rows
    :param controller: ``baseline``, ``idm``, ``glosa`` or ``model``
    :param penetrations: AV penetrations
    :param seeds: seeds
    :param horizon: episode length (s)
    :param warmup: warm-up (s)
    :param model_path: model for ``controller="model"``
    :param experts: the model's expert names
    :param gating: the model's gating
    :param n_slots: slots per simulation (use the training value)
    :param step_length: SUMO step (s)
    :param scenario_source: dataset or profile name written in the rows (default: ``city``)
    :param model_seed: training seed of the model
    :param emission_model: emission model name (``sumo`` or ``neuralmoves``)
    :param residual_scale: factor on the model's residual (``0``: its chosen experts alone)
    """
    pens = [0.0] if controller == "baseline" else list(penetrations)
    return [
        EvalTask(
            method,
            city,
            i,
            ctx.to_dict(),
            p,
            s,
            horizon,
            warmup,
            controller,
            model_path,
            tuple(experts),
            gating,
            n_slots=n_slots,
            step_length=step_length,
            scenario_source=scenario_source or city,
            model_seed=model_seed,
            emission_model=emission_model,
            residual_scale=residual_scale,
        )
        for i, ctx in enumerate(scenarios)
        for p in pens
        for s in seeds
    ]


def model_tasks(
    cfg: ExperimentConfig,
    scenarios: Iterable[Any],
    model_path: str,
    penetrations: Sequence[float],
    method: str | None = None,
    **common: Any,
) -> list[EvalTask]:
    """A trained model's evaluation episodes: :func:`make_tasks` with ``controller="model"``.

    :param cfg: the run's config (experts, gating, method)
    :param scenarios: scenario contexts
    :param model_path: the model file
    :param penetrations: AV penetrations
    :param method: method name of the rows (default: the config's)
    :param common: the other :func:`make_tasks` arguments
    """
    return make_tasks(
        scenarios,
        method=method or cfg.method,
        controller="model",
        model_path=model_path,
        experts=cfg.experts,
        gating=cfg.gating,
        penetrations=penetrations,
        **common,
    )


def write_rows(rows: Sequence[dict[str, Any]], path: str | Path) -> Path:
    """Write evaluation rows as CSV (atomically: a crash never leaves half a file).

    :param rows: rows from :func:`run_tasks`
    :param path: destination CSV
    """

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    with tmp.open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(ROW_FIELDS))
        writer.writeheader()
        writer.writerows(rows)
    tmp.replace(path)
    return path
