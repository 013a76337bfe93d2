"""The paper's figures as PNG files (matplotlib, headless).

- :func:`plot_expert_usage`: share of each expert's use over training, with the mean reward (Figure 4),
  read back from TensorBoard event files;
- :func:`plot_time_space`: time–space diagram of one scenario's approach (Figure 3): humans solid,
  AVs dashed, the signal state drawn at the stop line;
- :func:`plot_benefit_distribution`: per-task emission and throughput benefit on the city's map, over its
  IntersectionZoo nets (:mod:`~mrmel_sb3.experiments.citymap`), when the tasks have a latitude/longitude
  (Figure 2), otherwise a histogram;
- :func:`plot_learning_curves`: held-out emission and throughput benefit against AV decisions for every
  run of a reproduction (from each run's ``eval_curve.csv``), one panel per penetration.
- :func:`time_space_figure`: record one held-out episode of a run or a controller and draw its time–space
  diagram (``mrmel-sb3 plot time-space``).
"""

from __future__ import annotations

import csv
import math
from collections import defaultdict
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")  # headless: no display on servers and CI
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.collections import LineCollection
from matplotlib.colors import Normalize
from matplotlib.lines import Line2D
from mpl_toolkits.axes_grid1.anchored_artists import AnchoredSizeBar  # type: ignore[import-untyped]

from mrmel_sb3.experiments import factory
from mrmel_sb3.experiments.citymap import M_PER_DEG_LAT, M_PER_DEG_LON_EQUATOR, IntersectionRoads
from mrmel_sb3.experiments.compare import aggregate_benefit, mean_by_key
from mrmel_sb3.experiments.evaluate import (
    EXPERT_PREFIX,
    FIXED_CONTROLLERS,
    env_with_source,
    fixed_controller_config,
    fixed_expert,
)
from mrmel_sb3.experiments.evaluation import EvalTask, make_controller
from mrmel_sb3.experiments.runs import model_and_config
from mrmel_sb3.experiments.timespace import record_time_space

SHARE_PREFIX = "mrmel/expert_share/"
REWARD_TAGS = ("rollout/ep_rew_mean", "eval/mean_reward")


