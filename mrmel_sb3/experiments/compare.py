"""The paper's Table 1 from per-scenario evaluation CSVs, computed as IntersectionZoo does.

For each method, city/profile and penetration, against the baseline (everyone a human IDM driver) on
the same scenarios and seeds:

- a scenario's episodes (traffic seeds, and independently trained models: the ``model_seed`` column) are
  averaged first, for the method and for the baseline;
- then, per scenario, where the method's mean throughput is below the baseline's, its emission counts as
  the baseline's (0 % emission benefit there: IntersectionZoo's throughput rule);
- emission benefit ``= (Σ e_IDM − Σ e_method) / Σ e_IDM`` and throughput benefit
  ``= (Σ thr_method − Σ thr_IDM) / Σ thr_IDM``: aggregate ratios of sums over scenarios, not means of
  per-scenario percentages;
- the ± is a 95 % Student-t half-width over the replicates, a replicate being one (model seed, traffic seed)
  pair scored alone the same way; with one replicate there is no interval and the table prints ``n/a``.

Rows are only compared when their settings agree (horizon, warm-up, step length, slots, scenario source:
the ``settings_hash`` column of :mod:`~mrmel_sb3.experiments.evaluation`); a 100 s baseline against a
300 s method is refused instead of printed.

Columns read from the CSVs: ``method, city, penetration, scenario, seed, co2_per_vehicle, throughput``
(``model_seed`` and the settings columns when present; extra columns are ignored).
"""

from __future__ import annotations

import csv
import math
from collections import defaultdict
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

from mrmel_sb3.experiments.evaluation import SETTINGS_FIELDS, _setting

REQUIRED_COLUMNS = ("method", "city", "penetration", "scenario", "seed", "co2_per_vehicle", "throughput")

# Two-sided 95 % Student-t quantiles by degrees of freedom (df > 30 uses the normal 1.96).
_T95 = {
    1: 12.706,
    2: 4.303,
    3: 3.182,
    4: 2.776,
    5: 2.571,
    6: 2.447,
    7: 2.365,
    8: 2.306,
    9: 2.262,
    10: 2.228,
    11: 2.201,
    12: 2.179,
    13: 2.160,
    14: 2.145,
    15: 2.131,
    16: 2.120,
    17: 2.110,
    18: 2.101,
    19: 2.093,
    20: 2.086,
    21: 2.080,
    22: 2.074,
    23: 2.069,
    24: 2.064,
    25: 2.060,
    26: 2.056,
    27: 2.052,
    28: 2.048,
    29: 2.045,
    30: 2.042,
}


@dataclass(frozen=True)
class Benefit:
    """One cell pair of the table: emission and throughput benefit in percent, with 95 % half-widths.

    :param emission: emission benefit (%)
    :param emission_ci: its 95 % half-width (NaN with one replicate)
    :param throughput: throughput benefit (%)
    :param throughput_ci: its 95 % half-width (NaN with one replicate)
    :param n_scenarios: scenarios compared
    :param n_seeds: replicates, (model seed, traffic seed) pairs
    :param n_zeroed: scenarios whose emission counts as the baseline's (throughput rule)
    """

    emission: float
    emission_ci: float
    throughput: float
    throughput_ci: float
    n_scenarios: int
    n_seeds: int
    n_zeroed: int = 0


Row = dict[str, str]
Key = tuple[str, int, int]  # (scenario, model seed, traffic seed)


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
    """(scenario, model seed, traffic seed) -> (mean co2 per vehicle, mean throughput) over the rows' episodes.

    :param rows: evaluation rows
    """
    acc: dict[Key, list[tuple[float, float]]] = defaultdict(list)
    for row in rows:
        key = (row["scenario"], int(row.get("model_seed") or 0), int(row["seed"]))
        acc[key].append((float(row["co2_per_vehicle"]), float(row["throughput"])))
    return {k: (sum(e for e, _ in v) / len(v), sum(t for _, t in v) / len(v)) for k, v in acc.items()}


