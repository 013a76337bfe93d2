"""The task-level gate of a config (``task_gate:``): measure the experts on train tasks, fit, dispatch.

- :func:`measure_costs` lets each gate expert drive the first ``task_gate.fit_tasks`` train tasks alone, at
  every training penetration and each of ``task_gate.seeds``, beside the all-human baseline. The rows are
  cached under ``$MRMEL_SB3_CACHE/task-gate`` by a hash of what decides them, so independently trained
  models of one config (other ``train.seed``) and a resumed run measure once.
- :func:`fit_task_gate` turns them into costs (CO2 per vehicle, the throughput rule applied as the table
  applies it), fits a :class:`~mrmel_sb3.context_gate.ContextGate` on :data:`TASK_FEATURES` and saves it in
  the run folder with the costs it saw.
- :func:`training_contexts` gives PPO its training tasks: every train task at every penetration, or
  (``task_gate.train_on: own``) only the pairs the gate gives to the trained pool's expert.
- :func:`model_tasks` builds a trained model's evaluation episodes: with a gate, each (task, penetration)
  goes to the model where the gate picks the model's expert and to that expert alone otherwise.
"""

from __future__ import annotations

import csv
import hashlib
import json
import math
from collections import defaultdict
from collections.abc import Iterable, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from mrmel_sb3.context_gate import ContextGate
from mrmel_sb3.experiments.compare import scored_emission
from mrmel_sb3.experiments.config import ExperimentConfig
from mrmel_sb3.experiments.evaluation import EvalTask, make_tasks, run_tasks, write_rows

__all__ = [
    "COSTS_FILE",
    "GATE_FILE",
    "cost_matrix",
    "fit_task_gate",
    "load_task_gate",
    "measure_costs",
    "model_tasks",
    "training_contexts",
]

#: The fitted gate and the costs it was fit on, in the run folder.
GATE_FILE = "task_gate.pt"
COSTS_FILE = "task_gate_costs.csv"
#: the baseline's method name in the measured rows
BASELINE = "idm"


def _fit_setting(cfg: ExperimentConfig, scenarios: Sequence[Any]) -> dict[str, Any]:
    from mrmel_sb3.version import __version__

    env = cfg.env
    # the package version too: an expert or the simulation changed by a release must not hit an old cache
    return {"version": __version__, "tasks": [c.to_dict() for c in scenarios], "experts": list(cfg.task_gate.experts),
            "seeds": list(cfg.task_gate.seeds), "penetration": list(env.penetration), "horizon": env.horizon,
            "warmup": env.warmup, "slots": env.slots_per_sim, "emission_model": env.emission_model}  # fmt: skip


def measure_costs(cfg: ExperimentConfig, scenarios: Sequence[Any], city: str, source: str, workers: int = 1,
                  cache_dir: str | Path | None = None, progress: bool = True) -> list[dict[str, Any]]:  # fmt: skip
    """Evaluation rows of the baseline and of each gate expert driving alone on ``scenarios``.

    :param cfg: the config (``task_gate`` and ``env`` decide the episodes)
    :param scenarios: the tasks to measure on
    :param city: city name written in the rows
    :param source: scenario source written in the rows
    :param workers: local worker processes
    :param cache_dir: cache root (default: ``$MRMEL_SB3_CACHE`` or ``~/.cache/mrmel-sb3``)
    :param progress: show a progress bar
    """
    from mrmel_sb3.ecodriving.builder import default_cache_dir

    key = hashlib.sha256(json.dumps(_fit_setting(cfg, scenarios), sort_keys=True).encode()).hexdigest()[:16]
    cached = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    path = cached / "task-gate" / f"{key}.csv"
    if path.is_file():
        with path.open(newline="") as fh:
            return list(csv.DictReader(fh))
    env = cfg.env
    common: dict[str, Any] = dict(city=city, penetrations=env.penetration, seeds=cfg.task_gate.seeds, horizon=env.horizon,
                                  warmup=env.warmup, n_slots=env.slots_per_sim, scenario_source=source,
                                  emission_model=env.emission_model)  # fmt: skip
    tasks: list[EvalTask] = make_tasks(scenarios, method=BASELINE, controller="baseline", **common)
    for name in cfg.task_gate.experts:
        tasks += make_tasks(scenarios, method=name, controller="expert", experts=(name,), **common)
    print(f"task gate: {len(cfg.task_gate.experts)} experts and the baseline on {len(scenarios)} train tasks "
          f"({len(tasks)} episodes)", flush=True)  # fmt: skip
    rows = run_tasks(tasks, workers=workers, progress=progress)
    write_rows(rows, path)  # atomic: a crash leaves no half cache
    with path.open(newline="") as fh:  # the rows as a later cache hit reads them
        return list(csv.DictReader(fh))


