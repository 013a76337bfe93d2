"""The paper's Table 1 from per-scenario evaluation CSVs, computed as IntersectionZoo does.

For each method, city/profile and penetration, against the baseline (everyone a human IDM driver) on
the same scenarios and seeds:

- where the method's throughput on a (scenario, seed) is below the baseline's, its emission counts as
  the baseline's (0 % emission benefit there);
- emission benefit ``= (Σ e_IDM − Σ e_method) / Σ e_IDM`` and throughput benefit
  ``= (Σ thr_method − Σ thr_IDM) / Σ thr_IDM``: aggregate ratios of sums over scenarios, not means of
  per-scenario percentages;
- the headline pools every (scenario, seed) pair; the ± is a 95 % Student-t half-width over the
  per-seed aggregate benefits (0 when a single seed was run).

Columns read from the CSVs: ``method, city, penetration, scenario, seed, co2_per_vehicle,
throughput`` (extra columns are ignored). Several rows for the same key (episodes) are averaged first.
"""

from __future__ import annotations

import csv
import math
from collections import defaultdict
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

REQUIRED_COLUMNS = ("method", "city", "penetration", "scenario", "seed", "co2_per_vehicle", "throughput")

# Two-sided 95 % Student-t quantiles by degrees of freedom (df > 30 uses the normal 1.96).
_T95 = {1: 12.706, 2: 4.303, 3: 3.182, 4: 2.776, 5: 2.571, 6: 2.447, 7: 2.365, 8: 2.306, 9: 2.262, 10: 2.228,
        11: 2.201, 12: 2.179, 13: 2.160, 14: 2.145, 15: 2.131, 16: 2.120, 17: 2.110, 18: 2.101, 19: 2.093,
        20: 2.086, 21: 2.080, 22: 2.074, 23: 2.069, 24: 2.064, 25: 2.060, 26: 2.056, 27: 2.052, 28: 2.048,
        29: 2.045, 30: 2.042}  # fmt: skip


@dataclass(frozen=True)
class Benefit:
    """One cell pair of the table: emission and throughput benefit in percent, with 95 % half-widths."""

    emission: float
    emission_ci: float
    throughput: float
    throughput_ci: float
    n_scenarios: int
    n_seeds: int


Row = dict[str, str]
Key = tuple[str, int]  # (scenario, seed)


def read_rows(paths: Iterable[str | Path]) -> list[Row]:
    """Read evaluation CSVs, checking the columns.

    :param paths: CSV files written by ``mrmel-sb3 evaluate``
    :return: all rows
    """
    rows: list[Row] = []
    for path in paths:
        path = Path(path)
        if not path.is_file():
            raise ValueError(f"compare: CSV file {str(path)!r} does not exist")
        with path.open(newline="") as fh:
            reader = csv.DictReader(fh)
            missing = [c for c in REQUIRED_COLUMNS if c not in (reader.fieldnames or [])]
            if missing:
                raise ValueError(f"compare: {path} lacks columns {missing}; required: {list(REQUIRED_COLUMNS)}")
            for line, row in enumerate(reader, start=2):
                for col in ("penetration", "co2_per_vehicle", "throughput"):
                    try:
                        value = float(row[col])
                    except (TypeError, ValueError):
                        raise ValueError(f"compare: {path}:{line}: {col}={row[col]!r} is not a number") from None
                    # co2_per_vehicle is NaN when no vehicle completed: allowed, handled by aggregate_benefit.
                    nan_ok = col == "co2_per_vehicle" and math.isnan(value)
                    if not nan_ok and (not math.isfinite(value) or value < 0):
                        raise ValueError(f"compare: {path}:{line}: {col}={row[col]!r} is invalid; must be finite >= 0")
                rows.append(row)
    return rows


def mean_by_key(rows: Sequence[Mapping[str, str]]) -> dict[Key, tuple[float, float]]:
    """(scenario, seed) -> (mean co2 per vehicle, mean throughput) over the rows' episodes.

    :param rows: evaluation rows
    """
    acc: dict[Key, list[tuple[float, float]]] = defaultdict(list)
    for row in rows:
        acc[(row["scenario"], int(row["seed"]))].append((float(row["co2_per_vehicle"]), float(row["throughput"])))
    return {k: (sum(e for e, _ in v) / len(v), sum(t for _, t in v) / len(v)) for k, v in acc.items()}


def _ci95(values: Sequence[float]) -> float:
    n = len(values)
    if n < 2:
        return 0.0
    mean = sum(values) / n
    std = math.sqrt(sum((v - mean) ** 2 for v in values) / (n - 1))
    return _T95.get(n - 1, 1.96) * std / math.sqrt(n)


