"""Choose the task gate's settings on the validation split, from fixed-controller rows alone.

A task gate that picks one expert for a whole (task, penetration) drives that episode exactly as the
expert alone does (same seed), so its validation result is the chosen experts' own rows put together: no
new simulation. With a residual model's rows for the policy's expert (e.g. MRTL's evaluation), the
composition is the gated method's result with that model.

The train rows are what ``train`` measures (``mrmel-sb3 evaluate <what> --split train``). Usage::

    for w in idm glosa sumo; do mrmel-sb3 evaluate $w --config configs/mrmel_taskgate.yaml --split train \\
        --n-scenarios 733 --seeds 0 --workers 2 --out train/$w.csv; done
    python research/benchmarks/task_gate_validation.py --train train/idm.csv train/glosa.csv train/sumo.csv \\
        --baseline results/sweep-validation-32/ref_idm.csv \\
        --experts results/sweep-validation-32/ref_glosa.csv results/sweep-validation-32/ref_sumo.csv \\
        --residual results/sweep-validation-32/mrtl_we300_eval.csv results/sweep-validation-32/mrtl_we300_s1_eval.csv \\
        --out research/benchmarks/results/task_gate

Each ``--experts`` CSV holds one expert's rows (its ``method`` column names it: ``glosa``, ``sumo``); the
first is the policy's expert, which a ``--residual`` CSV replaces where the gate picks it.
"""

from __future__ import annotations

import argparse
import csv
import math
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from mrmel_sb3.experiments.task_gate import cost_matrix

from mrmel_sb3.ecodriving.scenarios import ScenarioSet
from mrmel_sb3.experiments.compare import aggregate_benefit, mean_by_key
from research.context_gate import ContextGate
from research.task_features import TASK_FEATURES, task_features

Key = tuple[str, float]


def _rows(path: str | Path) -> list[dict[str, str]]:
    with Path(path).open(newline="") as fh:
        return list(csv.DictReader(fh))


def _by_key(rows: list[dict[str, str]]) -> dict[Key, list[dict[str, str]]]:
    out: dict[Key, list[dict[str, str]]] = {}
    for r in rows:
        out.setdefault((r["scenario"], float(r["penetration"])), []).append(r)
    return out


def _benefit(rows: list[dict[str, str]], baseline: list[dict[str, str]], pen: float) -> tuple[float, float]:
    b = aggregate_benefit(mean_by_key([r for r in rows if float(r["penetration"]) == pen]), mean_by_key(baseline))
    return b.emission, b.throughput


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--train", nargs="+", required=True, help="train-split rows: the baseline and each expert")
    p.add_argument("--baseline", required=True, help="validation rows of the all-human baseline")
    p.add_argument("--experts", nargs="+", required=True, help="validation rows of each expert (first: the policy's)")
    p.add_argument("--residual", nargs="*", default=[], help="validation rows of trained models on the first expert")
    p.add_argument("--l2", nargs="+", type=float, default=[0.01, 0.03, 0.1, 0.3, 1.0])
    p.add_argument("--hidden", nargs="+", type=int, default=[0, 16])
    p.add_argument("--fit-tasks", nargs="+", type=int, default=[128, 256, 733], help="first N train tasks fit on")
    p.add_argument("--out", required=True, help="folder for validation.md, validation.csv and choices.png")
    args = p.parse_args(argv)

    contexts = {c.name: c for c in ScenarioSet.from_intersectionzoo("salt-lake-city", tasks="approach")}
    train = [r for path in args.train for r in _rows(path)]
    # the gate's experts, in --experts order, named by their rows' method column
    expert_rows = [_rows(path) for path in args.experts]
    names = [rows[0]["method"] for rows in expert_rows]
    train_order = list(dict.fromkeys(r["scenario"] for r in train if r["method"] == "idm"))
    baseline = _rows(args.baseline)
    val = [_by_key(rows) for rows in expert_rows]
    keys = sorted(val[0])
    residuals = {Path(path).stem: _by_key(_rows(path)) for path in args.residual}

    def compose(pick: dict[Key, int], first: dict[Key, list[dict[str, str]]]) -> list[dict[str, str]]:
        return [r for k in keys for r in (first[k] if pick[k] == 0 else val[pick[k]][k])]

    def cells(rows: list[dict[str, str]]) -> list[float]:
        return [v for pen in (0.3, 1.0) for v in _benefit(rows, baseline, pen)]

    lines = [
        ["setting", "fit pairs", *(f"{n} tasks" for n in names[1:]), "30% emis.", "30% thr.", "100% emis.", "100% thr."]
    ]
    records = []
    for i, n in enumerate(names):
        lines.append([f"{n} everywhere", "", "", *(f"{v:.2f}" for v in cells(compose({k: i for k in keys}, val[0])))])
    # the per-task oracle: the lower CO2 per vehicle of the experts on each (task, penetration)
    oracle = {}
    for k in keys:
        co2 = [np.nanmean([float(r["co2_per_vehicle"]) for r in v[k]]) for v in val]
        oracle[k] = int(np.nanargmin(co2)) if not all(math.isnan(c) for c in co2) else 0
    lines.append(
        [
            "oracle (per task, not a method)",
            "",
            str(sum(v > 0 for v in oracle.values())),
            *(f"{v:.2f}" for v in cells(compose(oracle, val[0]))),
        ]
    )
    val_x = np.stack([task_features(contexts[s], pen) for s, pen in keys])
    best: tuple[float, dict[Key, int], ContextGate] | None = None
    for n_fit in args.fit_tasks:
        subset = set(train_order[:n_fit])
        fit_keys, costs = cost_matrix([r for r in train if r["scenario"] in subset], names)
        x = np.stack([task_features(contexts[s], pen) for s, pen in fit_keys])
        for l2 in args.l2:
            for hidden in args.hidden:
                gate = ContextGate(names, TASK_FEATURES, l2=l2, hidden=hidden).fit(x, costs)
                pick = dict(zip(keys, gate.choose(val_x).tolist(), strict=True))
                setting = f"gate: {min(n_fit, len(train_order))} tasks, l2 {l2:g}, hidden {hidden}"
                gated = cells(compose(pick, val[0]))
                row = [
                    setting,
                    str(len(fit_keys)),
                    str(sum(v > 0 for v in pick.values())),
                    *(f"{v:.2f}" for v in gated),
                ]
                lines.append(row)
                records.append({"setting": setting, "with": names[0], **dict(zip(lines[0][3:], gated, strict=True))})
                for label, first in residuals.items():
                    res = cells(compose(pick, first))
                    lines.append([f"  ... with {label} where {names[0]}", "", "", *(f"{v:.2f}" for v in res)])
                    records.append({"setting": setting, "with": label, **dict(zip(lines[0][3:], res, strict=True))})
                score = min(gated[0], gated[2])  # the worse of the two penetrations' emission benefits
                if best is None or score > best[0]:
                    best = (score, pick, gate)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    md = ["| " + " | ".join(lines[0]) + " |", "|" + "---|" * len(lines[0])]
    md += ["| " + " | ".join(r) + " |" for r in lines[1:]]
    command = "python research/benchmarks/task_gate_validation.py " + " ".join(
        argv if argv is not None else sys.argv[1:]
    )
    (out / "validation.md").write_text(
        "# The task gate's settings on the validation split\n\nBenefits (%) over the all-human baseline on the "
        "validation tasks, scored as `mrmel-sb3 compare` does.\n\n" + "\n".join(md) + f"\n\nCommand: `{command}`\n"
    )
    with (out / "validation.csv").open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(records[0]))
        writer.writeheader()
        writer.writerows(records)
    assert best is not None
    _plot(best[1], val, names, contexts, out / "choices.png")
    print((out / "validation.md").read_text())
    return 0


