"""Our eco-driving env against IntersectionZoo's own env, task by task, with the same metric definitions.

IntersectionZoo (IZ, MIT licence) is the reference implementation of the task. This benchmark runs IZ's
env (a scratch checkout with its own venv, never part of this project) and ours on the same Salt Lake
City single-approach tasks, seeds and conditions, and computes from each env's own state:

- ``throughput``: completed vehicles (left the network before the end);
- ``time_in_control_region``: mean time per vehicle on the lanes of ``X2TL``, ``X2TL_intern``,
  ``TL2X`` and every internal lane (IZ's ``is_main_lane``), s;
- ``stopped_time``: mean time per vehicle at < 1 m/s in the control region (IZ's ``stopping_time``), s;
- ``co2_approach_per_vehicle``: NeuralMOVES CO2 per vehicle summed over the steps on lanes starting with
  ``X2TL`` at 68 °F / 46 % (IZ's ``regular_approach_vehicle_emission_68_46``), g. Each step:
  ``max(net(round(v, 1), round(a, 1), round(slope° / 5)·5, 68, 46), idling floor) × 0.5 s``
  with SUMO's acceleration and slope, the floor being the network's own output at rest (floored at 0,
  as the stand-in ``idling_consumption.csv`` of the IZ checkout);

over IZ's vehicle set: completed vehicles that were never in the control region during the 50 + 1
warm-up steps (t ≤ 25.5 s). Both envs run up to t = 1000.5 s (IZ's 2001st step; ours gets
``--horizon`` + one step). Conditions: ``all_human`` (penetration 0; IZ's env stepped with no action)
and ``av_sumo`` (penetration 1: every vehicle an AV with the AV vType, left to SUMO).

Diagnostic columns: ``n_warmup_excluded`` (vehicles in the control region at a warm-up step), ``n_rl``
(AVs), ``early_end`` (the episode ended before the horizon), ``agent_steps`` (vehicle-steps in the control
region), ``n_departed`` (IZ: vehicles inserted; ours: vehicles in the network at t ≥ 25.5 s), and for
ours the env's own metrics ``env_*`` (its vehicle set: departed after the warm-up, completed; its default
emission model).

IZ's side runs as a subprocess under the checkout's venv python, through
``benchmarks/intersectionzoo_parity_runner.py``; its rows are cached in ``iz_rows.csv`` (appended
episode by episode, an interrupted run resumes). Our side uses the public API
(:func:`mrmel_sb3.ecodriving.metrics.run_controller` with an ``on_step`` probe).

Outputs in ``--out``: ``iz_rows.csv``, ``ours_rows.csv``, ``rows.csv`` (both), ``flags.csv`` (what IZ's
route generator makes of each task: demand per lane, turn shares under several ``PYTHONHASHSEED``),
``comparison.csv`` / ``comparison.md`` (per task and total: sums over tasks of the per-task seed means,
ratio ours / IZ − 1 with a bootstrap 95 % CI over seeds), ``ratios.png`` and ``report.md``.

Build the IZ checkout as in ``shared/reference/intersectionzoo-peer/README.md`` (dataset extracted to
``dataset/intersectionzoo-salt-lake-city``, ``bench/izoo_path.py``, the idling stand-in), then::

    python benchmarks/intersectionzoo_parity.py --izoo /work/scratch/izoo
    python benchmarks/intersectionzoo_parity.py --izoo /work/scratch/izoo --ours-only   # reuse iz_rows.csv
"""

from __future__ import annotations

import argparse
import csv
import math
import os
import re
import subprocess
import sys
import time
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

