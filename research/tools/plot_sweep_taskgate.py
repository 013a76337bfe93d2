"""Figure of the task gate's validation (``research/results/sweep-validation-taskgate``): each setting's
emission benefit per training seed at 30 % and 100 % AVs, against GLOSA and the task gate without a residual.

    python research/tools/plot_sweep_taskgate.py   # writes research/results/sweep-validation-taskgate/settings.png
"""

from __future__ import annotations

import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "tools"))

from readme_tables import TASKGATE_SWEEP, VALIDATION_32, _table, taskgate_settings  # noqa: E402


def main() -> None:
    refs = _table(VALIDATION_32 / "references_validation.csv")
    # the emission benefits at 30 % and 100 % of each model (the cells 0 and 2 of the research log's rows)
    settings = {
        name: [(vals[0], vals[2]) for _, vals in sorted(models)] for name, models in taskgate_settings().items()
    }
    names = sorted(settings)
    fig, axes = plt.subplots(1, 2, figsize=(12, 0.6 * len(names) + 1.8), sharey=True)
    for ax, k, pen in ((axes[0], 0, 0.3), (axes[1], 1, 1.0)):
        for i, name in enumerate(names):
            vals = [v[k] for v in settings[name]]
            ax.scatter(vals, [i] * len(vals), color="tab:blue", zorder=3)
            ax.plot([sum(vals) / len(vals)] * 2, [i - 0.3, i + 0.3], color="tab:blue", lw=2)
        glosa = float(refs[("glosa", pen)]["emission_benefit_pct"])
        ax.axvline(glosa, color="tab:orange", ls="--", label=f"GLOSA {glosa:.2f}")
        ax.set_title(f"{pen:.0%} AVs")
        ax.set_xlabel("emission benefit over all-human (%)")
        ax.legend(loc="best")
        ax.grid(axis="x", alpha=0.3)
    axes[0].set_yticks(range(len(names)))
    axes[0].set_yticklabels([n.replace(" (", "\n(", 1) if len(n) > 60 else n for n in names], fontsize=7)
    fig.suptitle("Validation, 32 tasks, traffic seed 0: the residual under the task gate; "
                 "dots: training seeds, bars: their mean", fontsize=10)  # fmt: skip
    fig.tight_layout()
    out = TASKGATE_SWEEP / "settings.png"
    fig.savefig(out, dpi=120)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
