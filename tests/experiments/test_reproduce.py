"""``mrmel-sb3 reproduce`` and ``quickstart`` end to end on a tiny budget (real SUMO)."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest

from mrmel_sb3.experiments.cli import main
from mrmel_sb3.experiments.compare import compare, read_rows, table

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
    args = [
        "reproduce",
        "--budget",
        "128",
        "--methods",
        "glosa",
        "mrmel",
        "--out",
        str(tmp_path / "results"),
        "--runs",
        str(tmp_path / "runs"),
    ]
    for item in TINY:
        args += ["--set", item]
    assert main(args) == 0
    results = tmp_path / "results"
    table_md = (results / "table.md").read_text()
    assert "| glosa |" in table_md and "| mrmel |" in table_md  # IDM is the baseline, not a row
    assert table_md.index("| glosa |") < table_md.index("| mrmel |")  # the paper's row order
    # The table is what compare() computes from the evaluation CSVs that were written (nothing else).
    csvs = sorted((results / "eval").glob("*.csv"))
    assert [p.stem for p in csvs] == ["glosa", "idm", "mrmel"]
    expected = compare(read_rows(csvs))
    assert len(expected) == 2 * 2  # (glosa, mrmel) × penetrations (0.3, 1.0)
    with (results / "table.csv").open(newline="") as fh:
        written = list(csv.DictReader(fh))
    assert [(r["method"], r["city"], float(r["penetration"])) for r in written] == list(expected)
    for row, benefit in zip(written, expected.values()):
        for column, value in (
            ("emission_benefit_pct", benefit.emission),
            ("emission_ci95", benefit.emission_ci),
            ("throughput_benefit_pct", benefit.throughput),
            ("throughput_ci95", benefit.throughput_ci),
        ):
            assert row[column] == f"{value:.4f}", (row, column)
        assert (int(row["n_scenarios"]), int(row["n_seeds"])) == (benefit.n_scenarios, benefit.n_seeds) == (2, 1)
    header, body = table(expected)
    assert table_md.splitlines()[0] == "| " + " | ".join(header) + " |"
    assert table_md.splitlines()[2:] == ["| " + " | ".join(cells) + " |" for cells in body]
    from matplotlib import image

    for name in (
        "expert_usage_mrmel.png",
        "benefits_mrmel_100.png",
        "time_space_mrmel.png",
        "time_space_idm.png",
        "expert_usage.png",
        "learning_curves.png",
    ):
        pixels = image.imread(results / name)[..., :3]
        assert min(pixels.shape[:2]) >= 400  # a figure, at 120 dpi
        assert 0.02 < (pixels < 0.9).any(axis=-1).mean() < 0.9, name  # drawn on: not a blank canvas
    with (results / "eval" / "mrmel.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 2 * 2 * 1  # scenarios × penetrations (0.3, 1.0) × seeds
    readme = (results / "README.md").read_text()
    assert "Budget: 128 AV decisions of training per method" in readme and "seeds [0]" in readme
    # --budget counts AV decisions: the run spent them and stopped at the end of the rollout that did
    done = json.loads((tmp_path / "runs" / "mrmel" / "done.json").read_text())
    assert 128 <= done["av_decisions"] < 128 + 32 * 4 and done["num_timesteps"] % (32 * 4) == 0
    # expert usage at evaluation, by scenario feature; the curve of the held-out evaluations during training
    with (results / "expert_usage.csv").open() as fh:
        usage = list(csv.DictReader(fh))
    assert {r["feature"] for r in usage} == {"all", "demand", "speed_limit", "cycle"}
    with (tmp_path / "runs" / "mrmel" / "eval_curve.csv").open() as fh:
        curve = list(csv.DictReader(fh))
    final = json.loads((tmp_path / "runs" / "mrmel" / "done.json").read_text())["av_decisions"]
    # evaluations every budget/2 decisions (here one rollout spent more than half): the last one is the final policy
    assert len(curve) >= 2 and len(curve) % 2 == 0 and {int(r["av_decisions"]) for r in curve[-2:]} == {final}
    # Run again: everything is kept (nothing retrained, nothing re-evaluated).
    stamp = (tmp_path / "runs" / "mrmel" / "model.zip").stat().st_mtime_ns
    capsys.readouterr()
    assert main(args) == 0
    assert "[mrmel] trained already" in capsys.readouterr().out
    assert (tmp_path / "runs" / "mrmel" / "model.zip").stat().st_mtime_ns == stamp


def test_reproduce_train_seeds_pool_into_one_cell(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """``--train-seeds 2``: a second, independently trained MRMEL whose rows pool with the first's."""
    monkeypatch.setenv("MRMEL_SB3_CACHE", str(tmp_path / "cache"))
    args = [
        "reproduce",
        "--budget",
        "64",
        "--methods",
        "mrmel",
        "--train-seeds",
        "2",
        "--seeded-methods",
        "mrmel",
        "--out",
        str(tmp_path / "results"),
        "--runs",
        str(tmp_path / "runs"),
    ]
    for item in [*TINY, "train.eval_freq=0"]:
        args += ["--set", item]
    assert main(args) == 0
    assert (tmp_path / "runs" / "mrmel_s1" / "done.json").is_file()
    with (tmp_path / "results" / "eval" / "mrmel_s1.csv").open() as fh:
        assert {r["model_seed"] for r in csv.DictReader(fh)} == {"1"}
    with (tmp_path / "results" / "table.csv").open(newline="") as fh:
        cells = list(csv.DictReader(fh))
    assert {int(r["n_seeds"]) for r in cells} == {2}  # (model seed, traffic seed) replicates: 2 models x 1 seed
    assert "Training runs per learned method: mrmel 2" in (tmp_path / "results" / "README.md").read_text()
    bad = [a if a != "mrmel" or i != args.index("--seeded-methods") + 1 else "nope" for i, a in enumerate(args)]
    assert main(bad) == 2  # a seeded method that is not reproduced: one-line error