def read_scalars(log_dir: str | Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """All scalar series of the TensorBoard event files under a folder.

    :param log_dir: a run folder (searched recursively for ``events.out.tfevents.*``)
    :return: tag -> (steps, values), sorted by step
    """
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    files = sorted(Path(log_dir).rglob("events.out.tfevents.*"))
    if not files:
        raise ValueError(f"plot: no TensorBoard event files under {str(log_dir)!r}; train with tensorboard logging")
    series: dict[str, list[tuple[int, float]]] = defaultdict(list)
    for file in files:
        acc = EventAccumulator(str(file), size_guidance={"scalars": 0})
        acc.Reload()
        for tag in acc.Tags().get("scalars", []):
            series[tag] += [(e.step, e.value) for e in acc.Scalars(tag)]
    out = {}
    for tag, points in series.items():
        points.sort()
        steps, values = zip(*points)
        out[tag] = (np.asarray(steps), np.asarray(values, dtype=float))
    return out


def plot_expert_usage(log_dir: str | Path, out_file: str | Path, title: str | None = None) -> Path:
    """Figure 4: percentage use of each expert over training, with the mean reward dashed.

    :param log_dir: TensorBoard folder of one training run
    :param out_file: PNG path
    :param title: optional title
    """
    scalars = read_scalars(log_dir)
    shares = {tag[len(SHARE_PREFIX) :]: v for tag, v in scalars.items() if tag.startswith(SHARE_PREFIX)}
    if not shares:
        raise ValueError(f"plot: no {SHARE_PREFIX}* scalars under {str(log_dir)!r}; train with ExpertUsageCallback")
    # x axis in AV decisions when the run logged them (time/av_decisions at the same rollout ends)
    decisions = scalars.get("time/av_decisions")
    to_x: dict[int, float] | None = None
    if decisions is not None:
        to_x = dict(zip(decisions[0].tolist(), decisions[1].tolist()))

    def xs(steps: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if to_x is None:
            return steps, np.ones(len(steps), dtype=bool)
        keep = np.array([int(s) in to_x for s in steps], dtype=bool)
        return np.array([to_x[int(s)] for s in steps[keep]]), keep

    fig, ax = plt.subplots(figsize=(8, 4.8))
    markers = "osD^v<>P*X"
    for i, (name, (steps, values)) in enumerate(sorted(shares.items())):
        x, keep = xs(steps)
        every = max(1, len(x) // 25)  # markers on a subset: readable with hundreds of rollouts
        ax.plot(x, 100 * values[keep], label=name, marker=markers[i % len(markers)], ms=3.5, markevery=every, lw=1.3)
    ax.set_xlabel("AV decisions" if to_x is not None else "environment steps")
    if to_x is not None:
        from matplotlib.ticker import EngFormatter

        ax.xaxis.set_major_formatter(EngFormatter())
    ax.set_ylabel("use of nominal policy (%)")
    ax.set_ylim(0, 100)
    handles, labels = ax.get_legend_handles_labels()
    reward_tag = next((t for t in REWARD_TAGS if t in scalars), None)
    if reward_tag is not None:
        ax2 = ax.twinx()
        steps, values = scalars[reward_tag]
        x, keep = xs(steps)
        (line,) = ax2.plot(x, values[keep], "k--", lw=1.0, label="mean episode return (right)")
        ax2.set_ylabel("mean episode return")
        handles.append(line)
        labels.append(line.get_label())
    # below the axes: beside them it covered the return axis's label when its ticks were wide (-1200)
    ax.legend(
        handles,
        labels,
        loc="upper center",
        bbox_to_anchor=(0.5, -0.16),
        ncol=min(len(labels), 4),
        fontsize=8,
        frameon=False,
    )
    ax.set_title(title or "Expert usage during training")
    fig.tight_layout()
    return _save(fig, out_file)


def plot_time_space(
    trajectories: Mapping[str, Mapping[str, Any]],
    signal: Sequence[tuple[float, str]],
    stop_line: float,
    out_file: str | Path,
    title: str | None = None,
) -> Path:
    """Figure 3: position along the approach over time, humans solid black, AVs dashed in colour.

    :param trajectories: vehicle id -> ``{"t": times, "x": positions (m), "av": bool}``
    :param signal: (time, state) pairs of the vehicles' signal, state in ``"g"``, ``"y"``, ``"r"``
    :param stop_line: position of the stop line on the x axis (m)
    :param out_file: PNG path
    :param title: optional title
    """
    if not trajectories:
        raise ValueError("plot: no trajectories to draw; the scenario produced no vehicles")
    fig, ax = plt.subplots(figsize=(8, 5))
    colours = plt.get_cmap("tab10")
    n_av = 0
    for traj in trajectories.values():
        t, x = np.asarray(traj["t"]), np.asarray(traj["x"])
        if traj["av"]:
            ax.plot(t, x, "--", color=colours(n_av % 10), lw=1.0)
            n_av += 1
        else:
            ax.plot(t, x, "-", color="black", lw=0.7)
    colour = {"g": "tab:green", "y": "gold", "r": "tab:red"}
    for (t0, state), (t1, _) in zip(signal, [*signal[1:], (signal[-1][0] + 0.5, "")]):
        ax.plot([t0, t1], [stop_line, stop_line], color=colour.get(state, "grey"), lw=4, solid_capstyle="butt")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("position (m)")
    from matplotlib.lines import Line2D

    legend = [
        Line2D([], [], color="black", lw=0.9, label="human driver"),
        Line2D([], [], color="tab:blue", ls="--", lw=1.0, label="AV (one colour each)"),
        Line2D([], [], color=colour.get("g", "green"), lw=4, label="signal green at the stop line"),
        Line2D([], [], color=colour.get("y", "gold"), lw=4, label="yellow"),
        Line2D([], [], color=colour.get("r", "red"), lw=4, label="red"),
    ]
    ax.legend(handles=legend, loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, frameon=False)
    ax.set_title(title or "Time–space diagram (humans solid, AVs dashed)")
    fig.tight_layout()
    return _save(fig, out_file)


def plot_benefit_distribution(
    per_scenario: Sequence[Mapping[str, Any]],
    out_file: str | Path,
    title: str | None = None,
    roads: Mapping[str, IntersectionRoads] | None = None,
) -> Path:
    """Figure 2: per-task emission and throughput benefit (%) on a map of the city, when the tasks have a
    latitude/longitude; otherwise a histogram of the emission benefit.

    The map has two panels, emission and throughput, each coloured with a diverging colour map centred at
    0 % (red: worse than the baseline, green: better) and its colour bar. Every task is a marker at the
    middle of its approach, the approach drawn thick in the same colour; the evaluated intersections' roads
    are dark grey, the rest of the city's (``roads``) light grey. Without ``roads`` the positions are drawn
    alone. A 1 km scale bar; longitude is stretched by 1/cos(latitude), so a metre is as long east as north.

    :param per_scenario: rows of :func:`per_scenario_benefits` (``scenario``, ``emission_benefit_pct``,
        ``throughput_benefit_pct``, ``latitude``, ``longitude``)
    :param out_file: PNG path
    :param title: optional title (the figure's; the panels name their metric)
    :param roads: road segments by intersection id (:func:`~mrmel_sb3.experiments.citymap.read_city_roads`)
    """
    if not per_scenario:
        raise ValueError("plot: no per-scenario rows to draw")
    benefit = np.asarray([float(r["emission_benefit_pct"]) for r in per_scenario])
    lat = [r.get("latitude") for r in per_scenario]
    lon = [r.get("longitude") for r in per_scenario]
    if not all(v not in (None, "") for v in lat + lon):
        fig, ax = plt.subplots(figsize=(6, 5))
        ax.hist(benefit, bins=min(30, max(5, len(benefit) // 2)), color="tab:green", edgecolor="k")
        ax.set_xlabel("emission benefit (%)")
        ax.set_ylabel("scenarios")
        ax.set_title(title or "Per-scenario emission benefit")
        fig.tight_layout()
        return _save(fig, out_file)
    return _save(_benefit_map(per_scenario, roads or {}, title), out_file)


#: the two panels of the benefit map: (row key, colour bar label, panel title)
MAP_METRICS = (
    ("emission_benefit_pct", "emission benefit (%)", "emission (CO$_2$ per vehicle)"),
    ("throughput_benefit_pct", "throughput benefit (%)", "throughput (vehicles through)"),
)
#: label the tasks on the map up to this many (beyond, the labels cover the roads)
MAP_MAX_LABELS = 30


def _task_place(row: Mapping[str, Any], roads: Mapping[str, IntersectionRoads]) -> tuple[str, str | None]:
    """(intersection id, approach letter or None) of a task named ``<city>/<id>[/<approach>]``."""
    parts = str(row["scenario"]).split("/")
    if len(parts) >= 3 and parts[-2] in roads:
        return parts[-2], parts[-1]
    if len(parts) >= 2 and parts[-1] in roads:
        return parts[-1], None
    return (parts[-2], parts[-1]) if len(parts) >= 3 else (parts[-1], None)


def _benefit_map(
    per_scenario: Sequence[Mapping[str, Any]], roads: Mapping[str, IntersectionRoads], title: str | None
) -> Any:
    # a task's marker: the middle of its approach when the net is known, else the intersection's position
    points, approach_paths, labels, evaluated = [], [], [], set()
    for r in per_scenario:
        key, approach = _task_place(r, roads)
        net = roads.get(key)
        path = net.approaches.get(approach, []) if net is not None and approach is not None else []
        if path:
            (x0, y0), (x1, y1) = path[0][0], path[-1][1]
            points.append(((x0 + x1) / 2, (y0 + y1) / 2))
        else:
            points.append((float(r["longitude"]), float(r["latitude"])))
        approach_paths.append(path)
        labels.append(f"{key}/{approach}" if approach else key)
        if net is not None:
            evaluated.add(key)
    xy = np.asarray(points, float)
    # the view: the evaluated intersections' roads (or positions) with a margin of ~600 m
    own = [p for k in evaluated for s in roads[k].segments for p in s] or [tuple(p) for p in xy]
    lo, hi = np.min(own, axis=0), np.max(own, axis=0)
    lat0 = float((lo[1] + hi[1]) / 2)
    m_per_deg_lon = M_PER_DEG_LON_EQUATOR * math.cos(math.radians(lat0))
    pad = np.array([600.0 / m_per_deg_lon, 600.0 / M_PER_DEG_LAT])
    lo, hi = lo - pad, hi + pad
    background = [s for k, net in roads.items() if k not in evaluated for s in net.segments]
    foreground = [s for k in evaluated for s in roads[k].segments]

    fig, axes = plt.subplots(1, 2, figsize=(12.5, 6.4), sharex=True, sharey=True, layout="constrained")
    for ax, (metric, cbar_label, panel_title) in zip(axes, MAP_METRICS, strict=True):
        values = np.asarray([float(r[metric]) for r in per_scenario])
        # symmetric about 0: a colour's strength is the benefit's size, whichever its sign
        limit = max(1.0, float(np.nanmax(np.abs(values))) if np.isfinite(values).any() else 1.0)
        norm = Normalize(-limit, limit)
        if background:
            ax.add_collection(LineCollection(background, colors="0.82", linewidths=0.7, zorder=1,
                                             label="other intersections' nets"))  # fmt: skip
        if foreground:
            ax.add_collection(LineCollection(foreground, colors="0.35", linewidths=1.2, zorder=2,
                                             label="evaluated intersections' nets"))  # fmt: skip
        paths = [(p, v) for p, v in zip(approach_paths, values, strict=True) if p]
        if paths:
            segs = [s for p, _ in paths for s in p]
            seg_values = np.asarray([v for p, v in paths for _ in p])
            ax.add_collection(LineCollection(segs, cmap="RdYlGn", norm=norm, array=seg_values, linewidths=4,
                                             capstyle="round", zorder=3, label="evaluated approach"))  # fmt: skip
        sc = ax.scatter(xy[:, 0], xy[:, 1], c=values, cmap="RdYlGn", norm=norm, s=70, edgecolor="k", lw=0.8,
                        zorder=4)  # fmt: skip
        fig.colorbar(sc, ax=ax, label=cbar_label, shrink=0.8, pad=0.02)
        if len(labels) <= MAP_MAX_LABELS:
            for (x, y), text, v in zip(xy, labels, values, strict=True):
                box = {"boxstyle": "round,pad=0.15", "fc": "white", "ec": "none", "alpha": 0.7}
                ax.annotate(f"{text}\n{v:+.0f}%", (x, y), xytext=(6, 4), textcoords="offset points", fontsize=7,
                            zorder=5, bbox=box)  # fmt: skip
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
        ax.set_aspect(1.0 / math.cos(math.radians(lat0)))  # a metre east as long as a metre north
        ax.set_xlabel("longitude (°)")
        ax.xaxis.set_major_locator(plt.MaxNLocator(4))  # six-digit longitudes overlap at the default density
        ax.set_title(panel_title)
        ax.add_artist(AnchoredSizeBar(ax.transData, 1000.0 / m_per_deg_lon, "1 km", "lower left", pad=0.4,
                                      frameon=True, size_vertical=0))  # fmt: skip
    axes[0].set_ylabel("latitude (°)")
    if roads:
        # the nets' legs point east/north/...: IntersectionZoo does not record each intersection's rotation
        handles, names = axes[0].get_legend_handles_labels()
        # the approaches' colour is the benefit's: a neutral swatch, not the collection's default blue
        swatch = Line2D([], [], color="0.5", lw=4)
        handles = [swatch if n == "evaluated approach" else h for h, n in zip(handles, names, strict=True)]
        axes[0].legend(handles, names, loc="upper left", fontsize=7, framealpha=0.9,
                       title="IntersectionZoo nets (legs schematic)", title_fontsize=7)  # fmt: skip
    else:
        axes[0].text(0.99, 0.01, "no road geometry: positions only", transform=axes[0].transAxes, ha="right",
                     va="bottom", fontsize=7, color="0.4")  # fmt: skip
    fig.suptitle(title or "Per-task benefit")
    return fig


def benefit_map_title(
    rows: Sequence[Mapping[str, str]], method: str, baseline: str = "idm", penetration: float | None = None
) -> str:
    """Title of the benefit map: the method, the baseline, the penetration and the emission model.

    :param rows: evaluation rows the map is drawn from
    :param method: method name
    :param baseline: baseline name
    :param penetration: AV penetration of the rows drawn (``None``: every penetration pooled)
    """
    at = "every AV penetration pooled" if penetration is None else f"{penetration * 100:g} % AVs"
    models = sorted({r.get("emission_model", "") for r in rows if r["method"] == method} - {""})
    model = f", emission model {'/'.join(models)}" if models else ""
    return f"{method} at {at}: benefit against {baseline} per held-out task{model}"


def per_scenario_benefits(
    rows: Sequence[Mapping[str, str]], method: str, baseline: str = "idm"
) -> list[dict[str, Any]]:
    """Per-scenario emission benefit of one method (seeds pooled, throughput rule applied as in the table).

    :param rows: evaluation rows (see :func:`mrmel_sb3.experiments.compare.read_rows`) of both methods
    :param method: method name in the rows
    :param baseline: baseline name in the rows
    """

    method_rows = [r for r in rows if r["method"] == method]
    base = mean_by_key([r for r in rows if r["method"] == baseline])
    out = []
    for scenario in sorted({r["scenario"] for r in method_rows}):
        sub = [r for r in method_rows if r["scenario"] == scenario]
        b = aggregate_benefit(mean_by_key(sub), base)
        out.append(
            {
                "scenario": scenario,
                "emission_benefit_pct": b.emission,
                "throughput_benefit_pct": b.throughput,
                "latitude": sub[0].get("latitude", ""),
                "longitude": sub[0].get("longitude", ""),
            }
        )
    return out


def _save(fig: Any, out_file: str | Path) -> Path:
    out = Path(out_file)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return out


#: how a copied run's curve is named beside others (``results/*/runs/<name>_eval_curve.csv``)
FLAT_CURVE_SUFFIX = "_eval_curve.csv"


def _curve_files(run: Path) -> list[tuple[str, Path]]:
    """The curves one argument names, each with its run's name.

    :param run: a run folder (its ``eval_curve.csv``), a flat ``<name>_eval_curve.csv`` file, or a folder
        of those (the committed results)
    """
    if run.is_file():
        name = run.name[: -len(FLAT_CURVE_SUFFIX)] if run.name.endswith(FLAT_CURVE_SUFFIX) else run.stem
        return [(name, run)]
    if (run / "eval_curve.csv").is_file():
        return [(run.name, run / "eval_curve.csv")]
    return [(p.name[: -len(FLAT_CURVE_SUFFIX)], p) for p in sorted(run.glob(f"*{FLAT_CURVE_SUFFIX}"))]


def read_curves(run_dirs: Sequence[str | Path]) -> list[dict[str, Any]]:
    """Rows of the runs' held-out evaluations during training, each with its run's name.

    :param run_dirs: training run folders (their ``eval_curve.csv``; those without one are skipped), flat
        ``<name>_eval_curve.csv`` files as the committed results keep them, or folders of those
    :raises ValueError: when none of them has a curve
    """

    rows: list[dict[str, Any]] = []
    for run in run_dirs:
        for name, path in _curve_files(Path(run)):
            with path.open(newline="") as fh:
                for row in csv.DictReader(fh):
                    rows.append({**row, "run": name})
    if not rows:
        raise ValueError(
            f"plot curves: none of {[str(r) for r in run_dirs]} has an eval_curve.csv; train with train.eval_freq > 0 "
            f"(or give <name>{FLAT_CURVE_SUFFIX} files)"
        )
    return rows


def reference_lines(results: Mapping[tuple[str, str, float], Any]) -> dict[tuple[str, float], tuple[float, float]]:
    """``references`` for :func:`plot_learning_curves` from :func:`~mrmel_sb3.experiments.compare.compare`
    results: ``(method, penetration) -> (emission %, throughput %)``.

    :param results: ``(method, city, penetration) -> Benefit``
    """
    return {(method, pen): (b.emission, b.throughput) for (method, _, pen), b in results.items()}


def plot_learning_curves(
    run_dirs: Sequence[str | Path],
    out_file: str | Path,
    title: str | None = None,
    references: Mapping[tuple[str, float], tuple[float, float]] | None = None,
    colour_by: str = "method",
) -> Path:
    """Held-out emission and throughput benefit (%) against AV decisions, per method and penetration.

    Runs of the same method (e.g. several training seeds) are drawn in the same colour, unless
    ``colour_by="run"`` (a sweep: every run its own colour); fixed controllers evaluated on the same
    held-out tasks (``references``) are dashed horizontal lines.

    :param run_dirs: training run folders
    :param out_file: PNG path
    :param title: optional figure title
    :param references: ``(method, penetration) -> (emission %, throughput %)``, e.g. from
        :func:`~mrmel_sb3.experiments.compare.compare` on evaluation CSVs of GLOSA and the baseline
    :param colour_by: ``"method"`` or ``"run"``
    """
    if colour_by not in ("method", "run"):
        raise ValueError(f"plot curves: colour_by={colour_by!r} is invalid; allowed: ['method', 'run']")
    rows = read_curves(run_dirs)
    pens = sorted({float(r["penetration"]) for r in rows})
    key_of = "method" if colour_by == "method" else "run"
    keys = sorted({str(r[key_of]) for r in rows})
    cmap = plt.get_cmap("tab10" if len(keys) <= 10 else "tab20")  # a sweep of 11-20 runs: no colour twice
    colours = {m: cmap(i % cmap.N) for i, m in enumerate(keys)}
    from matplotlib.ticker import EngFormatter

    markers = "osD^v<>P*X"
    # 2 in more on the right for the legend, beside the panels rather than over the curves
    fig, axes = plt.subplots(2, len(pens), figsize=(5.5 * len(pens) + 2.0, 7), squeeze=False, sharex=True)
    for j, pen in enumerate(pens):
        groups = _group_runs([r for r in rows if float(r["penetration"]) == pen])
        seen: dict[str, int] = defaultdict(int)
        for (run, method), group in groups.items():
            marker = markers[seen[method] % len(markers)]  # runs of one method: one colour, own markers
            seen[method] += 1
            x = np.array([float(r["av_decisions"]) for r in group])
            order = np.argsort(x)
            for i, key in enumerate(("emission_benefit_pct", "throughput_benefit_pct")):
                y = np.array([float(r[key]) for r in group])[order]
                colour = colours[method if colour_by == "method" else run]
                label = method if run == method else f"{method} ({run})"  # not "mrmel (mrmel)"
                axes[i][j].plot(x[order], y, marker=marker, ms=4, color=colour, label=label)
        styles = iter(["--", "-.", ":", (0, (5, 1))])
        for (method, ref_pen), (emission, throughput) in sorted((references or {}).items()):
            if abs(ref_pen - pen) > 1e-9:
                continue
            style = next(styles, "--")
            for i, value in enumerate((emission, throughput)):
                axes[i][j].axhline(value, color="grey", lw=1.2, ls=style, label=f"{method} (fixed)")
        axes[0][j].set_title(f"{pen * 100:g} % AVs")
        axes[0][j].set_ylabel("emission benefit (%)")
        axes[1][j].set_ylabel("throughput benefit (%)")
        axes[1][j].set_xlabel("AV decisions")
        axes[1][j].xaxis.set_major_formatter(EngFormatter())
        for i in range(2):
            axes[i][j].axhline(0.0, color="black", lw=0.8, ls=":")
            axes[i][j].grid(alpha=0.3)
    axes[0][-1].legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.02, 1.0), borderaxespad=0.0)
    fig.suptitle(title or "held-out benefit over training (against all-human driving)")
    fig.tight_layout()  # counts the legend beside the last panel in, so the panels make room for it
    out = Path(out_file)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return out


def _group_runs(rows: Sequence[Mapping[str, Any]]) -> dict[tuple[str, str], list[Mapping[str, Any]]]:
    groups: dict[tuple[str, str], list[Mapping[str, Any]]] = defaultdict(list)
    for r in rows:
        groups[(str(r["run"]), str(r["method"]))].append(r)
    return dict(groups)


def time_space_figure(
    what: str,
    out_file: str | Path,
    *,
    config: str | Path | None = None,
    profile: str | None = None,
    dataset: str | None = None,
    scenario: int = 0,
    penetration: float = 1.0,
    seed: int = 0,
    horizon: float = 300.0,
) -> Path:
    """Record one held-out episode of a model or a controller and draw its time–space diagram (Figure 3).

    :param what: a run folder / model ``.zip``, ``idm``, ``glosa``, ``sumo`` or ``expert:<name>``
    :param out_file: PNG path
    :param config: the model's training config (default: its run folder's), or a controller's config
    :param profile: a built-in scenario profile instead of the config's scenarios
    :param dataset: an IntersectionZoo city or folder instead of the config's scenarios
    :param scenario: index in the held-out split
    :param penetration: AV penetration (the baseline ``idm`` always runs at 0)
    :param seed: simulation seed
    :param horizon: seconds simulated
    :raises ValueError: an invalid argument, before the episode runs
    """
    task_kwargs: dict[str, Any]
    if str(what).startswith(EXPERT_PREFIX):
        name, cfg = fixed_expert("plot time-space", what, config)
        task_kwargs, label = {"controller": "expert", "experts": (name,)}, f"expert {name}"
    elif what in FIXED_CONTROLLERS:
        cfg = fixed_controller_config(what, config)
        task_kwargs = {"controller": "baseline" if what == "idm" else what}
        label = {"idm": "all human (IDM)", "glosa": "GLOSA", "sumo": "AVs left to SUMO"}[what]
    else:
        model, cfg = model_and_config(what, config)
        task_kwargs = {
            "controller": "model",
            "model_path": str(model),
            "experts": tuple(cfg.experts),
            "gating": cfg.gating,
        }
        label = cfg.method
    env_cfg = env_with_source(cfg.env, profile, dataset)
    _, test_set, city = factory.scenario_sets(env_cfg)
    if not 0 <= scenario < len(test_set):
        raise ValueError(f"--scenario={scenario} is out of range; the test split has {len(test_set)} scenarios")
    if not 0.0 <= penetration <= 1.0:
        raise ValueError(f"--penetration={penetration} is invalid; must be in [0, 1]")
    context = test_set[scenario]
    penetration = 0.0 if task_kwargs["controller"] == "baseline" else penetration
    task = EvalTask(cfg.method, city, scenario, context.to_dict(), penetration, seed, horizon, env_cfg.warmup,
                    **task_kwargs)  # fmt: skip
    recorder, metrics = record_time_space(context.replace(penetration=penetration), make_controller(task),
                                          seed=seed, horizon=horizon, warmup=env_cfg.warmup)  # fmt: skip
    title = (f"{label}, {context.name}, approach {recorder.approach}, {penetration:.0%} AVs: "
             f"CO2 {metrics.co2_per_vehicle:.1f} g/veh, {metrics.throughput} veh")  # fmt: skip
    return plot_time_space(recorder.trajectories, recorder.signal, 0.0, out_file, title=title)