#: The default tasks, by group, with why the group is there (read from the Salt Lake City dataset:
#: 1,048 single-approach tasks; destinations per approach 3 on 606, 2 on 374, 1 on 48, 4 on 20; 147
#: turn-bay approaches; 213 capped at 900 veh/h/lane).
TASK_GROUPS: dict[str, tuple[tuple[str, ...], str]] = {
    "reference8": (
        ("0_A", "0_B", "0_D", "1_A", "1_B", "1_D", "10_A", "10_B"),
        "the 8 tasks of the first side-by-side measurement (2 and 3 destinations, capped and light demand)",
    ),
    "three_dest": (
        ("4_D", "5_A", "6_C", "7_A"),
        "3 destinations (right / straight / left = 0.1 / 0.8 / 0.1 in IZ's letter order), the most common "
        "approach, uncapped demand; 7_A is at a 4-leg intersection with 3 approaches",
    ),
    "two_dest": (
        ("3_A", "3_B", "11_B", "12_D", "35_C"),
        "2 destinations: IZ's 0.9 / 0.1 rule by letter order and connection counts, where a rule from "
        "SUMO's direction labels differs most; 3_A/3_B are T intersections, 35_C has 3 approaches of 4 legs",
    ),
    "four_dest": (
        ("58_A", "58_D", "184_A", "58_B"),
        "4 destinations (shares by connection counts; only 20 such tasks), 58_B with a turn bay",
    ),
    "turn_bay": (
        ("5_C", "9_B", "22_B", "29_C"),
        "turn-bay approaches (X2TL_intern): IZ's demand counts the lanes of X2TL without the bay lane",
    ),
    "capped": (
        ("0_C", "12_A", "16_A"),
        "demand capped at 900 veh/h/lane (AADT x 0.084 above the cap): saturated queues",
    ),
    "light": (
        ("4_C", "5_B", "7_B"),
        "light demand (56-128 veh/h/lane): free flow, dominated by the signal",
    ),
    "one_dest": (
        ("14_A", "72_C"),
        "a single destination (all traffic on one movement)",
    ),
    "expected_to_differ": (
        ("2_C", "72_B"),
        "controls that cannot agree: 2_C has IZ's inflow zip bug, 72_B IZ's hash-seed-dependent turn order "
        "(excluded from the totals by the flags, kept to show the size of the effect)",
    ),
}
DEFAULT_TASKS: tuple[str, ...] = tuple(t for tasks, _ in TASK_GROUPS.values() for t in tasks)
CONDITIONS: dict[str, float] = {"all_human": 0.0, "av_sumo": 1.0}
METRICS: tuple[str, ...] = ("throughput", "time_in_control_region", "stopped_time", "co2_approach_per_vehicle")
#: IZ's warm-up: steps 1..51 (``warmup_steps`` = 50, plus the first step of ``reset``), 0.5 s each.
IZ_WARMUP_END = 25.5
STEP = 0.5
EMISSION_T, EMISSION_H = 68.0, 46.0
TOLERANCE = 0.03
HASH_SEEDS = (0, 1, 2, 3, 4, 5)
ROW_FIELDS = [
    "env",
    "task",
    "seed",
    "condition",
    "penetration",
    "horizon",
    *METRICS,
    "co2_moves_type",
    "vehicle_set",
    "n_departed",
    "n_warmup_excluded",
    "n_rl",
    "end_time",
    "early_end",
    "env_throughput",
    "env_co2_per_vehicle",
    "env_travel_time",
    "agent_steps",
    "wall_s",
]
_CONTROL_EDGE = re.compile(r"^[A-Z]2TL(_intern)?$|^TL2[A-Z]$")
_APPROACH_LANE = re.compile(r"^[A-F]2TL")


# --- pure helpers (no SUMO, no IZ) ----------------------------------------------------------------


def in_control_region(lane_id: str) -> bool:
    """IZ's control region (``is_main_lane``): lanes of ``X2TL``, ``X2TL_intern``, ``TL2X``, internal lanes.

    :param lane_id: SUMO lane id
    """
    if lane_id.startswith(":"):
        return True
    edge = lane_id.rsplit("_", 1)[0] if "_" in lane_id else lane_id
    return bool(_CONTROL_EDGE.match(edge))


def read_rows(path: str | os.PathLike[str]) -> list[dict[str, Any]]:
    """Rows of a rows CSV (numbers parsed where they parse).

    :param path: CSV file
    """
    out: list[dict[str, Any]] = []
    with open(path, newline="") as f:
        for row in csv.DictReader(f):
            parsed: dict[str, Any] = {}
            for key, value in row.items():
                try:
                    parsed[key] = float(value)
                except (TypeError, ValueError):
                    parsed[key] = value
            parsed["task"], parsed["condition"], parsed["env"] = row["task"], row["condition"], row["env"]
            parsed["seed"] = int(float(row["seed"]))
            out.append(parsed)
    return out


def seed_values(rows: Iterable[dict[str, Any]], env: str, condition: str, task: str, metric: str) -> np.ndarray:
    """The per-seed values of one metric of one (env, condition, task), in seed order (NaN dropped).

    :param rows: episode rows
    :param env: ``ours`` or ``intersectionzoo``
    :param condition: condition
    :param task: task
    :param metric: metric column
    """
    sel = sorted(
        (r["seed"], float(r[metric]))
        for r in rows
        if r["env"] == env and r["condition"] == condition and r["task"] == task
    )
    values = np.array([v for _, v in sel], dtype=np.float64)
    return values[np.isfinite(values)]


