"""``plot curves``: learning curves from the runs' held-out evaluation CSVs."""

from __future__ import annotations

import csv

import matplotlib.image as mpimg
import pytest

from mrmel_sb3.experiments.cli import main
from mrmel_sb3.experiments.plots import read_curves

HEADER = [
    "method",
    "av_decisions",
    "timesteps",
    "penetration",
    "emission_benefit_pct",
    "throughput_benefit_pct",
    "n_scenarios",
]


def _run(folder, method: str, slope: float) -> None:
    folder.mkdir(parents=True)
    with (folder / "eval_curve.csv").open("w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(HEADER)
        for k in range(1, 5):
            for pen in (0.3, 1.0):
                writer.writerow([method, k * 1000, k * 3000, pen, slope * k * pen, -1 + 0.3 * k, 4])


def test_curves_are_drawn_for_every_run_and_penetration(tmp_path, capsys):
    _run(tmp_path / "a", "mrmel", 2.0)
    _run(tmp_path / "b", "mrtl", 1.0)
    (tmp_path / "no_eval").mkdir()  # a run without periodic evaluation is skipped
    rows = read_curves([tmp_path / "a", tmp_path / "b", tmp_path / "no_eval"])
    assert len(rows) == 16 and {r["run"] for r in rows} == {"a", "b"}
    out = tmp_path / "curves.png"
    assert main(["plot", "curves", str(tmp_path / "a"), str(tmp_path / "b"), "--out", str(out)]) == 0
    image = mpimg.imread(out)
    assert image.shape[0] > 500 and image.shape[1] > 1000
    assert image[..., :3].std() > 0.05  # not blank


def test_no_curve_is_a_clear_error(tmp_path):
    (tmp_path / "run").mkdir()
    with pytest.raises(ValueError, match=r"none of .* has an eval_curve\.csv; train with train\.eval_freq > 0"):
        read_curves([tmp_path / "run"])


def test_fixed_controllers_are_drawn_as_reference_lines(tmp_path):
    from mrmel_sb3.experiments.plots import plot_learning_curves

    _run(tmp_path / "a", "mrmel", 2.0)
    plain = mpimg.imread(plot_learning_curves([tmp_path / "a"], tmp_path / "plain.png"))
    refs = {("glosa", 0.3): (5.0, 2.0), ("glosa", 1.0): (7.0, 1.0), ("sumo", 1.0): (6.0, 3.0)}
    with_refs = mpimg.imread(plot_learning_curves([tmp_path / "a"], tmp_path / "refs.png", references=refs))
    assert plain.shape == with_refs.shape
    assert (abs(plain - with_refs) > 0.1).any()  # the dashed lines (and their legend) changed the picture


def test_colour_by_run_gives_each_run_of_a_method_its_colour(tmp_path, monkeypatch):
    from matplotlib import pyplot as plt

    from mrmel_sb3.experiments.plots import plot_learning_curves

    _run(tmp_path / "w30", "mrmel", 2.0)
    _run(tmp_path / "w300", "mrmel", 1.0)
    colours: dict[str, list] = {}
    closed = []
    monkeypatch.setattr(plt, "close", lambda fig: closed.append(fig))  # keep the figures to read their lines
    for by in ("method", "run"):
        plot_learning_curves([tmp_path / "w30", tmp_path / "w300"], tmp_path / f"{by}.png", colour_by=by)
        lines = [ln for ln in closed[-1].axes[0].get_lines() if ln.get_label().startswith("mrmel (")]
        colours[by] = [ln.get_color() for ln in lines]
    assert len(set(map(str, colours["method"]))) == 1  # training seeds of one method: one colour
    assert len(set(map(str, colours["run"]))) == 2  # a sweep: a colour per run
    with pytest.raises(ValueError, match="colour_by='x' is invalid"):
        plot_learning_curves([tmp_path / "w30"], tmp_path / "x.png", colour_by="x")


def test_flat_curve_files_of_the_committed_results_are_read(tmp_path, monkeypatch):
    """``results/*/runs/`` keeps each run's curve as ``<name>_eval_curve.csv``: files, or their folder."""
    from matplotlib import pyplot as plt

    for name, method, slope in (("mrmel", "mrmel", 2.0), ("mrmel_s1", "mrmel", 1.5), ("mrtl", "mrtl", 1.0)):
        _run(tmp_path / "tmp", method, slope)
        (tmp_path / "tmp" / "eval_curve.csv").rename(tmp_path / f"{name}_eval_curve.csv")
        (tmp_path / "tmp").rmdir()
    files = sorted(tmp_path.glob("*_eval_curve.csv"))
    assert {r["run"] for r in read_curves(files)} == {"mrmel", "mrmel_s1", "mrtl"}
    assert {r["run"] for r in read_curves([tmp_path])} == {"mrmel", "mrmel_s1", "mrtl"}  # the folder of them
    closed = []
    monkeypatch.setattr(plt, "close", lambda fig: closed.append(fig))
    assert main(["plot", "curves", str(tmp_path), "--out", str(tmp_path / "curves.png")]) == 0
    labels = {ln.get_label() for ln in closed[-1].axes[0].get_lines() if not ln.get_label().startswith("_")}
    # a run named as its method is labelled by the method alone, not "mrmel (mrmel)"
    assert labels == {"mrmel", "mrmel (mrmel_s1)", "mrtl"}


def _usage_rows(method: str, shares: str, n: int = 6) -> list[dict[str, str]]:
    rows = []
    for i in range(n):
        features = {"speed_limit": str(10 + i), "cycle": str(60 + i), "demand": str(300 + 50 * i)}
        for pen in ("0.3", "1.0"):
            rows.append({"method": method, "penetration": pen, "expert_shares": shares, "vehicles": "10", **features})
    return rows


def test_expert_shares_figure_draws_every_method_given(tmp_path, monkeypatch):
    """``plot expert-shares`` with the CSVs of two models draws both (it drew only the first)."""
    from matplotlib import pyplot as plt

    from mrmel_sb3.experiments.usage import expert_usage_table, plot_usage_by_feature

    rows = [*_usage_rows("mrmel", "glosa=0.7 idm=0.3"), *_usage_rows("mrtl", "glosa=1.0")]
    table = expert_usage_table(rows)
    closed = []
    monkeypatch.setattr(plt, "close", lambda fig: closed.append(fig))
    png = plot_usage_by_feature(table, tmp_path / "usage.png")
    titles = [ax.get_title() for ax in closed[-1].axes]
    assert any(t.startswith("mrmel: ") for t in titles) and any(t.startswith("mrtl: ") for t in titles)
    assert mpimg.imread(png).shape[0] == int(3.8 * 2 * 120)  # a row of panels per method
    legend = closed[-1].legends[0]
    assert [t.get_text() for t in legend.get_texts()] == ["glosa", "idm"]  # one entry per expert
    plot_usage_by_feature(table, tmp_path / "one.png", method="mrtl")
    assert {ax.get_title() for ax in closed[-1].axes} == {"all tasks", "demand (veh/h/lane)", "speed limit (m/s)",
                                                          "signal cycle (s)"}  # fmt: skip
    with pytest.raises(ValueError, match=r"method 'nope' is not in the table; allowed: \['mrmel', 'mrtl'\]"):
        plot_usage_by_feature(table, tmp_path / "x.png", method="nope")
