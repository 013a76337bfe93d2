"""benchmarks/intersectionzoo_parity.py: its pure helpers (no SUMO run, no IntersectionZoo checkout)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import pytest
from helpers_envs import load_script

ROOT = Path(__file__).resolve().parents[1]


def _module() -> Any:
    return load_script(ROOT / "benchmarks" / "intersectionzoo_parity.py")


def _row(env: str, task: str, seed: int, throughput: float, co2: float, condition: str = "all_human") -> dict:
    return {"env": env, "task": task, "seed": seed, "condition": condition, "throughput": throughput, "co2": co2}


def test_control_region_is_izs_main_lanes() -> None:
    p = _module()
    for lane in ("A2TL_0", "A2TL_intern_1", "TL2C_0", ":TL_3_0", ":A_0_0"):
        assert p.in_control_region(lane), lane
    for lane in ("AB2A_0", "AA2A_1", "A2TLX_0"):
        assert not p.in_control_region(lane), lane


def test_totals_are_sums_of_seed_means_and_excluded_tasks_stay_out() -> None:
    p = _module()
    rows = [
        _row("ours", "t1", 0, 10, 100.0),
        _row("ours", "t1", 1, 12, 110.0),
        _row("intersectionzoo", "t1", 0, 10, 100.0),
        _row("intersectionzoo", "t1", 1, 10, 100.0),
        _row("ours", "t2", 0, 20, 50.0),
        _row("intersectionzoo", "t2", 0, 20, 100.0),
        _row("ours", "t3", 0, 99, 1.0),
        _row("intersectionzoo", "t3", 0, 1, 1.0),
        _row("ours", "t4", 0, 5, math.nan),  # no IZ row: not compared
    ]
    res = p.compare_envs(rows, ["t1", "t2", "t3", "t4"], ["all_human"], ["throughput", "co2"],
                         excluded={"t3": "zip bug"}, n_boot=200)  # fmt: skip
    by = {(r["task"], r["metric"]): r for r in res}
    assert ("t4", "throughput") not in by
    assert by[("t1", "throughput")]["ours"] == 11 and by[("t1", "throughput")]["ratio_minus_1"] == pytest.approx(0.1)
    assert by[("t3", "throughput")]["excluded"] == "zip bug"
    total = by[("TOTAL", "throughput")]
    assert (total["ours"], total["iz"]) == (31, 30)  # t3 left out
    assert total["ratio_minus_1"] == pytest.approx(1 / 30)
    assert total["ci_low"] <= total["ratio_minus_1"] <= total["ci_high"]
    co2 = by[("TOTAL", "co2")]
    assert co2["ratio_minus_1"] == pytest.approx((105 + 50) / 200 - 1)
    # one seed per env on t2: its bootstrap has no spread
    assert by[("t2", "co2")]["ci_low"] == by[("t2", "co2")]["ci_high"] == pytest.approx(-0.5)
    assert "**TOTAL**" in p.markdown_table(res, "TOTAL")


def test_exclusions_name_hash_dependent_shares_and_the_zip_bug() -> None:
    p = _module()
    flags = [
        {"task": "a", "iz_vph_per_lane": "300", "iz_shares": "B:0.1;C:0.8;D:0.1", "pythonhashseed": "0"},
        {"task": "a", "iz_vph_per_lane": "300", "iz_shares": "B:0.8;C:0.1;D:0.1", "pythonhashseed": "1"},
        {"task": "b", "iz_vph_per_lane": "217.5", "iz_shares": "A:0.1;B:0.9", "pythonhashseed": "0"},
        {"task": "c", "iz_vph_per_lane": "900", "iz_shares": "A:1.0", "pythonhashseed": "0"},
    ]
    out = p.exclusions(flags, {"a": 300.0, "b": 400.0, "c": 900.0})
    assert set(out) == {"a", "b"}
    assert "PYTHONHASHSEED" in out["a"] and "zip bug" in out["b"]