def compare_envs(
    rows: Sequence[dict[str, Any]],
    tasks: Sequence[str],
    conditions: Sequence[str],
    metrics: Sequence[str] = METRICS,
    excluded: dict[str, str] | None = None,
    n_boot: int = 2000,
    seed: int = 0,
) -> list[dict[str, Any]]:
    """Per task and total comparison of ours against IZ: seed means, ratio ours / IZ − 1 and its CI.

    A task's value of a metric is its mean over seeds; the total is the sum of these over the tasks that
    both envs have (and that are not ``excluded``), as IZ's benchmark aggregates. The 95 % CI comes from a
    bootstrap over seeds, drawn independently per env and task (the two envs' seeds are not paired: their
    random streams differ), the same draws for every metric.

    :param rows: episode rows of both envs (``env`` = ``ours`` / ``intersectionzoo``)
    :param tasks: tasks, in output order
    :param conditions: conditions
    :param metrics: metric columns
    :param excluded: task -> reason; shown per task, left out of the total
    :param n_boot: bootstrap draws
    :param seed: bootstrap seed
    :return: one dict per (condition, task or ``TOTAL``, metric)
    """
    excluded = excluded or {}
    rng = np.random.default_rng(seed)
    draws: dict[tuple[str, str, str, int], np.ndarray] = {}

    def boot(values: np.ndarray, condition: str, task: str, env: str) -> np.ndarray:
        # the same seed draws for every metric of one (condition, task, env)
        key = (condition, task, env, len(values))
        if key not in draws:
            draws[key] = rng.integers(0, len(values), size=(n_boot, len(values)))
        return values[draws[key]].mean(axis=1)

    out: list[dict[str, Any]] = []
    for condition in conditions:
        per_task: dict[str, dict[str, tuple[np.ndarray, np.ndarray]]] = {}
        for task in tasks:
            vals = {
                m: (
                    seed_values(rows, "ours", condition, task, m),
                    seed_values(rows, "intersectionzoo", condition, task, m),
                )
                for m in metrics
            }
            if all(len(o) and len(i) for o, i in vals.values()):
                per_task[task] = vals
        included = [t for t in per_task if t not in excluded]
        for metric in metrics:
            total_boot = np.zeros((2, n_boot))
            total = [0.0, 0.0]
            for task in per_task:
                ours, iz = per_task[task][metric]
                b_ours, b_iz = boot(ours, condition, task, "ours"), boot(iz, condition, task, "iz")
                out.append(_comparison_row(condition, task, metric, ours.mean(), iz.mean(), b_ours, b_iz,
                                           len(ours), len(iz), excluded.get(task, "")))  # fmt: skip
                if task in included:
                    total[0] += ours.mean()
                    total[1] += iz.mean()
                    total_boot[0] += b_ours
                    total_boot[1] += b_iz
            if included:
                out.append(_comparison_row(condition, "TOTAL", metric, total[0], total[1], total_boot[0], total_boot[1],
                                           len(included), len(included), ""))  # fmt: skip
    return out


def _comparison_row(
    condition: str,
    task: str,
    metric: str,
    ours: float,
    iz: float,
    boot_ours: np.ndarray,
    boot_iz: np.ndarray,
    n_ours: int,
    n_iz: int,
    excluded: str,
) -> dict[str, Any]:
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = ours / iz - 1 if iz else math.nan
        boot = boot_ours / boot_iz - 1
    boot = boot[np.isfinite(boot)]
    lo, hi = np.percentile(boot, [2.5, 97.5]) if len(boot) else (math.nan, math.nan)
    return {
        "condition": condition,
        "task": task,
        "metric": metric,
        "ours": float(ours),
        "iz": float(iz),
        "ratio_minus_1": float(ratio),
        "ci_low": float(lo),
        "ci_high": float(hi),
        "n_ours": int(n_ours),
        "n_iz": int(n_iz),
        "within_tolerance": bool(abs(ratio) <= TOLERANCE) if math.isfinite(ratio) else False,
        "excluded": excluded,
    }


def exclusions(flags: Sequence[dict[str, Any]], our_demand: dict[str, float]) -> dict[str, str]:
    """Tasks that cannot agree, with the reason, from IZ's own route generator (``flags.csv``).

    - turn shares that differ between ``PYTHONHASHSEED`` values: IZ orders tied destinations by
      iterating a set of letters (``generate_files.py:382-392``);
    - IZ's demand per lane differs from the approach's own inflow (``inflows.txt`` by name, × 0.084,
      capped at 900): IZ zips the inflows with the approaches that have lanes (``:138-151,177``).

    :param flags: rows of ``flags.csv`` (``task``, ``iz_vph_per_lane``, ``iz_shares``, ``pythonhashseed``)
    :param our_demand: task -> our demand per lane (veh/h)
    """
    shares: dict[str, set[str]] = {}
    demand: dict[str, float] = {}
    for row in flags:
        shares.setdefault(row["task"], set()).add(str(row["iz_shares"]))
        demand[row["task"]] = float(row["iz_vph_per_lane"])
    out: dict[str, str] = {}
    for task, seen in shares.items():
        reasons = []
        if len(seen) > 1:
            reasons.append("IZ's turn shares depend on PYTHONHASHSEED (" + " | ".join(sorted(seen)) + ")")
        ours = our_demand.get(task)
        if ours is not None and abs(demand[task] - ours) > 1e-3 * max(1.0, ours):
            reasons.append(f"IZ's inflow zip bug: IZ {demand[task]:.1f} veh/h/lane, the approach's own {ours:.1f}")
        if reasons:
            out[task] = "; ".join(reasons)
    return out