def cost_matrix(rows: Sequence[dict[str, Any]], experts: Sequence[str]) -> tuple[list[tuple[str, float]], np.ndarray]:
    """Each expert's cost per (task, penetration): CO2 per vehicle over the seeds, the throughput rule applied.

    Tasks where the baseline completes no vehicle carry no cost (the table skips them too) and are left out.

    :param rows: rows of :func:`measure_costs`
    :param experts: the gate's experts, in order
    :return: the (task, penetration) keys and the costs, shape ``(len(keys), len(experts))``
    """
    base: dict[tuple[str, int], tuple[float, float]] = {}
    runs: dict[tuple[str, str, float], list[tuple[int, float, float]]] = defaultdict(list)
    for r in rows:
        e, t = float(r["co2_per_vehicle"]), float(r["throughput"])
        if r["method"] == BASELINE:
            base[(r["scenario"], int(r["seed"]))] = (e, t)
        else:
            runs[(r["method"], r["scenario"], float(r["penetration"]))].append((int(r["seed"]), e, t))
    keys = sorted({(sc, p) for _, sc, p in runs})
    out_keys, costs = [], []
    for sc, p in keys:
        per_expert = []
        for name in experts:
            episodes = runs.get((name, sc, p), [])
            # the table skips a task whose baseline completed no vehicle: no cost there
            scored = [scored_emission(e, t, *base[(sc, s)]) for s, e, t in episodes
                      if (sc, s) in base and math.isfinite(base[(sc, s)][0])]  # fmt: skip
            per_expert.append(float(np.mean(scored)) if scored else math.nan)
        if all(math.isfinite(v) for v in per_expert):
            out_keys.append((sc, p))
            costs.append(per_expert)
    return out_keys, np.asarray(costs, dtype=np.float64).reshape(len(out_keys), len(experts))


def _features(pairs: Iterable[tuple[Any, float]]) -> np.ndarray:
    """The gate's input rows, one per (context, penetration)."""
    from mrmel_sb3.ecodriving.task_features import task_features

    return np.stack([task_features(ctx, p) for ctx, p in pairs])


