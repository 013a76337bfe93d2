"""Expert usage at evaluation: the share of each expert per penetration and by scenario feature.

The evaluation rows of a model carry ``expert_shares`` (``"glosa=0.81 idm=0.10 ..."``, over the AV
decisions of that episode) and the scenario's features (``speed_limit``, ``cycle``, ``demand``). This
module pools them into a long table — one row per (method, penetration, feature, bin, expert) — and a
figure of stacked shares, which is where MRMEL's choice of expert shows whether it follows the traffic.
Each episode's shares are weighted by its number of vehicles.
"""

from __future__ import annotations

import csv
import itertools
from collections import defaultdict
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from mrmel_sb3.experiments.evaluation import parse_shares
from mrmel_sb3.experiments.plots import _save, plt

#: Scenario features the shares are split by, with their axis labels.
FEATURES: dict[str, str] = {
    "all": "all tasks",
    "demand": "demand (veh/h/lane)",
    "speed_limit": "speed limit (m/s)",
    "cycle": "signal cycle (s)",
}
#: Bins per feature: terciles over the tasks evaluated.
N_BINS = 3


def _bins(values: np.ndarray) -> tuple[np.ndarray, list[str]]:
    """Tercile index of each value and the bins' labels (fewer bins when values repeat)."""
    edges = np.unique(np.quantile(values, np.linspace(0, 1, N_BINS + 1)))
    if len(edges) < 2:
        return np.zeros(len(values), dtype=int), [f"{edges[0]:g}"]
    index = np.clip(np.searchsorted(edges, values, side="right") - 1, 0, len(edges) - 2)
    labels = [f"{lo:.3g}–{hi:.3g}" for lo, hi in itertools.pairwise(edges)]
    return index, labels


def _weights_and_shares(rows: Sequence[Mapping[str, Any]]) -> tuple[list[str], np.ndarray, np.ndarray]:
    """The experts, each row's vehicle weight and its shares as a ``(rows, experts)`` matrix."""
    shares = [parse_shares(str(r.get("expert_shares", ""))) for r in rows]
    # every expert any row names (an ``expert:<name>`` row names only the one expert that drove)
    experts = list(dict.fromkeys(e for s in shares for e in s))
    weight = np.asarray([max(float(r.get("vehicles") or 1.0), 1.0) for r in rows])
    return experts, weight, np.asarray([[s.get(e, 0.0) for e in experts] for s in shares])


def weighted_shares(rows: Sequence[Mapping[str, Any]]) -> dict[str, float]:
    """Expert shares of these evaluation rows pooled, each episode weighted by its vehicles.

    :param rows: evaluation rows with ``expert_shares`` (``{}`` when they have none)
    """
    experts, weight, matrix = _weights_and_shares(rows)
    if not experts:
        return {}
    return dict(zip(experts, np.average(matrix, axis=0, weights=weight).tolist()))