def markdown_table(results: Sequence[dict[str, Any]], task_filter: str | None = None) -> str:
    """Markdown of :func:`compare_envs` rows: one line per (condition, task), one column per metric.

    :param results: rows of :func:`compare_envs`
    :param task_filter: only this task (e.g. ``"TOTAL"``)
    """
    metrics = list(dict.fromkeys(r["metric"] for r in results))
    keys = list(dict.fromkeys((r["condition"], r["task"]) for r in results))
    by = {(r["condition"], r["task"], r["metric"]): r for r in results}
    head = "| condition | task | " + " | ".join(metrics) + " | excluded |"
    lines = [head, "|" + "---|" * (len(metrics) + 3)]
    for condition, task in keys:
        if task_filter is not None and task != task_filter:
            continue
        cells = []
        note = ""
        for m in metrics:
            r = by.get((condition, task, m))
            if r is None:
                cells.append("")
                continue
            note = r["excluded"]
            cells.append(f"{r['ours']:.4g} / {r['iz']:.4g}: {100 * r['ratio_minus_1']:+.1f} % "
                         f"[{100 * r['ci_low']:+.1f}, {100 * r['ci_high']:+.1f}]")  # fmt: skip
        name = f"**{task}**" if task == "TOTAL" else task
        lines.append(f"| {condition} | {name} | " + " | ".join(cells) + f" | {note} |")
    return "\n".join(lines) + "\n"


def group_table(
    rows: Sequence[dict[str, Any]], tasks: Sequence[str], conditions: Sequence[str], excluded: dict[str, str]
) -> str:
    """Markdown of the totals per task group of :data:`TASK_GROUPS` (only the groups' tasks in ``tasks``).

    :param rows: episode rows of both envs
    :param tasks: tasks of the run
    :param conditions: conditions
    :param excluded: task -> reason (left out of the totals)
    """
    lines: list[str] = []
    for name, (group, _) in TASK_GROUPS.items():
        members = [t for t in group if t in set(tasks) and t not in excluded]
        if not members:
            continue
        totals = [r for r in compare_envs(rows, members, conditions, n_boot=500) if r["task"] == "TOTAL"]
        for r in totals:
            r["task"] = f"{name} ({len(members)})"
        table = markdown_table(totals)
        lines += table.splitlines()[(2 if lines else 0) :]
    return "\n".join(lines) + "\n" if lines else "-\n"


def append_row(path: Path, row: dict[str, Any], fields: Sequence[str]) -> None:
    """Append one row (header first when the file is new), flushed at once.

    :param path: CSV file
    :param row: values
    :param fields: columns
    """
    new = not path.is_file()
    with path.open("a", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(fields), extrasaction="ignore")
        if new:
            writer.writeheader()
        writer.writerow(row)


# --- our env ------------------------------------------------------------------------------------------


