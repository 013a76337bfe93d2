"""The Table 1 arithmetic of ``mrmel-sb3 compare`` on hand-made CSVs."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import pytest

from mrmel_sb3.experiments.compare import compare, read_rows, table, write_table

COLUMNS = ["method", "city", "penetration", "scenario", "seed", "co2_per_vehicle", "throughput"]


def write_csv(path: Path, rows: list[tuple]) -> Path:
    with path.open("w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(COLUMNS)
        writer.writerows(rows)
    return path


def test_ratio_of_sums_not_mean_of_percentages(tmp_path: Path) -> None:
    rows = [
        ("idm", "slc", 0.0, "s0", 0, 100.0, 10),
        ("idm", "slc", 0.0, "s1", 0, 300.0, 20),
        ("mrmel", "slc", 0.3, "s0", 0, 50.0, 10),  # 50 % on s0
        ("mrmel", "slc", 0.3, "s1", 0, 270.0, 21),  # 10 % on s1
    ]
    result = compare(read_rows([write_csv(tmp_path / "a.csv", rows)]))
    b = result[("mrmel", "slc", 0.3)]
    # (400 - 320) / 400 = 20 %, whereas the mean of per-scenario percentages would be 30 %.
    assert b.emission == pytest.approx(20.0)
    assert b.throughput == pytest.approx(100.0 * (31 - 30) / 30)
    # One replicate: no interval (NaN), printed as n/a rather than a misleading ± 0.
    assert b.n_scenarios == 2 and b.n_seeds == 1 and b.n_zeroed == 0
    assert math.isnan(b.emission_ci) and math.isnan(b.throughput_ci)
    _, body = table(result)
    assert body == [["mrmel", "20.00 ± n/a", f"{100 / 30:.2f} ± n/a"]]


def test_throughput_rule_gives_no_emission_credit(tmp_path: Path) -> None:
    rows = [
        ("idm", "slc", 0.0, "s0", 0, 100.0, 10),
        ("idm", "slc", 0.0, "s1", 0, 200.0, 20),
        ("glosa", "slc", 1.0, "s0", 0, 90.0, 10),  # same throughput: credit 10 g
        ("glosa", "slc", 1.0, "s1", 0, 150.0, 19),  # lost throughput: counts as 200 g
    ]
    b = compare(read_rows([write_csv(tmp_path / "a.csv", rows)]))[("glosa", "slc", 1.0)]
    assert b.emission == pytest.approx(100.0 * (300 - 290) / 300)
    assert b.throughput == pytest.approx(100.0 * (29 - 30) / 30)
    assert b.n_zeroed == 1


def test_episodes_averaged_before_throughput_rule(tmp_path: Path) -> None:
    # Two model seeds on s0: one loses throughput (9 < 10), the other gains (12). Their mean (10.5) does not
    # lose throughput, so the scenario keeps its emission credit; scoring each episode alone would zero one.
    rows = [
        ("idm", "slc", 0.0, "s0", 0, 100.0, 10, 0),
        ("m", "slc", 1.0, "s0", 0, 80.0, 9, 0),
        ("m", "slc", 1.0, "s0", 0, 60.0, 12, 1),
    ]
    path = tmp_path / "a.csv"
    with path.open("w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow([*COLUMNS, "model_seed"])
        writer.writerows(rows)
    b = compare(read_rows([path]))[("m", "slc", 1.0)]
    assert b.emission == pytest.approx(30.0) and b.n_zeroed == 0
    assert b.throughput == pytest.approx(5.0)
    # (model seed, traffic seed) pairs are the replicates: model seed 0 alone is zeroed (0 %), model seed 1 gives 40 %.
    assert b.n_seeds == 2 and b.n_scenarios == 1
    assert b.emission_ci == pytest.approx(12.706 * math.sqrt(800.0) / math.sqrt(2), rel=1e-3)


def test_every_scenario_zeroed_is_labelled(tmp_path: Path) -> None:
    rows = [("idm", "slc", 0.0, "s0", 0, 100.0, 10), ("m", "slc", 1.0, "s0", 0, 50.0, 9)]
    results = compare(read_rows([write_csv(tmp_path / "a.csv", rows)]))
    assert results[("m", "slc", 1.0)].n_zeroed == 1 and results[("m", "slc", 1.0)].emission == 0.0
    assert table(results)[1][0][1] == "0.00 (throughput rule)"


def test_rows_with_other_settings_are_refused(tmp_path: Path) -> None:
    path = tmp_path / "a.csv"
    with path.open("w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow([*COLUMNS, "horizon"])
        writer.writerows([("idm", "slc", 0.0, "s0", 0, 100.0, 10, 100), ("m", "slc", 1.0, "s0", 0, 90.0, 10, 300)])
    with pytest.raises(
        ValueError, match=r"'m' rows were evaluated with other settings than the baseline's \(horizon=300"
    ):
        compare(read_rows([path]))


def test_confidence_interval_over_seeds_and_episode_mean(tmp_path: Path) -> None:
    rows = []
    for seed, e in ((0, 90.0), (1, 80.0), (2, 70.0)):
        rows.append(("idm", "slc", 0.0, "s0", seed, 100.0, 10))
        rows.append(("m", "slc", 1.0, "s0", seed, e - 5, 10))  # two episodes averaging to e
        rows.append(("m", "slc", 1.0, "s0", seed, e + 5, 10))
    b = compare(read_rows([write_csv(tmp_path / "a.csv", rows)]))[("m", "slc", 1.0)]
    assert b.emission == pytest.approx(20.0)
    # per-seed benefits 10, 20, 30: std 10, t(2) = 4.303 -> 4.303 * 10 / sqrt(3)
    assert b.emission_ci == pytest.approx(4.303 * 10 / 3**0.5, rel=1e-3)
    assert b.n_seeds == 3


def test_table_layout_and_files(tmp_path: Path) -> None:
    rows = [
        ("idm", "slc", 0.0, "s0", 0, 100.0, 10),
        ("idm", "atl", 0.0, "s0", 0, 100.0, 10),
        ("mrmel", "slc", 0.3, "s0", 0, 90.0, 11),
        ("mrmel", "slc", 1.0, "s0", 0, 80.0, 12),
        ("mrmel", "atl", 0.3, "s0", 0, 95.0, 10),
        ("glosa", "slc", 0.3, "s0", 0, 99.0, 10),
    ]
    results = compare(read_rows([write_csv(tmp_path / "a.csv", rows)]))
    header, body = table(results)
    assert header[0] == "method" and len(header) == 1 + 2 * 3
    assert [row[0] for row in body] == ["glosa", "mrmel"]
    assert body[0].count("") == 4 and "" not in body[1]  # glosa has only slc 30 %: other cells stay empty
    csv_path, md_path = write_table(results, tmp_path / "out")
    assert csv_path.read_text().count("\n") == 5 and md_path.read_text().startswith("| method")


@pytest.mark.parametrize(
    ("rows", "match"),
    [
        ([("m", "slc", 1.0, "s0", 0, 1.0, 1)], "no rows of the baseline"),
        (
            [("idm", "slc", 0.0, "s0", 0, 1.0, 1), ("m", "slc", 1.0, "s9", 0, 1.0, 1)],
            r"no rows for 1 \(scenario, seed\) pairs of the method, e.g. \('s9', 0\)",
        ),
        (
            [
                ("idm", "slc", 0.0, "s0", 0, 1.0, 1),
                ("m", "slc", 1.0, "s0", 0, 1.0, 1),
                ("m", "slc", 1.0, "s0", 1, 1.0, 1),
            ],
            r"no rows for 1 \(scenario, seed\) pairs of the method, e.g. \('s0', 1\)",
        ),
        ([("idm", "slc", 0.0, "s0", 0, "abc", 1)], "co2_per_vehicle='abc' is not a number"),
        ([("idm", "slc", 0.0, "s0", 0, -1, 1)], "must be finite >= 0"),
    ],
)
def test_bad_input(tmp_path: Path, rows: list[tuple], match: str) -> None:
    with pytest.raises(ValueError, match=match) as err:
        compare(read_rows([write_csv(tmp_path / "a.csv", rows)]))
    assert "\n" not in str(err.value)


def test_missing_columns(tmp_path: Path) -> None:
    path = tmp_path / "bad.csv"
    path.write_text("method,city\nidm,slc\n")
    with pytest.raises(ValueError, match="lacks columns"):
        read_rows([path])


def test_no_completed_vehicle_nan_emission(tmp_path: Path) -> None:
    rows = [
        ("idm", "slc", 0.0, "s0", 0, 100.0, 10),
        ("idm", "slc", 0.0, "s1", 0, "nan", 0),  # nobody completed in the baseline: no emission comparison
        ("m", "slc", 1.0, "s0", 0, "nan", 0),  # nobody completed: counts as the baseline's emission
        ("m", "slc", 1.0, "s1", 0, 50.0, 3),
    ]
    b = compare(read_rows([write_csv(tmp_path / "a.csv", rows)]))[("m", "slc", 1.0)]
    assert b.emission == pytest.approx(0.0)
    assert b.throughput == pytest.approx(100.0 * (3 - 10) / 10)
