"""``mrmel-sb3 plot benefits``: the per-task benefit map (Figure 2) from the committed reproduction's CSVs."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from matplotlib.collections import LineCollection

from mrmel_sb3.experiments.citymap import read_city_roads, roads_source
from mrmel_sb3.experiments.cli import main as cli_main
from mrmel_sb3.experiments.compare import read_rows
from mrmel_sb3.experiments.plots import per_scenario_benefits

ROOT = Path(__file__).resolve().parents[2]
EVAL = ROOT / "results" / "reproduction" / "eval"
CSVS = [EVAL / "mrmel.csv", EVAL / "idm.csv"]


def cli(*args: object) -> int:
    return cli_main([str(a) for a in args])


def test_net_geometry_is_placed_at_the_intersection() -> None:
    roads = read_city_roads("salt-lake-city", intersections={"2"})
    (key,) = roads
    net = roads[key]
    assert key == "2" and net.segments and set(net.approaches) >= {"D"}
    # every approach path ends at the signal, which sits at the summary's position
    for path in net.approaches.values():
        np.testing.assert_allclose(path[-1][1], (net.longitude, net.latitude), atol=1e-9)
    # the legs are a few hundred metres long, not degrees
    far = max(abs(p[1] - net.latitude) * 111_132 for s in net.segments for p in s)
    assert 50 < far < 3000


def test_plot_benefits_draws_the_map_from_the_committed_reproduction(tmp_path: Path, figures: list) -> None:
    from matplotlib import image

    rows = read_rows(CSVS)
    assert roads_source(rows) == "salt-lake-city"
    out = tmp_path / "benefits.png"
    assert cli("plot", "benefits", *CSVS, "--method", "mrmel", "--penetration", "1", "--out", out) == 0
    pixels = image.imread(out)
    assert pixels.shape[0] > 500 and pixels.shape[1] > 1000 and pixels[..., :3].std() > 0.05
    (fig,) = figures
    expected = per_scenario_benefits([r for r in rows if r["method"] == "idm" or float(r["penetration"]) == 1.0],
                                     "mrmel")  # fmt: skip
    assert len(expected) == 8
    assert "mrmel" in fig._suptitle.get_text() and "100 % AVs" in fig._suptitle.get_text()
    maps = [ax for ax in fig.axes if ax.get_xlabel().startswith("longitude")]
    assert len(maps) == 2
    colorbars = [ax for ax in fig.axes if ax not in maps]
    assert sorted(ax.get_ylabel() for ax in colorbars) == ["emission benefit (%)", "throughput benefit (%)"]
    for ax, key in zip(maps, ("emission_benefit_pct", "throughput_benefit_pct"), strict=True):
        lines = [c for c in ax.collections if isinstance(c, LineCollection)]
        labels = {c.get_label() for c in lines}
        assert {"other intersections' nets", "evaluated intersections' nets", "evaluated approach"} <= labels
        assert sum(len(c.get_segments()) for c in lines) > 1000  # the city's 282 nets in the background
        (points,) = [c for c in ax.collections if not isinstance(c, LineCollection)]
        np.testing.assert_allclose(points.get_array(), [r[key] for r in expected])
        # diverging about 0
        assert points.norm.vmin == pytest.approx(-points.norm.vmax)
        assert points.get_cmap().name == "RdYlGn"
        # each marker within ~1 km of its intersection
        for (x, y), r in zip(points.get_offsets(), expected, strict=True):
            assert abs(y - float(r["latitude"])) * 111_132 < 1500
            assert abs(x - float(r["longitude"])) * 111_320 * math.cos(math.radians(y)) < 1500
        assert ax.get_aspect() == pytest.approx(1 / math.cos(math.radians(np.mean(ax.get_ylim()))), rel=1e-3)


def test_plot_benefits_without_roads_draws_positions(tmp_path: Path, figures: list) -> None:
    out = tmp_path / "benefits.png"
    assert cli("plot", "benefits", *CSVS, "--method", "mrmel", "--roads", "none", "--out", out) == 0
    (fig,) = figures
    ax = fig.axes[0]
    assert not [c for c in ax.collections if isinstance(c, LineCollection)]
    assert "every AV penetration pooled" in fig._suptitle.get_text()
    assert out.is_file()