def _plot(
    pick: dict[Key, int], val: list[dict[Key, list[dict[str, str]]]], names: list[str], contexts: dict, path: Path
) -> None:
    """Each validation (task, penetration): saturation against red time, the gate's choice as the marker,
    colour = how much the second expert beats the first there (g CO2 per vehicle)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sat, red = TASK_FEATURES.index("saturation"), TASK_FEATURES.index("red_time")
    fig, axes = plt.subplots(1, 2, figsize=(10, 4.2), sharey=True)
    for ax, pen in zip(axes, (0.3, 1.0), strict=True):
        ks = [k for k in pick if k[1] == pen]
        f = np.stack([task_features(contexts[s], p) for s, p in ks])
        x, y = f[:, sat], 100 * f[:, red]
        gain = np.array(
            [
                np.nanmean([float(r["co2_per_vehicle"]) for r in val[0][k]])
                - np.nanmean([float(r["co2_per_vehicle"]) for r in val[1][k]])
                for k in ks
            ]
        )
        gain = np.nan_to_num(gain)
        lim = max(float(np.abs(gain).max()), 1.0)
        for choice, marker in ((0, "o"), (1, "^")):
            m = np.array([pick[k] == choice for k in ks])
            if m.any():
                sc = ax.scatter(
                    x[m], y[m], c=gain[m], cmap="coolwarm", vmin=-lim, vmax=lim, marker=marker, s=70, edgecolors="k"
                )
        # legend by marker only (the colour is the measured difference, not the choice)
        for choice, marker in ((0, "o"), (1, "^")):
            ax.scatter([], [], marker=marker, facecolors="none", edgecolors="k", label=f"gate picks {names[choice]}")
        ax.set_title(f"{pen:.0%} AVs")
        ax.set_xlabel("saturation (demand / through capacity)")
        ax.legend(loc="lower right", fontsize=8)  # the upper right holds long-red tasks
    axes[0].set_ylabel("red time per cycle (s)")
    fig.colorbar(sc, ax=axes, label=f"{names[0]} CO2 − {names[1]} CO2 (g/veh): > 0, {names[1]} better")
    fig.suptitle("Task gate on the validation tasks: its choice and the measured difference")
    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(fig)


if __name__ == "__main__":
    raise SystemExit(main())
