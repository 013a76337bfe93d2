"""Evaluation throughput: episodes/s of ``run_tasks`` with 1 and 2 local workers and on Ray, same tasks.

The tasks are the evaluation protocol's scenario × penetration × seed product (GLOSA-driven AVs and the
all-human baseline) on small sampled Salt Lake City scenarios. Every configuration runs the same task
list; the configurations alternate within each repetition (order rotated), and the script checks that
every configuration returns identical rows (the episodes are deterministic).

- ``local-1`` / ``local-2``: ``run_tasks(tasks, workers=1 | 2)`` (a process pool started per call, as the
  CLI does);
- ``ray-warm``: ``run_tasks(tasks, backend="ray")`` on a Ray instance started beforehand (bound to
  127.0.0.1, ``num_cpus`` = the machine's cores), i.e. a running cluster;
- ``ray-cold``: the same, Ray started and shut down by the call (what ``mrmel-sb3 evaluate --backend ray``
  without ``--ray-address`` does).

Writes ``throughput.csv`` and ``report.md`` to ``benchmarks/results/evaluation_throughput/``.

    python benchmarks/evaluation_throughput.py             # about 3 minutes on 2 cores
    python benchmarks/evaluation_throughput.py --scenarios 4 --seeds 0 1 2 --repeats 3
"""

from __future__ import annotations

import argparse
import csv
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

DEFAULT_OUT = Path(__file__).resolve().parent / "results" / "evaluation_throughput"
CONFIGS = ("local-1", "local-2", "ray-warm", "ray-cold")


def make_all_tasks(args: argparse.Namespace) -> list[Any]:
    from mrmel_sb3.ecodriving.scenarios import ScenarioSet
    from mrmel_sb3.experiments.evaluation import make_tasks

    scenarios = ScenarioSet.from_profile("salt-lake-city", args.scenarios, seed=3, length_scale=args.length_scale)
    common = dict(city="slc", penetrations=[0.3, 1.0], seeds=args.seeds, horizon=args.horizon, warmup=25.0)
    return make_tasks(scenarios, method="glosa", controller="glosa", **common) + make_tasks(
        scenarios, method="idm", controller="baseline", **common
    )


def _ray_init() -> Any:
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    import ray

    ray.init(include_dashboard=False, num_cpus=os.cpu_count(), log_to_driver=False, _node_ip_address="127.0.0.1")
    return ray


def run(config: str, tasks: list[Any]) -> tuple[float, list[dict[str, Any]]]:
    from mrmel_sb3.experiments.evaluation import run_tasks

    if config == "ray-warm":
        ray = _ray_init()
        try:
            start = time.perf_counter()
            rows = run_tasks(tasks, backend="ray", progress=False)
            return time.perf_counter() - start, rows
        finally:
            ray.shutdown()
    start = time.perf_counter()
    if config == "ray-cold":
        rows = run_tasks(tasks, backend="ray", progress=False)
    else:
        rows = run_tasks(tasks, workers=int(config.split("-")[1]), progress=False)
    return time.perf_counter() - start, rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scenarios", type=int, default=3)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    parser.add_argument("--horizon", type=float, default=120.0)
    parser.add_argument("--length-scale", type=float, default=0.5)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--configs", nargs="+", default=list(CONFIGS), choices=CONFIGS)
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT)
    args = parser.parse_args(argv)
    os.environ.setdefault("MRMEL_SB3_CACHE", tempfile.mkdtemp(prefix="mrmel-sb3-bench-cache-"))

    tasks = make_all_tasks(args)
    print(f"{len(tasks)} episodes per run; warming the scenario cache")
    _, reference = run("local-2", tasks)  # builds every network and route file once, untimed
    rows: list[dict[str, Any]] = []
    identical = True
    for rep in range(args.repeats):
        k = rep % len(args.configs)
        for config in args.configs[k:] + args.configs[:k]:
            seconds, out = run(config, tasks)
            same = out == reference
            identical &= same
            rows.append(
                {
                    "repeat": rep,
                    "config": config,
                    "episodes": len(tasks),
                    "seconds": round(seconds, 2),
                    "episodes_per_s": round(len(tasks) / seconds, 3),
                    "rows_identical": same,
                }
            )
            print(
                f"repeat {rep} {config:8s}: {len(tasks)} episodes in {seconds:6.2f} s = "
                f"{len(tasks) / seconds:6.3f} episodes/s, rows identical to the reference: {same}"
            )
    rate = {c: statistics.median(r["episodes_per_s"] for r in rows if r["config"] == c) for c in args.configs}
    base = rate.get("local-1")
    print()
    for c in args.configs:
        ratio = f", ratio to local-1 {rate[c] / base:.2f}" if base else ""
        print(f"{c:8s}: {rate[c]:.3f} episodes/s (median){ratio}")
    print(f"rows identical across every run and configuration: {identical}")
    write(args, tasks, rows, rate, identical)
    return 0 if identical else 1


def write(
    args: argparse.Namespace, tasks: list[Any], rows: list[dict[str, Any]], rate: dict[str, float], identical: bool
) -> None:
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    with (out / "throughput.csv").open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    import ray

    base = rate.get("local-1")
    lines = [
        "# Evaluation throughput: local workers and Ray",
        "",
        f"`python benchmarks/evaluation_throughput.py {' '.join(sys.argv[1:])}`; Python "
        f"{platform.python_version()}, Ray {ray.__version__}, {os.cpu_count()} cores shared with other jobs.",
        "",
        f"{len(tasks)} episodes per run: {args.scenarios} sampled Salt Lake City scenarios (lengths × "
        f"{args.length_scale:g}) × seeds {args.seeds} × (GLOSA at penetrations 0.3 and 1.0 + the all-human "
        f"baseline), horizon {args.horizon:g} s. {args.repeats} repetitions, configurations interleaved; the "
        "scenario cache was warmed first (untimed).",
        "",
        "| configuration | episodes/s (median) | ratio to local-1 |",
        "| --- | ---: | ---: |",
    ]
    for c, r in rate.items():
        lines.append(f"| {c} | {r:.3f} | {r / base:.2f} |" if base else f"| {c} | {r:.3f} | |")
    lines += [
        "",
        f"Rows identical across every run and configuration: **{identical}**.",
        "",
        "| repeat | configuration | episodes | seconds | episodes/s | rows identical |",
        "| ---: | --- | ---: | ---: | ---: | --- |",
    ]
    for r in rows:
        lines.append(
            f"| {r['repeat']} | {r['config']} | {r['episodes']} | {r['seconds']} | {r['episodes_per_s']} "
            f"| {r['rows_identical']} |"
        )
    (out / "report.md").write_text("\n".join(lines) + "\n")
    print(f"wrote {out / 'throughput.csv'} and {out / 'report.md'}")


if __name__ == "__main__":
    sys.exit(main())
