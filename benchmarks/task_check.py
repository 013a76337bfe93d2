"""The faithful task on real Salt Lake City tasks: fixed controllers against the all-human baseline.

Runs, on ``--n-tasks`` IntersectionZoo tasks (intersection × approach, drawn with a fixed seed from the
built-in Salt Lake City dataset) × ``--seeds`` traffic seeds × 30 % and 100 % AVs:

- ``baseline``: everyone a human SUMO-IDM driver (penetration 0);
- ``sumo``: AVs with IntersectionZoo's AV vehicle type, left to SUMO (no control);
- ``glosa``: AVs driven by the GLOSA expert;

and writes one CSV row per episode (the evaluation CSV format) plus the benefit table (IntersectionZoo's
rule, :mod:`mrmel_sb3.experiments.compare`) and the collisions / teleports per episode.

Usage: ``python benchmarks/task_check.py --n-tasks 40 --seeds 0 1 2 --workers 2``
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n-tasks", type=int, default=40, help="tasks drawn from the dataset (default 40)")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2], help="traffic seeds (default 0 1 2)")
    parser.add_argument("--workers", type=int, default=2, help="worker processes (default 2)")
    parser.add_argument("--horizon", type=float, default=1000.0, help="episode length, s (default 1000)")
    parser.add_argument("--out", default="benchmarks/results/task_check", help="output folder")
    args = parser.parse_args()

    from mrmel_sb3.ecodriving.scenarios import ScenarioSet
    from mrmel_sb3.experiments.compare import compare, read_rows, write_table
    from mrmel_sb3.experiments.evaluation import make_tasks, run_tasks, write_rows

    tasks_all = ScenarioSet.from_intersectionzoo("salt-lake-city")
    pick = np.random.default_rng(2026).choice(len(tasks_all), size=args.n_tasks, replace=False)
    scenarios = [tasks_all[int(i)] for i in sorted(pick)]
    common = {
        "city": "salt-lake-city",
        "seeds": args.seeds,
        "horizon": args.horizon,
        "warmup": 25.0,
        "penetrations": [0.3, 1.0],
        "scenario_source": "salt-lake-city",
    }
    tasks = make_tasks(scenarios, method="idm", controller="baseline", **common)
    tasks += make_tasks(scenarios, method="sumo", controller="sumo", **common)
    tasks += make_tasks(scenarios, method="glosa", controller="glosa", **common)
    t0 = time.time()
    rows = run_tasks(tasks, workers=args.workers)
    minutes = (time.time() - t0) / 60
    out = Path(args.out)
    csv_path = write_rows(rows, out / "rows.csv")
    results = compare(read_rows([csv_path]))
    write_table(results, out)
    lines = [
        f"{len(tasks)} episodes in {minutes:.1f} min ({args.workers} workers), {args.n_tasks} tasks, seeds {args.seeds}"
    ]
    for method in ("idm", "sumo", "glosa"):
        for pen in [0.0] if method == "idm" else [0.3, 1.0]:
            sel = [r for r in rows if r["method"] == method and float(r["penetration"]) == pen]
            col = np.mean([float(r["collisions"]) for r in sel])
            tel = np.mean([float(r["teleports"]) for r in sel])
            unc = np.mean([float(r["uncontrolled_av_share"]) for r in sel])
            lines.append(
                f"{method} p={pen:g}: collisions/episode {col:.3f}, teleports/episode {tel:.3f}, "
                f"uncontrolled AV share {unc:.4f} ({len(sel)} episodes)"
            )
    (out / "summary.txt").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    print((out / "table.md").read_text())


if __name__ == "__main__":
    main()
