"""``mrmel-sb3 reproduce`` and ``quickstart`` end to end on a tiny budget (real SUMO)."""

from __future__ import annotations

import csv
from pathlib import Path

import pytest

from mrmel_sb3.cli import main

pytest.importorskip("libsumo")

TINY = [
    "env.horizon=90",
    "env.n_train_scenarios=2",
    "env.n_test_scenarios=2",
    "env.n_sims=1",
    "env.slots_per_sim=4",
    "ppo.n_steps=32",
    "ppo.batch_size=64",
    "ppo.n_epochs=1",
    "policy.net_arch=[16]",
    "evaluate.seeds=[0]",
]


def test_reproduce_writes_table_figures_and_resumes(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys) -> None:
    monkeypatch.setenv("MRMEL_SB3_CACHE", str(tmp_path / "cache"))
    args = ["reproduce", "--budget", "128", "--methods", "glosa", "mrmel", "--out", str(tmp_path / "results"),
            "--runs", str(tmp_path / "runs")]  # fmt: skip
    for item in TINY:
        args += ["--set", item]
    assert main(args) == 0
    results = tmp_path / "results"
    table = (results / "table.md").read_text()
    assert "| glosa |" in table and "| mrmel |" in table  # IDM is the baseline, not a row
    assert table.index("| glosa |") < table.index("| mrmel |")  # the paper's row order
    for name in ("expert_usage_mrmel.png", "benefits_mrmel_100.png", "time_space_mrmel.png", "time_space_idm.png"):
        assert (results / name).stat().st_size > 1000
    with (results / "eval" / "mrmel.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 2 * 2 * 1  # scenarios × penetrations (0.3, 1.0) × seeds
    readme = (results / "README.md").read_text()
    assert "Budget: 128 training timesteps" in readme and "seeds [0]" in readme
    # Run again: everything is kept (nothing retrained, nothing re-evaluated).
    stamp = (tmp_path / "runs" / "mrmel" / "model.zip").stat().st_mtime_ns
    capsys.readouterr()
    assert main(args) == 0
    assert "[mrmel] trained already" in capsys.readouterr().out
    assert (tmp_path / "runs" / "mrmel" / "model.zip").stat().st_mtime_ns == stamp


def test_reproduce_bad_method_is_one_line(tmp_path: Path, capsys) -> None:
    assert main(["reproduce", "--methods", "nope", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("mrmel-sb3: error: --methods: no config") and "\n" not in err


def test_quickstart_prints_a_benefit_table(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys) -> None:
    monkeypatch.setenv("MRMEL_SB3_CACHE", str(tmp_path / "cache"))
    assert main(["quickstart", "--timesteps", "256", "--out", str(tmp_path / "qs")]) == 0
    out = capsys.readouterr().out
    assert "MRMEL vs all-human driving" in out
    assert out.count("Emis. ↑") == 2 and out.count("Thr. ↑") == 2  # 30 % and 100 %
    assert (tmp_path / "qs" / "run" / "model.zip").is_file() and (tmp_path / "qs" / "eval_mrmel.csv").is_file()