def aggregate_benefit(method: dict[Key, tuple[float, float]], baseline: dict[Key, tuple[float, float]]) -> Benefit:
    """Benefit of one method against the baseline on the (scenario, seed) pairs both have.

    :param method: (scenario, seed) -> (co2 per vehicle, throughput) of the method
    :param baseline: the same for the baseline
    """
    keys = sorted(set(method) & set(baseline))
    if not keys:
        raise ValueError("compare: the method and the baseline share no (scenario, seed) pair; evaluate both alike")
    missing = sorted(set(method) - set(baseline))
    if missing:
        # Scoring only the shared pairs would quietly compare different scenario sets.
        raise ValueError(
            f"compare: the baseline has no rows for {len(missing)} (scenario, seed) pairs of the method, e.g. "
            f"{missing[0]}; evaluate the baseline on the same scenarios and seeds (same --config)"
        )
    # Emission sums skip pairs where the baseline completed no vehicle (nothing to compare against).
    e_set = {k for k in keys if not math.isnan(baseline[k][0])}

    def method_emission(k: Key) -> float:
        # Throughput rule: a method that loses throughput on a scenario gets no emission credit there;
        # NaN (no completed vehicle) with the baseline's throughput means nothing completed either way.
        e, t = method[k]
        return baseline[k][0] if t < baseline[k][1] or math.isnan(e) else e

    def benefit(subset: Sequence[Key]) -> tuple[float, float]:
        e_subset = [k for k in subset if k in e_set]
        e_base = sum(baseline[k][0] for k in e_subset)
        e_method = sum(method_emission(k) for k in e_subset)
        t_base = sum(baseline[k][1] for k in subset)
        t_method = sum(method[k][1] for k in subset)
        emission = 100.0 * (e_base - e_method) / e_base if e_base > 0 else 0.0
        throughput = 100.0 * (t_method - t_base) / t_base if t_base > 0 else 0.0
        return emission, throughput

    emission, throughput = benefit(keys)
    seeds = sorted({s for _, s in keys})
    per_seed = [benefit([k for k in keys if k[1] == s]) for s in seeds]
    return Benefit(
        emission=emission,
        emission_ci=_ci95([e for e, _ in per_seed]),
        throughput=throughput,
        throughput_ci=_ci95([t for _, t in per_seed]),
        n_scenarios=len({sc for sc, _ in keys}),
        n_seeds=len(seeds),
    )


def compare(rows: Sequence[Row], baseline: str = "idm") -> dict[tuple[str, str, float], Benefit]:
    """Benefits of every method in every (city, penetration) against the baseline method's rows.

    The baseline's rows are matched by city, scenario and seed whatever their penetration (the
    baseline is everyone human).

    :param rows: evaluation rows (see :func:`read_rows`)
    :param baseline: method name of the baseline
    :return: (method, city, penetration) -> Benefit
    """
    by_group: dict[tuple[str, str, float], list[Row]] = defaultdict(list)
    base_by_city: dict[str, list[Row]] = defaultdict(list)
    for row in rows:
        if row["method"] == baseline:
            base_by_city[row["city"]].append(row)
        else:
            by_group[(row["method"], row["city"], float(row["penetration"]))].append(row)
    if not base_by_city:
        raise ValueError(f"compare: no rows of the baseline method {baseline!r}; evaluate it (mrmel-sb3 evaluate idm)")
    out: dict[tuple[str, str, float], Benefit] = {}
    for (method, city, penetration), group in sorted(by_group.items()):
        if city not in base_by_city:
            raise ValueError(f"compare: no baseline rows for city {city!r}; evaluate {baseline!r} there too")
        out[(method, city, penetration)] = aggregate_benefit(mean_by_key(group), mean_by_key(base_by_city[city]))
    return out


#: Row order of the paper's Table 1 (other methods follow, alphabetically).
PAPER_ORDER = ("idm", "glosa", "multitask", "mrtl", "rrl_idm", "rrl_const_acc", "rrl_const_dec", "mrmel", "mrmel_soft")


def table(results: dict[tuple[str, str, float], Benefit]) -> tuple[list[str], list[list[str]]]:
    """Table 1 layout: rows = methods (the paper's order), columns = city × penetration × (Emis. ↑, Thr. ↑).

    :param results: output of :func:`compare`
    :return: header and rows of formatted cells (``"6.31 ± 0.40"``, percent)
    """
    columns = sorted({(city, pen) for _, city, pen in results})
    rank = {m: i for i, m in enumerate(PAPER_ORDER)}
    methods = sorted({m for m, _, _ in results}, key=lambda m: (rank.get(m, len(rank)), m))
    header = ["method"]
    for city, pen in columns:
        header += [f"{city} {pen * 100:g}% Emis. ↑", f"{city} {pen * 100:g}% Thr. ↑"]
    body = []
    for method in methods:
        cells = [method]
        for city, pen in columns:
            b = results.get((method, city, pen))
            cells += ["" , ""] if b is None else [f"{b.emission:.2f} ± {b.emission_ci:.2f}", f"{b.throughput:.2f} ± {b.throughput_ci:.2f}"]  # fmt: skip
        body.append(cells)
    return header, body


def write_table(
    results: dict[tuple[str, str, float], Benefit], out_dir: str | Path, stem: str = "table"
) -> tuple[Path, Path]:
    """Write the table as CSV (numbers) and markdown (formatted cells).

    :param results: output of :func:`compare`
    :param out_dir: destination folder (created)
    :param stem: file name without extension
    :return: paths of the CSV and markdown files
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    csv_path = out_dir / f"{stem}.csv"
    with csv_path.open("w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(["method", "city", "penetration", "emission_benefit_pct", "emission_ci95", "throughput_benefit_pct",
                         "throughput_ci95", "n_scenarios", "n_seeds"])  # fmt: skip
        for (method, city, pen), b in results.items():
            writer.writerow([method, city, pen, f"{b.emission:.4f}", f"{b.emission_ci:.4f}", f"{b.throughput:.4f}",
                             f"{b.throughput_ci:.4f}", b.n_scenarios, b.n_seeds])  # fmt: skip
    header, body = table(results)
    md = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    md += ["| " + " | ".join(row) + " |" for row in body]
    md_path = out_dir / f"{stem}.md"
    md_path.write_text("\n".join(md) + "\n")
    return csv_path, md_path