class IZMetricProbe:
    """IZ's per-vehicle metrics computed from our simulation's state, step by step (``on_step``).

    Reads libsumo directly after every control step; the first call is at t = warm-up + one step (25.5 s),
    IZ's last warm-up step, so a vehicle seen in the control region at t ≤ 25.5 s is excluded (a vehicle
    in the control region stays there until it leaves the network: routes end on ``TL2X``).
    """

    def __init__(self, weights: Any = None, sumo: Any = None) -> None:
        """:param weights: NeuralMOVES networks (``index``, ``rate``; default: the packaged ones)
        :param sumo: the libsumo module or a TraCI connection (default: libsumo)"""
        if weights is None:
            from mrmel_sb3.ecodriving.neuralmoves import load_weights

            weights = load_weights()
        self.weights = weights
        self.sumo = sumo
        self.warm: set[str] = set()
        self.arrived: set[str] = set()
        self.steps: dict[str, int] = {}
        self.stopped: dict[str, int] = {}
        self.co2: dict[str, float] = {}
        self.departed: set[str] = set()
        self.rl: set[str] = set()
        self.agent_steps = 0
        self.moves_kind = ""
        self._net: dict[str, tuple[int, float]] = {}  # vType id -> (network index, idling floor g/s)
        self._cache: dict[tuple[int, float, float, float], float] = {}
        self.last_time = 0.0

    def moves_key(self, sim: Any, vid: str, type_id: str) -> tuple[str, tuple[str, int, int] | None]:
        """The vehicle's MOVES network ``(fuel, model year, source type)`` (``None``: electric) and a cache key.

        From its vType in ``sim.built.vtypes``: the vType's own MOVES type when it has one (``moves_type``:
        a source type, or ``"{source type}.{fuel}.{age}"``), else our vehicle class mapped by
        :data:`~mrmel_sb3.ecodriving.neuralmoves.SOURCE_TYPES`, with its fuel and age.

        :param sim: our simulation
        :param vid: vehicle id
        :param type_id: its vType id
        """
        from mrmel_sb3.ecodriving.neuralmoves import MAX_AGE, MOVES_FUELS, NEWEST_MODEL_YEAR, SOURCE_TYPES

        vtypes = sim.built.vtypes
        info = vtypes.get(type_id) or vtypes.get(type_id.split("@", 1)[0])
        own = getattr(info, "moves_type", None) or getattr(info, "moves_source_type", None)
        fuel, age = MOVES_FUELS.get(info.fuel, info.fuel), info.age
        if isinstance(own, str) and "." in own:  # "{source type}.{fuel}.{age}", IZ's own naming
            source, fuel, age = own.split(".")
            self.moves_kind = "own"
        elif own:  # the vehicle's own MOVES source type, with its fuel and age
            source = own
            self.moves_kind = "own"
        else:
            source = SOURCE_TYPES[info.vehicle_class]
            self.moves_kind = "vclass_map"
        if fuel not in ("gas", "diesel") or getattr(info, "electric", False):
            return type_id, None
        return type_id, (fuel, NEWEST_MODEL_YEAR - min(int(age), MAX_AGE), int(source))

    def _network_of(self, sim: Any, vid: str, type_id: str) -> tuple[int, float]:
        key, network = self.moves_key(sim, vid, type_id)
        hit = self._net.get(key)
        if hit is not None:
            return hit
        if network is None:
            hit = (-1, 0.0)
        else:
            index = self.weights.index(*network)
            floor = max(0.0, float(self.weights.rate(index, np.array([[0.0, 0.0, 0.0, EMISSION_T, EMISSION_H]]))[0]))
            hit = (index, floor)
        self._net[key] = hit
        return hit

    def _grams(self, sim: Any, vid: str, type_id: str, speed: float, accel: float, slope_deg: float) -> float:
        index, floor = self._network_of(sim, vid, type_id)
        if index < 0:
            return 0.0
        key = (index, round(speed, 1), round(accel, 1), float(round(slope_deg / 5) * 5))
        rate = self._cache.get(key)
        if rate is None:
            x = np.array([[key[1], key[2], key[3], EMISSION_T, EMISSION_H]])
            rate = max(float(self.weights.rate(index, x)[0]), floor)
            self._cache[key] = rate
        return rate * STEP

    def __call__(self, sim: Any) -> None:
        if self.sumo is None:
            import libsumo

            self.sumo = libsumo
        sumo = self.sumo
        t = float(sumo.simulation.getTime())
        self.last_time = t
        self.arrived.update(sumo.simulation.getArrivedIDList())
        warm = t <= IZ_WARMUP_END + 1e-9
        for vid in sumo.vehicle.getIDList():
            self.departed.add(vid)
            lane = sumo.vehicle.getLaneID(vid)
            if not lane or not in_control_region(lane):
                continue
            self.agent_steps += 1  # vehicle-steps in the control region, warm-up vehicles included (as IZ's)
            if warm:
                self.warm.add(vid)
                continue
            if vid in self.warm:
                continue
            speed = sumo.vehicle.getSpeed(vid)
            self.steps[vid] = self.steps.get(vid, 0) + 1
            self.stopped[vid] = self.stopped.get(vid, 0) + (speed < 1)
            if _APPROACH_LANE.match(lane):
                type_id = sumo.vehicle.getTypeID(vid)
                grams = self._grams(
                    sim, vid, type_id, speed, sumo.vehicle.getAcceleration(vid), sumo.vehicle.getSlope(vid)
                )
                self.co2[vid] = self.co2.get(vid, 0.0) + grams
            if vid not in self.rl and sumo.vehicle.getTypeID(vid).startswith("av"):
                self.rl.add(vid)

    def result(self) -> dict[str, Any]:
        """IZ's metrics over IZ's vehicle set (completed, never in the control region during warm-up)."""
        done = [v for v in self.arrived if v not in self.warm]
        mean = lambda xs: float(np.mean(xs)) if len(xs) else math.nan  # noqa: E731
        return {
            "throughput": len(done),
            "time_in_control_region": mean([self.steps.get(v, 0) * STEP for v in done]),
            "stopped_time": mean([self.stopped.get(v, 0) * STEP for v in done]),
            "co2_approach_per_vehicle": mean([self.co2.get(v, 0.0) for v in done]),
            "co2_moves_type": self.moves_kind,
            "vehicle_set": "iz",
            "n_departed": len(self.departed),
            "n_warmup_excluded": len(self.warm),
            "n_rl": len(self.rl),
            "agent_steps": self.agent_steps,
        }