def _ci95(values: Sequence[float]) -> float:
    n = len(values)
    if n < 2:
        return math.nan
    mean = sum(values) / n
    std = math.sqrt(sum((v - mean) ** 2 for v in values) / (n - 1))
    return _T95.get(n - 1, 1.96) * std / math.sqrt(n)


def _nanmean(values: Sequence[float]) -> float:
    finite = [v for v in values if not math.isnan(v)]
    return sum(finite) / len(finite) if finite else math.nan


def no_emission_credit(e_method: float, t_method: float, t_base: float) -> bool:
    """IntersectionZoo's throughput rule: whether a method gets no emission credit on a scenario, because it
    loses throughput there or completes no vehicle.

    :param e_method: the method's CO2 per vehicle on the scenario (NaN: no vehicle completed)
    :param t_method: the method's throughput
    :param t_base: the baseline's throughput
    """
    return t_method < t_base or math.isnan(e_method)


def scored_emission(e_method: float, t_method: float, e_base: float, t_base: float) -> float:
    """A method's emission on one scenario as the aggregate counts it: the baseline's where
    :func:`no_emission_credit`, its own otherwise.

    :param e_method: the method's CO2 per vehicle on the scenario (NaN: no vehicle completed)
    :param t_method: the method's throughput
    :param e_base: the baseline's CO2 per vehicle
    :param t_base: the baseline's throughput
    """
    return e_base if no_emission_credit(e_method, t_method, t_base) else e_method


def aggregate_benefit(method: dict[Key, tuple[float, float]], baseline: dict[Key, tuple[float, float]]) -> Benefit:
    """Benefit of one method against the baseline (see the module docstring for the protocol).

    :param method: (scenario, model seed, traffic seed) -> (co2 per vehicle, throughput) of the method
    :param baseline: the same for the baseline (its model seed is ignored: it matches by traffic seed)
    """
    base: dict[tuple[str, int], tuple[float, float]] = {}
    for (scenario, _, seed), value in baseline.items():
        base.setdefault((scenario, seed), value)
    if not method:
        raise ValueError("compare: the method has no rows; evaluate it first")
    missing = sorted({(sc, seed) for sc, _, seed in method} - set(base))
    if missing:
        # Scoring only the shared pairs would quietly compare different scenario sets.
        raise ValueError(
            f"compare: the baseline has no rows for {len(missing)} (scenario, seed) pairs of the method, e.g. "
            f"{missing[0]}; evaluate the baseline on the same scenarios and seeds (same --config)"
        )

    def score(keys: Sequence[Key]) -> tuple[float, float, int, int]:
        """(emission %, throughput %, scenarios, zeroed) of the method's rows ``keys``, averaged per scenario."""
        by_scenario: dict[str, list[Key]] = defaultdict(list)
        for k in keys:
            by_scenario[k[0]].append(k)
        e_base = e_method = t_base = t_method = 0.0
        zeroed = 0
        for scenario, ks in by_scenario.items():
            seeds = sorted({k[2] for k in ks})
            e_m = _nanmean([method[k][0] for k in ks])
            t_m = sum(method[k][1] for k in ks) / len(ks)
            e_b = _nanmean([base[(scenario, s)][0] for s in seeds])
            t_b = sum(base[(scenario, s)][1] for s in seeds) / len(seeds)
            t_base += t_b
            t_method += t_m
            if math.isnan(e_b):  # the baseline completed no vehicle here: no emission to compare against
                continue
            credit = not no_emission_credit(e_m, t_m, t_b)
            zeroed += not credit
            e_base += e_b
            e_method += e_m if credit else e_b
        emission = 100.0 * (e_base - e_method) / e_base if e_base > 0 else 0.0
        throughput = 100.0 * (t_method - t_base) / t_base if t_base > 0 else 0.0
        return emission, throughput, len(by_scenario), zeroed

    keys = sorted(method)
    emission, throughput, n_scenarios, n_zeroed = score(keys)
    replicates = sorted({(m, s) for _, m, s in keys})
    per_rep = [score([k for k in keys if (k[1], k[2]) == r]) for r in replicates]
    return Benefit(
        emission=emission,
        emission_ci=_ci95([e for e, *_ in per_rep]),
        throughput=throughput,
        throughput_ci=_ci95([t for _, t, *_ in per_rep]),
        n_scenarios=n_scenarios,
        n_seeds=len(replicates),
        n_zeroed=n_zeroed,
    )