def fit_task_gate(cfg: ExperimentConfig, run_dir: str | Path, scenarios: Sequence[Any], city: str, source: str,
                  workers: int = 1, progress: bool = True) -> ContextGate:  # fmt: skip
    """The run's task gate: loaded from the run folder, or measured, fit and saved there.

    :param cfg: the config (``task_gate`` enabled)
    :param run_dir: the run folder
    :param scenarios: the train split (the first ``task_gate.fit_tasks`` are measured)
    :param city: city name for the rows
    :param source: scenario source for the rows
    :param workers: local worker processes
    :param progress: show a progress bar
    """
    from mrmel_sb3.ecodriving.task_features import TASK_FEATURES

    gate_path = Path(run_dir) / GATE_FILE
    if gate_path.is_file():
        return ContextGate.load(gate_path)
    fit = list(scenarios)[: cfg.task_gate.fit_tasks]
    rows = measure_costs(cfg, fit, city, source, workers=workers, progress=progress)
    keys, costs = cost_matrix(rows, cfg.task_gate.experts)
    if len(keys) < 2:
        raise ValueError(
            f"task_gate: {len(keys)} of {len(fit)} fit tasks have traffic to score; raise task_gate.fit_tasks"
        )
    contexts = {c.name: c for c in fit}
    gate = ContextGate(cfg.task_gate.experts, TASK_FEATURES, l2=cfg.task_gate.l2, hidden=cfg.task_gate.hidden)
    features = _features((contexts[sc], p) for sc, p in keys)
    chosen = gate.fit(features, costs, seed=cfg.train.seed).choose(features)
    with (Path(run_dir) / COSTS_FILE).open("w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(["scenario", "penetration", *(f"cost_{n}" for n in cfg.task_gate.experts), "chosen"])
        for (sc, p), c, k in zip(keys, costs, chosen, strict=True):
            writer.writerow([sc, p, *(f"{v:.4f}" for v in c), cfg.task_gate.experts[int(k)]])
    regret = costs[np.arange(len(keys)), chosen].sum() - costs.min(axis=1).sum()
    first = costs[:, 0].sum() - costs.min(axis=1).sum()
    print(f"task gate: fit on {len(keys)} (task, penetration) pairs; summed regret {regret:.0f} g/veh "
          f"against {first:.0f} for {cfg.task_gate.experts[0]} everywhere", flush=True)  # fmt: skip
    gate.save(gate_path)
    return gate


def load_task_gate(cfg: ExperimentConfig, run_dir: str | Path | None) -> ContextGate | None:
    """The run's fitted gate (``None`` without ``task_gate``).

    :param cfg: the run's config
    :param run_dir: the run folder
    """
    if not cfg.task_gate.enabled:
        return None
    path = Path(run_dir) / GATE_FILE if run_dir is not None else None
    if path is not None and not path.is_file() and path.parent.parent.name == "checkpoints":
        # a checkpoint's model (<run>/checkpoints/step_N/) uses its run's gate
        path = path.parent.parent.parent / GATE_FILE
    if path is None or not path.is_file():
        raise ValueError(f"task_gate: {str(path)!r} is missing; train the run first (mrmel-sb3 train)")
    gate = ContextGate.load(path)
    if gate.expert_names != list(cfg.task_gate.experts):
        raise ValueError(
            f"task_gate: {str(path)!r} chooses among {gate.expert_names}, the config's task_gate.experts are "
            f"{list(cfg.task_gate.experts)}"
        )
    return gate


def training_contexts(cfg: ExperimentConfig, gate: ContextGate | None, scenarios: Any) -> Any:
    """PPO's training tasks: each train task at each of ``env.penetration``, filtered by the gate if asked.

    With ``task_gate.train_on: own`` only the (task, penetration) pairs the gate gives to the trained pool's
    expert are kept: the policy then learns on the tasks it will drive, not on those another expert takes.

    :param cfg: the config
    :param gate: the run's fitted gate (``None``: no task gate)
    :param scenarios: the train split (a ScenarioSet)
    :return: a ScenarioSet of the contexts, each with its penetration set
    """
    from mrmel_sb3.ecodriving.scenarios import ScenarioSet
    from mrmel_sb3.experiments.factory import with_penetrations

    pairs = with_penetrations(scenarios, cfg.env.penetration)
    if gate is None or cfg.task_gate.train_on == "all" or len(pairs) == 0:
        return pairs
    own = gate.expert_names.index(cfg.experts[0])
    chosen = gate.choose(_features((ctx, ctx.penetration) for ctx in pairs))
    kept = [ctx for ctx, k in zip(pairs, chosen, strict=True) if int(k) == own]
    if not kept:
        raise ValueError(
            f"task_gate.train_on='own': the gate gives none of the {len(pairs)} training (task, penetration) "
            f"pairs to {cfg.experts[0]!r}; use train_on 'all'"
        )
    shares = {p: sum(c.penetration == p for c in kept) / len(scenarios) for p in cfg.env.penetration}
    print("task gate: PPO trains on the pairs given to " + repr(cfg.experts[0]) + ": "
          + ", ".join(f"{p:g}: {s:.0%} of the tasks" for p, s in shares.items()), flush=True)  # fmt: skip
    return ScenarioSet(kept, name=scenarios.name)


def model_tasks(cfg: ExperimentConfig, scenarios: Sequence[Any], model_path: str, run_dir: str | Path | None,
                penetrations: Sequence[float], method: str | None = None, **common: Any) -> list[EvalTask]:  # fmt: skip
    """A trained model's evaluation episodes, each (task, penetration) dispatched by the run's task gate.

    Without ``task_gate`` every episode is the model's. With it, the model drives where the gate picks the
    model's expert; another expert drives its task alone (method, model seed and settings are the
    model's, so the rows form one method in the table).

    :param cfg: the run's config
    :param scenarios: the tasks
    :param model_path: the model file
    :param run_dir: the run folder (holds the gate)
    :param penetrations: AV penetrations
    :param method: method name of the rows (default: the config's)
    :param common: the other :func:`~mrmel_sb3.experiments.evaluation.make_tasks` arguments
    """
    method = method or cfg.method
    model: dict[str, Any] = dict(method=method, controller="model", model_path=model_path, experts=cfg.experts,
                                 gating=cfg.gating, hold_steps=cfg.hold_steps)  # fmt: skip
    gate = load_task_gate(cfg, run_dir)
    if gate is None:
        return make_tasks(scenarios, penetrations=penetrations, **model, **common)
    plain = {k: v for k, v in common.items() if k not in ("residual_scale", "min_confidence")}
    pairs = [(i, ctx, p) for i, ctx in enumerate(scenarios) for p in penetrations]
    tasks: list[EvalTask] = []
    if not pairs:
        return tasks
    chosen = gate.choose(_features((ctx, p) for _, ctx, p in pairs))
    for (i, ctx, p), k in zip(pairs, chosen, strict=True):
        name = gate.expert_names[int(k)]
        if name == cfg.experts[0]:
            made = make_tasks([ctx], penetrations=[p], **model, **common)
        else:
            made = make_tasks([ctx], penetrations=[p], method=method, controller="expert", experts=(name,), **plain)
        # make_tasks numbers its one scenario 0: keep the scenario's position in the full set
        tasks += [replace(t, scenario_index=i) for t in made]
    return tasks
