"""How much the emission model moves GLOSA's benefit: SUMO's HBEFA4 against the NeuralMOVES surrogates.

The all-human baseline (penetration 0, every vehicle a SUMO-IDM driver) and GLOSA at each
``--penetration`` run on the same IntersectionZoo intersections and seeds, once with
``emission_model="sumo"`` and once with ``emission_model="neuralmoves"`` (the traffic is the same: the
emission model only scores it). Benefits follow the evaluation protocol of ``mrmel-sb3 compare``
(:func:`mrmel_sb3.experiments.compare.aggregate_benefit`): aggregate ratio of sums over scenarios,
no emission credit where GLOSA loses throughput.

    nice python research/benchmarks/emission_model_compare.py --dataset /tmp/salt-lake-city --n-scenarios 8 \
        --seeds 0 1 --workers 2 --write research/benchmarks/results/emission_model_compare/compare.md
"""

from __future__ import annotations

import argparse
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np

from mrmel_sb3.ecodriving.emissions import EMISSION_MODEL_NAMES
from mrmel_sb3.ecodriving.scenarios import ScenarioSet
from mrmel_sb3.experiments.compare import aggregate_benefit, mean_by_key
from mrmel_sb3.experiments.evaluation import make_tasks, run_tasks


def pick_scenarios(dataset: str, n: int) -> ScenarioSet:
    """``n`` intersections spread evenly over the dataset's (sorted) list.

    :param dataset: IntersectionZoo city folder or one intersection folder
    :param n: number of intersections
    """
    full = ScenarioSet.from_intersectionzoo(dataset, skip_unsupported=True)
    if n < 1:
        raise ValueError(f"--n-scenarios={n} is invalid; must be >= 1")
    picks = sorted(set(np.linspace(0, len(full) - 1, min(n, len(full))).round().astype(int).tolist()))
    return ScenarioSet([full[i] for i in picks], name=full.name)


def run(
    dataset: str, n: int, seeds: list[int], penetrations: list[float], horizon: float, warmup: float, workers: int
) -> tuple[ScenarioSet, list[dict]]:
    """Every (emission model, controller, penetration, scenario, seed) episode; rows as ``run_tasks`` returns.

    :param dataset: IntersectionZoo city or intersection folder
    :param n: number of intersections
    :param seeds: simulation seeds
    :param penetrations: GLOSA penetrations
    :param horizon: episode length (s)
    :param warmup: warm-up (s)
    :param workers: local worker processes
    """
    scenarios = pick_scenarios(dataset, n)
    city = scenarios[0].city or Path(dataset).name
    common = dict(city=city, seeds=seeds, horizon=horizon, warmup=warmup, penetrations=penetrations)
    tasks = []
    for model in EMISSION_MODEL_NAMES:
        tasks += make_tasks(scenarios, method=f"idm@{model}", controller="baseline", emission_model=model, **common)
        tasks += make_tasks(scenarios, method=f"glosa@{model}", controller="glosa", emission_model=model, **common)
    return scenarios, run_tasks(tasks, workers=workers)


def report(scenarios: ScenarioSet, rows: list[dict], penetrations: list[float], command: str) -> str:
    """Markdown: baseline CO2 and GLOSA's benefit under each emission model.

    :param scenarios: the intersections
    :param rows: the episodes' rows
    :param penetrations: GLOSA penetrations
    :param command: the command line
    """

    def of(method: str, pen: float | None = None) -> list[dict]:
        return [r for r in rows if r["method"] == method and (pen is None or float(r["penetration"]) == pen)]

    seeds = sorted({int(r["seed"]) for r in rows})
    lines = [
        f"`{command}`",
        "",
        f"{len(scenarios)} intersections ({', '.join(c.name for c in scenarios)}), seeds {seeds}, "
        f"Python {platform.python_version()}, {time.strftime('%Y-%m-%d')}.",
        "",
        "| emission model | all-human CO2 (g/veh, median over episodes) | GLOSA penetration | "
        "GLOSA emission benefit (%) | GLOSA throughput benefit (%) |",
        "| --- | ---: | ---: | ---: | ---: |",
    ]
    for model in EMISSION_MODEL_NAMES:
        base_rows = of(f"idm@{model}")
        base = mean_by_key(base_rows)
        co2 = statistics.median(float(r["co2_per_vehicle"]) for r in base_rows)
        for pen in penetrations:
            b = aggregate_benefit(mean_by_key(of(f"glosa@{model}", pen)), base)
            lines.append(
                f"| {model} | {co2:.1f} | {pen:.0%} | {b.emission:.2f} ± {b.emission_ci:.2f} | "
                f"{b.throughput:.2f} ± {b.throughput_ci:.2f} |"
            )
    lines += [
        "",
        "Per scenario (seed mean): all-human CO2 g/veh and GLOSA's emission change % (before the throughput rule)",
        "",
        "| scenario | model | human g/veh | " + " | ".join(f"GLOSA {p:.0%}" for p in penetrations) + " |",
        "| --- | --- | ---: | " + " | ".join("---:" for _ in penetrations) + " |",
    ]
    for ctx in scenarios:
        for model in EMISSION_MODEL_NAMES:
            human = statistics.mean(
                float(r["co2_per_vehicle"]) for r in of(f"idm@{model}") if r["scenario"] == ctx.name
            )
            cells = []
            for pen in penetrations:
                g = statistics.mean(
                    float(r["co2_per_vehicle"]) for r in of(f"glosa@{model}", pen) if r["scenario"] == ctx.name
                )
                cells.append(f"{100.0 * (human - g) / human:+.2f}")
            lines.append(f"| {ctx.name} | {model} | {human:.1f} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--dataset", required=True, help="IntersectionZoo city folder (or one intersection folder)")
    parser.add_argument("--n-scenarios", type=int, default=8, help="intersections, spread over the dataset")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    parser.add_argument("--penetration", type=float, nargs="+", default=[0.3, 1.0], help="GLOSA penetrations")
    parser.add_argument("--horizon", type=float, default=1000.0, help="episode length (s), warm-up included")
    parser.add_argument("--warmup", type=float, default=25.0)
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--write", type=Path, default=None, help="also write the report to this file")
    args = parser.parse_args()
    scenarios, rows = run(
        args.dataset, args.n_scenarios, args.seeds, args.penetration, args.horizon, args.warmup, args.workers
    )
    command = "python research/benchmarks/emission_model_compare.py " + " ".join(sys.argv[1:])
    text = report(scenarios, rows, args.penetration, command.strip())
    print(text, end="")
    if args.write is not None:
        args.write.parent.mkdir(parents=True, exist_ok=True)
        args.write.write_text("# GLOSA's benefit under SUMO's HBEFA4 and under NeuralMOVES\n\n" + text)
        print(f"wrote {args.write}")


if __name__ == "__main__":
    main()