def our_contexts(tasks: Sequence[str]) -> dict[str, Any]:
    """Our contexts of IZ tasks ``"<id>_<approach>"`` (the built-in Salt Lake City dataset).

    :param tasks: tasks
    """
    from mrmel_sb3.ecodriving.scenarios import ScenarioSet

    wanted = {f"salt-lake-city/{t.split('_')[0]}/{t.split('_')[1]}": t for t in tasks}
    out: dict[str, Any] = {}
    for context in ScenarioSet.from_intersectionzoo("salt-lake-city"):
        task = wanted.get(context.name)
        if task is not None:
            out[task] = context
    missing = [t for t in tasks if t not in out]
    if missing:
        raise ValueError(f"intersectionzoo_parity: tasks not in our Salt Lake City dataset: {missing}")
    return out


def run_ours(context: Any, task: str, seed: int, condition: str, horizon: float) -> dict[str, Any]:
    """One episode of our env with every AV left to SUMO, measured by :class:`IZMetricProbe`.

    :param context: our scenario context
    :param task: task name
    :param seed: episode seed
    :param condition: ``all_human`` or ``av_sumo``
    :param horizon: IZ's ``simulation_duration`` (ours runs one step more, to IZ's last step)
    """
    from mrmel_sb3.ecodriving.rollout import run_controller

    probe = IZMetricProbe()
    t0 = time.time()
    metrics = run_controller(
        context, None, seed=seed, horizon=horizon + STEP, penetration=CONDITIONS[condition], on_step=probe
    )
    return {
        "env": "ours",
        "task": task,
        "seed": seed,
        "condition": condition,
        "penetration": CONDITIONS[condition],
        "horizon": horizon,
        **probe.result(),
        "end_time": probe.last_time,
        "early_end": int(probe.last_time < horizon + STEP - 1e-9),
        "env_throughput": metrics.throughput,
        "env_co2_per_vehicle": metrics.co2_per_vehicle,
        "env_travel_time": metrics.travel_time,
        "wall_s": round(time.time() - t0, 2),
    }


# --- IZ's env (subprocess) ----------------------------------------------------------------------------


def _runner() -> Path:
    return Path(__file__).resolve().parent / "intersectionzoo_parity_runner.py"


def _iz_python(izoo: Path) -> Path:
    return izoo / "venv" / "bin" / "python"


def run_iz(izoo: Path, tasks: Sequence[str], seeds: Sequence[int], conditions: Sequence[str], horizon: float,
           out: Path) -> None:  # fmt: skip
    """Run IZ's episodes that ``out`` lacks (the runner appends row by row and resumes).

    :param izoo: IZ checkout
    :param tasks: tasks
    :param seeds: seeds
    :param conditions: conditions
    :param horizon: horizon (s)
    :param out: IZ rows CSV
    """
    cmd = [str(_iz_python(izoo)), "-W", "ignore", str(_runner()), "--izoo", str(izoo), "--tasks", *tasks]
    cmd += ["--seeds", *map(str, seeds), "--conditions", *conditions, "--horizon", f"{horizon:g}", "--out", str(out)]
    subprocess.run(cmd, check=True, env={**os.environ, "PYTHONHASHSEED": "0"})