def expert_usage_table(rows: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """Expert shares per method, penetration and scenario-feature tercile.

    :param rows: evaluation rows (``read_rows``); rows without ``expert_shares`` (fixed controllers,
        CSVs written before the column existed) are skipped
    :return: rows ``method, penetration, feature, bin, expert, share, episodes``
    :raises ValueError: when no row has expert shares
    """
    rows = [r for r in rows if parse_shares(str(r.get("expert_shares", "")))]
    if not rows:
        raise ValueError("expert usage: no row has expert_shares; evaluate a trained MRMEL model first")
    out: list[dict[str, Any]] = []
    groups: dict[tuple[str, float], list[Mapping[str, Any]]] = defaultdict(list)
    for r in rows:
        groups[(str(r["method"]), float(r["penetration"]))].append(r)
    for (method, pen), group in sorted(groups.items()):
        experts, weight, matrix = _weights_and_shares(group)
        for feature in FEATURES:
            if feature == "all":
                index, labels = np.zeros(len(group), dtype=int), ["all"]
            else:
                if any(r.get(feature) in (None, "") for r in group):
                    continue
                index, labels = _bins(np.asarray([float(r[feature]) for r in group]))
            for b, label in enumerate(labels):
                sel = index == b
                if not sel.any():
                    continue
                mean = np.average(matrix[sel], axis=0, weights=weight[sel])
                for e, share in zip(experts, mean):
                    out.append(
                        {
                            "method": method,
                            "penetration": pen,
                            "feature": feature,
                            "bin": label,
                            "expert": e,
                            "share": round(float(share), 4),
                            "episodes": int(sel.sum()),
                        }
                    )
    return out


def write_usage_table(table: Sequence[Mapping[str, Any]], out_dir: str | Path) -> tuple[Path, Path]:
    """``expert_usage.csv`` (long form) and ``expert_usage.md`` (one line per bin, a column per expert).

    :param table: output of :func:`expert_usage_table`
    :param out_dir: folder to write into
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    csv_path, md_path = out / "expert_usage.csv", out / "expert_usage.md"
    with csv_path.open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(table[0]))
        writer.writeheader()
        writer.writerows(table)
    experts = list(dict.fromkeys(str(r["expert"]) for r in table))
    lines = [
        "| method | AVs | feature | bin | " + " | ".join(experts) + " | episodes |",
        "|---|---|---|---|" + "---|" * len(experts) + "---|",
    ]
    cells: dict[tuple[str, float, str, str], dict[str, Any]] = {}
    for r in table:
        key = (str(r["method"]), float(r["penetration"]), str(r["feature"]), str(r["bin"]))
        cells.setdefault(key, {"episodes": r["episodes"]})[str(r["expert"])] = r["share"]
    for (method, pen, feature, label), c in cells.items():
        shares = " | ".join(f"{100 * float(c.get(e, 0.0)):.1f} %" for e in experts)
        lines.append(f"| {method} | {pen:.0%} | {FEATURES[feature]} | {label} | {shares} | {c['episodes']} |")
    md_path.write_text("\n".join(lines) + "\n")
    return csv_path, md_path


def plot_usage_by_feature(table: Sequence[Mapping[str, Any]], out_file: str | Path, method: str | None = None) -> Path:
    """Stacked expert shares: one row of panels per method, one panel per scenario feature, bars per
    (penetration, tercile).

    :param table: output of :func:`expert_usage_table`
    :param out_file: PNG path
    :param method: the one method to draw (default: every method of the table, i.e. of every CSV given)
    """
    allowed = list(dict.fromkeys(str(r["method"]) for r in table))
    if method is not None and method not in allowed:
        raise ValueError(f"expert usage: method {method!r} is not in the table; allowed: {sorted(allowed)}")
    methods = [method] if method is not None else allowed
    # one colour per expert across every method (a pool of one and a pool of five share the legend)
    experts = list(dict.fromkeys(str(r["expert"]) for r in table if r["method"] in methods))
    features = [f for f in FEATURES if any(r["feature"] == f and r["method"] in methods for r in table)]
    colors = plt.get_cmap("tab10")
    fig, axes = plt.subplots(
        len(methods),
        len(features),
        figsize=(3.2 * len(features) + 1.5, 3.8 * len(methods)),
        sharey=True,
        squeeze=False,
    )
    drawn: set[str] = set()  # experts with a legend entry already
    for row_axes, name in zip(axes, methods):
        rows = [r for r in table if r["method"] == name]
        pens = sorted({float(r["penetration"]) for r in rows})
        for ax, feature in zip(row_axes, features):
            sub = [r for r in rows if r["feature"] == feature]
            labels = list(dict.fromkeys(str(r["bin"]) for r in sub))
            x, ticks = 0.0, []
            for pen in pens:
                for label in labels:
                    bottom = 0.0
                    for k, e in enumerate(experts):
                        share = next(
                            (
                                float(r["share"])
                                for r in sub
                                if float(r["penetration"]) == pen and r["bin"] == label and r["expert"] == e
                            ),
                            0.0,
                        )
                        if share <= 0.0:
                            continue
                        ax.bar(x, share, bottom=bottom, color=colors(k), width=0.8, label=None if e in drawn else e)
                        drawn.add(e)
                        bottom += share
                    ticks.append((x, f"{label}\n{pen:.0%} AVs"))
                    x += 1.0
                x += 0.5
            ax.set_xticks([t for t, _ in ticks], [s for _, s in ticks], fontsize=7, rotation=45, ha="right")
            ax.set_title(FEATURES[feature] if len(methods) == 1 else f"{name}: {FEATURES[feature]}", fontsize=10)
            ax.set_ylim(0, 1)
        row_axes[0].set_ylabel("share of AV decisions")
    handles: dict[str, Any] = {}
    for ax in axes.flat:
        for handle, label in zip(*ax.get_legend_handles_labels()):
            handles.setdefault(label, handle)
    order = [e for e in experts if e in handles]
    fig.legend([handles[e] for e in order], order, loc="center right", fontsize=8, title="expert")
    who = methods[0] if len(methods) == 1 else ", ".join(methods)
    fig.suptitle(f"{who}: expert usage at evaluation, by scenario feature (terciles)", fontsize=11)
    fig.tight_layout(rect=(0, 0, 0.88, 1))
    return _save(fig, out_file)
