"""How much could choosing among fixed controllers per task gain? (a one-off diagnostic)

Given evaluation CSVs of fixed controllers on the same held-out tasks and seeds (``mrmel-sb3 evaluate``),
this scores each controller and, for every pair (and, given three or more, for all of them), an *oracle*
that takes, per task, penetration and seed, the controller of lower CO2 per vehicle. The oracle uses the
evaluation's own outcome, so it is not a method: it bounds what a selector conditioned on the task could
gain from that pair, with each controller kept for the whole episode.

    python research/benchmarks/pool_headroom.py --baseline results/sweep-validation-32/ref_idm.csv \\
        results/sweep-validation-32/ref_glosa.csv results/sweep-validation-32/ref_sumo.csv \\
        --out research/benchmarks/results/pool_headroom/validation32.md
"""

from __future__ import annotations

import argparse
import itertools
import math
import sys
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from mrmel_sb3.experiments.compare import compare, read_rows


def _co2(row: dict[str, Any]) -> float:
    value = float(row["co2_per_vehicle"])
    return value if math.isfinite(value) else math.inf


def oracle_rows(a: list[dict[str, Any]], b: list[dict[str, Any]], name: str) -> tuple[list[dict[str, Any]], int]:
    """Per (scenario, penetration, seed), the row of lower CO2 per vehicle, renamed ``name``.

    :param a: one controller's rows
    :param b: the other's, on the same tasks and seeds
    :param name: method name of the oracle
    :return: the oracle's rows and how many of them come from ``b``
    """

    def key(r: dict[str, Any]) -> tuple[Any, ...]:
        return (r["scenario"], float(r["penetration"]), int(r["seed"]))

    by_key = {key(r): r for r in b}
    missing = [key(r) for r in a if key(r) not in by_key]
    if missing:
        raise ValueError(
            f"pool_headroom: {len(missing)} tasks of one controller are missing in the other, e.g. {missing[0]}"
        )
    out, from_b = [], 0
    for r in a:
        other = by_key[key(r)]
        best = other if _co2(other) < _co2(r) else r
        from_b += best is other
        out.append({**best, "method": name})
    return out, from_b


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("controllers", nargs="+", help="evaluation CSVs of fixed controllers (same tasks, seeds)")
    parser.add_argument("--baseline", required=True, help="evaluation CSV of the all-human baseline (method idm)")
    parser.add_argument("--out", required=True, help="markdown report")
    args = parser.parse_args(argv)

    rows = {path: read_rows([path]) for path in args.controllers}
    methods = {path: rows[path][0]["method"] for path in args.controllers}
    all_rows = [r for path in args.controllers for r in rows[path]]
    picks = {}
    for p, q in itertools.combinations(args.controllers, 2):
        name = f"oracle({methods[p]}, {methods[q]})"
        extra, from_q = oracle_rows(rows[p], rows[q], name)
        all_rows += extra
        picks[name] = (from_q, len(extra), methods[q])
    names = [*methods.values(), *picks]
    if len(args.controllers) > 2:  # the whole pool: the pairwise oracle folded over every controller
        name = f"oracle({', '.join(methods.values())})"
        pool = rows[args.controllers[0]]
        for q in args.controllers[1:]:
            pool, _ = oracle_rows(pool, rows[q], name)
        all_rows += pool
        names.append(name)
    benefits = compare([*read_rows([args.baseline]), *all_rows])
    pens = sorted({p for (_, _, p) in benefits if p > 0})
    lines = [
        "| controller | "
        + " | ".join(f"{p:.0%} emission | {p:.0%} throughput" for p in pens)
        + " | tasks taken from the second |",
        "| --- |" + " ---: | ---: |" * len(pens) + " ---: |",
    ]
    for name in names:
        cells = []
        for p in pens:
            found = [v for (m, _, pp), v in benefits.items() if m == name and pp == p]
            cells += [f"{found[0].emission:.2f}", f"{found[0].throughput:.2f}"] if found else ["", ""]
        pick = f"{picks[name][0]} of {picks[name][1]}" if name in picks else ""
        lines.append(f"| {name} | " + " | ".join(cells) + f" | {pick} |")
    report = "\n".join(
        [
            "# Headroom of choosing a fixed controller per task",
            "",
            "Benefits (%) over the all-human baseline, scored as `mrmel-sb3 compare` does. An oracle takes per task,",
            "penetration and seed the controller of lower CO2 per vehicle, from the evaluation's own outcome: an",
            "upper bound for a selector of those controllers, not a method.",
            "",
            *lines,
            "",
            "Command: `python research/benchmarks/pool_headroom.py "
            + " ".join(sys.argv[1:] if argv is None else argv)
            + "`",
            "",
        ]
    )
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(report, encoding="utf-8")
    print(report)


if __name__ == "__main__":
    main()
