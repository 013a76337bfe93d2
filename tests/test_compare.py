"""The Table 1 arithmetic of ``mrmel-sb3 compare`` on hand-made CSVs."""

from __future__ import annotations

import csv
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
    assert b.n_scenarios == 2 and b.n_seeds == 1 and b.emission_ci == 0.0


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
        ([("idm", "slc", 0.0, "s0", 0, 1.0, 1), ("m", "slc", 1.0, "s9", 0, 1.0, 1)], "share no"),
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