def _check_settings(method: str, rows: Sequence[Row], base_rows: Sequence[Row]) -> None:
    """Refuse a comparison of rows evaluated with different settings (horizon, slots, scenario source...)."""

    def settings(rs: Sequence[Row]) -> set[tuple[str, ...]]:
        # rows of CSVs written before a setting was recorded read "" there; "sumo" was the only emission model
        return {
            tuple(_setting(r.get(f) or ("sumo" if f == "emission_model" else "")) for f in SETTINGS_FIELDS) for r in rs
        }

    mine, theirs = settings(rows), settings(base_rows)
    if len(mine) > 1 or mine != theirs:

        def show(values: set[tuple[str, ...]]) -> str:
            return "; ".join(", ".join(f"{f}={v}" for f, v in zip(SETTINGS_FIELDS, t)) for t in sorted(values))

        raise ValueError(
            f"compare: {method!r} rows were evaluated with other settings than the baseline's ({show(mine)} vs "
            f"{show(theirs)}); evaluate both with the same config"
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
        _check_settings(method, group, base_by_city[city])
        out[(method, city, penetration)] = aggregate_benefit(mean_by_key(group), mean_by_key(base_by_city[city]))
    return out


#: Row order of the paper's Table 1 (other methods follow, alphabetically).
PAPER_ORDER = (
    "idm",
    "sumo",
    "glosa",
    "multitask",
    "mrtl",
    "rrl_idm",
    "rrl_const_acc",
    "rrl_const_dec",
    "mrmel_paper",
    "mrmel",
    "mrmel_soft",
)


def table(results: dict[tuple[str, str, float], Benefit]) -> tuple[list[str], list[list[str]]]:
    """Table 1 layout: rows = methods (the paper's order), columns = city × penetration × (Emis. ↑, Thr. ↑).

    :param results: output of :func:`compare`
    :return: header and rows of formatted cells (``"6.31 ± 0.40"``, percent; ``"6.31 ± n/a"`` with one
        replicate; ``"0.00 (throughput rule)"`` when the rule zeroed every scenario)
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
            cells += ["", ""] if b is None else [_emission_cell(b), _cell(b.throughput, b.throughput_ci)]
        body.append(cells)
    return header, body


def _cell(value: float, ci: float) -> str:
    return f"{value:.2f} ± n/a" if math.isnan(ci) else f"{value:.2f} ± {ci:.2f}"


def _emission_cell(b: Benefit) -> str:
    if b.n_scenarios and b.n_zeroed == b.n_scenarios:
        return f"{b.emission:.2f} (throughput rule)"
    return _cell(b.emission, b.emission_ci)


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
        writer.writerow(
            [
                "method",
                "city",
                "penetration",
                "emission_benefit_pct",
                "emission_ci95",
                "throughput_benefit_pct",
                "throughput_ci95",
                "n_scenarios",
                "n_seeds",
                "n_zeroed",
            ]
        )
        for (method, city, pen), b in results.items():
            writer.writerow(
                [
                    method,
                    city,
                    pen,
                    f"{b.emission:.4f}",
                    f"{b.emission_ci:.4f}",
                    f"{b.throughput:.4f}",
                    f"{b.throughput_ci:.4f}",
                    b.n_scenarios,
                    b.n_seeds,
                    b.n_zeroed,
                ]
            )
    md_path = out_dir / f"{stem}.md"
    md_path.write_text(markdown(results))
    return csv_path, md_path


def markdown(results: dict[tuple[str, str, float], Benefit]) -> str:
    """The table as markdown text (what ``table.md`` holds).

    :param results: output of :func:`compare`
    """
    header, body = table(results)
    md = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    md += ["| " + " | ".join(row) + " |" for row in body]
    return "\n".join(md) + "\n"