def test_reproduce_bad_method_is_one_line(tmp_path: Path, capsys) -> None:
    assert main(["reproduce", "--methods", "nope", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("mrmel-sb3: error: --methods: no config") and "\n" not in err


def test_quickstart_prints_a_benefit_table(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys) -> None:
    monkeypatch.setenv("MRMEL_SB3_CACHE", str(tmp_path / "cache"))
    assert main(["quickstart", "--timesteps", "256", "--out", str(tmp_path / "qs")]) == 0
    out = capsys.readouterr().out
    assert "Benefit over all-human driving" in out and "AVs left to SUMO" in out
    assert (tmp_path / "qs" / "run" / "model.zip").is_file()
    # The printed cells are what compare() computes from the evaluation CSVs the quick start wrote.
    csvs = [tmp_path / "qs" / f"eval_{m}.csv" for m in ("idm", "mrmel", "sumo")]
    header, body = table(compare(read_rows(csvs)))
    rows = {row[0]: row for row in body}
    assert set(rows) == {"mrmel", "sumo"} and len(header) == 1 + 2 * 2  # 30 % and 100 %: Emis., Thr.
    printed = out.split("before any controller:", 1)[1].splitlines()[2:6]
    expected = [f"  {name:40s} {rows['mrmel'][i]:>16s} {rows['sumo'][i]:>18s}" for i, name in enumerate(header[1:], 1)]
    assert printed == expected


def test_quickstart_banner_names_the_split_of_its_training_tasks() -> None:
    """The training tasks come from the train split; the held-out ones from env.eval_split (test)."""
    from mrmel_sb3.experiments.config import load_config
    from mrmel_sb3.experiments.reproduce import quickstart_banner
    from mrmel_sb3.experiments.runs import default_configs_dir

    path = default_configs_dir() / "quickstart.yaml"
    banner = quickstart_banner(load_config(path), path)
    assert "trained on 16 tasks from the train split of salt-lake-city (approach tasks)" in banner
    assert "evaluated on 4 held-out tasks from its test split" in banner
    assert ":test tasks" not in banner  # the evaluation rows' source, which names the held-out split
    validation = quickstart_banner(load_config(path, ["env.eval_split=validation"]), path)
    assert "from its validation split" in validation and "from the train split" in validation


def test_default_methods_are_the_papers_table_and_variants_are_opt_in() -> None:
    from mrmel_sb3.experiments.reproduce import VARIANTS, reproduce_methods

    default = reproduce_methods(None)
    assert default[0] == "idm" and {"sumo", "glosa", "mrtl", "mrmel_paper", "mrmel"} <= set(default)
    assert not set(VARIANTS) & set(default)
    assert reproduce_methods(None, variants=True) == [*default, *VARIANTS]
    assert reproduce_methods(["mrmel", "idm"]) == ["idm", "mrmel"]  # the baseline first, once