def iz_flags(izoo: Path, tasks: Sequence[str], out: Path) -> list[dict[str, Any]]:
    """IZ's demand and turn shares per task under several ``PYTHONHASHSEED`` values (cached in ``out``).

    :param izoo: IZ checkout
    :param tasks: tasks
    :param out: flags CSV
    """
    rows: list[dict[str, Any]] = []
    if out.is_file():
        with out.open(newline="") as f:
            rows = list(csv.DictReader(f))
    have = {(r["task"], r["pythonhashseed"]) for r in rows}
    missing = [t for t in tasks if any((t, str(h)) not in have for h in HASH_SEEDS)]
    if missing and izoo is not None and _iz_python(izoo).is_file():
        tmp = out.with_suffix(".tmp.csv")
        for h in HASH_SEEDS:
            cmd = [str(_iz_python(izoo)), "-W", "ignore", str(_runner()), "--izoo", str(izoo), "--tasks", *missing,
                   "--flags", str(tmp)]  # fmt: skip
            subprocess.run(cmd, check=True, env={**os.environ, "PYTHONHASHSEED": str(h)}, capture_output=True)
            with tmp.open(newline="") as f:
                rows += list(csv.DictReader(f))
        tmp.unlink()
        with out.open("w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=list(rows[0]))
            writer.writeheader()
            writer.writerows(rows)
    return [r for r in rows if r["task"] in set(tasks)]


# --- outputs ------------------------------------------------------------------------------------------


def plot_ratios(results: Sequence[dict[str, Any]], path: Path) -> None:
    """Per-task ratios ours / IZ − 1 with their CIs, one panel per (condition, metric).

    :param results: rows of :func:`compare_envs`
    :param path: PNG file
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    conditions = list(dict.fromkeys(r["condition"] for r in results))
    metrics = list(dict.fromkeys(r["metric"] for r in results))
    n_tasks = len({r["task"] for r in results})
    fig, axes = plt.subplots(len(conditions), len(metrics), squeeze=False, sharey="row",
                             figsize=(3.6 * len(metrics), len(conditions) * (0.2 * n_tasks + 1.2)))  # fmt: skip
    for i, condition in enumerate(conditions):
        for j, metric in enumerate(metrics):
            ax = axes[i][j]
            sel = [r for r in results if r["condition"] == condition and r["metric"] == metric]
            y = np.arange(len(sel))[::-1]
            ratio = np.array([100 * r["ratio_minus_1"] for r in sel])
            lo = np.array([100 * r["ci_low"] for r in sel])
            hi = np.array([100 * r["ci_high"] for r in sel])
            colors = ["black" if r["task"] == "TOTAL" else ("0.65" if r["excluded"] else "tab:blue") for r in sel]
            ax.axvspan(-100 * TOLERANCE, 100 * TOLERANCE, color="tab:green", alpha=0.15)
            ax.axvline(0, color="0.3", lw=0.8)
            ax.errorbar(np.clip(ratio, -100, 100), y, xerr=[np.clip(ratio - lo, 0, 200), np.clip(hi - ratio, 0, 200)],
                        fmt="none", ecolor="0.5", lw=0.8)  # fmt: skip
            for mask, marker in ((np.abs(ratio) <= 100, "o"), (ratio > 100, ">"), (ratio < -100, "<")):
                # beyond ±100 %: drawn at the edge as an arrow head
                if mask.any():
                    edge_colors = np.array(colors, dtype=object)[mask].tolist()
                    ax.scatter(np.clip(ratio[mask], -100, 100), y[mask], c=edge_colors, s=16, marker=marker, zorder=3)
            ax.set_yticks(y)
            ax.set_yticklabels([r["task"] + (" (excl.)" if r["excluded"] else "") for r in sel], fontsize=7)
            ax.set_xlim(-100, 100)
            ax.set_title(f"{condition}: {metric}", fontsize=8)
            ax.set_xlabel("ours / IZ - 1 (%)", fontsize=8)
    fig.suptitle(
        "Our env against IntersectionZoo's env (green: ±3 %, grey: excluded, black: total, arrow: beyond ±100 %)",
        fontsize=9,
    )
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_report(out: Path, command: str, results: Sequence[dict[str, Any]], excluded: dict[str, str],
                 rows: Sequence[dict[str, Any]], tasks: Sequence[str], seeds: Sequence[int]) -> None:  # fmt: skip
    """``report.md``: the command, the settings, the totals, the per-task table and the exclusions.

    :param out: output folder
    :param command: the command line
    :param results: rows of :func:`compare_envs`
    :param excluded: task -> reason
    :param rows: episode rows
    :param tasks: tasks
    :param seeds: seeds
    """
    n_iz = sum(1 for r in rows if r["env"] == "intersectionzoo")
    n_ours = sum(1 for r in rows if r["env"] == "ours")
    kinds = sorted({str(r.get("co2_moves_type", "")) for r in rows if r["env"] == "ours"})
    lines = [
        "# Our env against IntersectionZoo's own env",
        "",
        f"Command: `{command}`",
        "",
        f"{len(tasks)} tasks x seeds {list(seeds)}; {n_ours} episodes of ours, {n_iz} of IZ (cached in "
        "`iz_rows.csv`). Metric definitions: see the docstring of `benchmarks/intersectionzoo_parity.py` "
        f"(IZ's vehicle set; NeuralMOVES at 68 °F / 46 %). Our per-vehicle MOVES type: {', '.join(kinds) or '-'} "
        "(`vclass_map`: from our vehicle class, fuel and age; `own`: the vehicle's own MOVES type).",
        "",
        f"Target: |ours / IZ - 1| <= {100 * TOLERANCE:.0f} %. Totals are sums over the tasks of the per-task "
        "seed means (excluded tasks left out); 95 % CI by bootstrap over seeds.",
        "",
        "## Totals",
        "",
        markdown_table(results, "TOTAL"),
        "IZ episodes per condition: "
        + ", ".join(
            f"{c} {sum(1 for r in rows if r['env'] == 'intersectionzoo' and r['condition'] == c)}"
            for c in dict.fromkeys(r["condition"] for r in rows)
        )
        + ". Tasks of a condition without rows of both envs are not in the tables.",
        "",
        "The probe that measures our env gives IZ's own numbers when run on IZ's simulation "
        "(`benchmarks/intersectionzoo_parity_check.py`: same vehicle set and the same four metrics on 1_B "
        "and 22_B, seed 0). Differences of the task outside the metrics, kept as they are: IZ moves its first "
        "trip to 35 s and makes it an AV even at penetration 0 (`n_rl` = 1); IZ's AV vType has SUMO's "
        "speedDev 0.1 (ours 0); IZ's early end counts AVs only (ours every vehicle, `early_end`).",
        "",
        "## Totals by task group",
        "",
        group_table(rows, tasks, list(dict.fromkeys(r["condition"] for r in rows)), excluded),
        "## Excluded tasks",
        "",
        *([f"- {t}: {why}" for t, why in excluded.items()] or ["- none"]),
        "",
        "## Task groups",
        "",
        *[f"- {name}: {', '.join(ts)}: {why}" for name, (ts, why) in TASK_GROUPS.items()],
        "",
        "## Per task",
        "",
        markdown_table(results),
        "![per-task ratios](ratios.png)",
        "",
    ]
    (out / "report.md").write_text("\n".join(lines))


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--izoo", type=Path, help="IZ checkout with its venv (not needed with --ours-only)")
    parser.add_argument("--tasks", nargs="+", default=list(DEFAULT_TASKS), help="IZ tasks '<id>_<approach>'")
    parser.add_argument("--seeds", type=int, default=3, help="seeds 0..N-1 (default 3)")
    parser.add_argument("--conditions", nargs="+", default=list(CONDITIONS), choices=list(CONDITIONS))
    parser.add_argument("--horizon", type=float, default=1000.0, help="IZ's simulation_duration, s (default 1000)")
    parser.add_argument("--ours-only", action="store_true", help="reuse the cached IZ rows, run only our env")
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/intersectionzoo_parity"))
    parser.add_argument(
        "--reuse-ours",
        action="store_true",
        help="keep the rows of ours_rows.csv from an earlier run at the same code (default: rerun)",
    )
    parser.add_argument("--n-boot", type=int, default=2000)
    args = parser.parse_args(argv)
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    seeds = list(range(args.seeds))
    iz_path = out / "iz_rows.csv"
    izoo = args.izoo.resolve() if args.izoo else None
    if not args.ours_only:
        if izoo is None:
            parser.error("--izoo is needed unless --ours-only")
        run_iz(izoo, args.tasks, seeds, args.conditions, args.horizon, iz_path)
    contexts = our_contexts(args.tasks)
    flags = iz_flags(izoo, args.tasks, out / "flags.csv") if (izoo or (out / "flags.csv").is_file()) else []
    our_demand = {t: float(c.approach(c.task_approach).demand) for t, c in contexts.items()}
    excluded = exclusions(flags, our_demand)
    if not flags:
        print("intersectionzoo_parity: no flags.csv and no --izoo: no task is excluded", file=sys.stderr)

    ours_path = out / "ours_rows.csv"
    done: set[tuple[str, int, str]] = set()
    if ours_path.is_file() and args.reuse_ours:
        done = {(r["task"], r["seed"], r["condition"]) for r in read_rows(ours_path)}
    elif ours_path.is_file():
        ours_path.unlink()  # our side is measured afresh by default (it is the side that changes)
    for condition in args.conditions:
        for seed in seeds:
            for task in args.tasks:
                if (task, seed, condition) in done:
                    continue
                row = run_ours(contexts[task], task, seed, condition, args.horizon)
                append_row(ours_path, row, ROW_FIELDS)
                print(f"ours {condition} {task} seed {seed}: throughput {row['throughput']}, "
                      f"CO2 {row['co2_approach_per_vehicle']:.2f} g ({row['wall_s']} s)", flush=True)  # fmt: skip

    rows = read_rows(ours_path) + (read_rows(iz_path) if iz_path.is_file() else [])
    rows = [r for r in rows if r["task"] in set(args.tasks) and r["seed"] in set(seeds)]
    with (out / "rows.csv").open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=ROW_FIELDS, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(rows)
    results = compare_envs(rows, args.tasks, args.conditions, excluded=excluded, n_boot=args.n_boot)
    with (out / "comparison.csv").open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(results[0]) if results else ["condition"])
        writer.writeheader()
        writer.writerows(results)
    (out / "comparison.md").write_text(markdown_table(results))
    if results:
        plot_ratios(results, out / "ratios.png")
    command = "python " + " ".join([sys.argv[0], *(argv if argv is not None else sys.argv[1:])])
    write_report(out, command, results, excluded, rows, args.tasks, seeds)
    print(markdown_table(results, "TOTAL"))


if __name__ == "__main__":
    main()
