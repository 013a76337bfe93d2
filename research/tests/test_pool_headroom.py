"""research/benchmarks/pool_headroom.py: the per-task oracle of two fixed controllers, on committed evaluation CSVs."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
from helpers_envs import load_script

ROOT = Path(__file__).resolve().parents[2]
RESULTS = ROOT / "results" / "sweep-validation-32"


def _module():
    return load_script(ROOT / "research" / "benchmarks" / "pool_headroom.py")


def _row(scenario: str, co2: float, method: str) -> dict:
    return {"scenario": scenario, "penetration": "1.0", "seed": "0", "co2_per_vehicle": str(co2), "method": method}


def test_the_oracle_takes_the_lower_co2_per_task_and_counts_its_picks() -> None:
    ph = _module()
    a = [_row("s1", 100.0, "a"), _row("s2", 90.0, "a"), _row("s3", math.nan, "a")]
    b = [_row("s2", 95.0, "b"), _row("s1", 80.0, "b"), _row("s3", 70.0, "b")]
    rows, from_b = ph.oracle_rows(a, b, "oracle")
    assert [float(r["co2_per_vehicle"]) for r in rows] == [80.0, 90.0, 70.0]  # a NaN (no vehicle done) never wins
    assert from_b == 2 and {r["method"] for r in rows} == {"oracle"}
    with pytest.raises(ValueError, match="missing in the other"):
        ph.oracle_rows(a, b[:2], "oracle")


def test_report_on_the_committed_validation_csvs(tmp_path: Path) -> None:
    ph = _module()
    out = tmp_path / "report.md"
    ph.main(
        [
            "--baseline",
            str(RESULTS / "ref_idm.csv"),
            str(RESULTS / "ref_glosa.csv"),
            str(RESULTS / "ref_sumo.csv"),
            "--out",
            str(out),
        ]
    )
    table = {line.split("|")[1].strip(): line for line in out.read_text().splitlines() if line.startswith("| ")}
    glosa = float(table["glosa"].split("|")[4])
    oracle = float(table["oracle(glosa, sumo)"].split("|")[4])
    assert oracle >= glosa  # at 100 % AVs the per-task choice is at least as good as GLOSA's
    assert "of 64" in table["oracle(glosa, sumo)"]


def test_the_pool_oracle_of_three_is_at_least_every_pair(tmp_path: Path) -> None:
    ph = _module()
    out = tmp_path / "report.md"
    cap = ROOT / "research" / "benchmarks" / "results" / "control_path" / "glosa_as_cap.csv"
    ph.main(
        [
            "--baseline",
            str(RESULTS / "ref_idm.csv"),
            str(RESULTS / "ref_glosa.csv"),
            str(RESULTS / "ref_sumo.csv"),
            str(cap),
            "--out",
            str(out),
        ]
    )
    table = {line.split("|")[1].strip(): line for line in out.read_text().splitlines() if line.startswith("| ")}
    pool = table.pop("oracle(glosa, sumo, glosa_as_cap)")
    for col in (2, 4):  # emission benefit at 30 % and 100 % AVs
        best = max(float(line.split("|")[col]) for name, line in table.items() if name.startswith("oracle("))
        assert float(pool.split("|")[col]) >= best
