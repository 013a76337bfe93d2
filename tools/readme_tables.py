"""Generate the README's result tables from the committed result files (and check they match).

Every measured table of the README sits between two markers::

    <!-- generated: NAME -->
    | ... the table ... |
    <!-- end generated -->

and is rebuilt by the generator ``NAME`` below from files committed under ``results/`` or
``benchmarks/results/``, so that no number of those tables is typed by hand.

    python tools/readme_tables.py           # rewrite the tables in README.md
    python tools/readme_tables.py --check   # exit 1 (naming the tables) when README.md differs

``tests/test_readme_tables.py`` runs the check.
"""

from __future__ import annotations

import argparse
import csv
import json
import re
import sys
from collections.abc import Callable
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
BLOCK = re.compile(r"(<!-- generated: (?P<name>[\w-]+) -->\n)(?P<body>.*?)(<!-- end generated -->)", re.S)


def _read(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as fh:
        return list(csv.DictReader(fh))


def _benefits(csvs: list[Path]) -> dict[tuple[str, float], tuple[float, float, float, float]]:
    """``(method, penetration) -> (emission, emission CI, throughput, throughput CI)`` from evaluation CSVs."""
    sys.path.insert(0, str(ROOT))
    from mrmel_sb3.experiments.compare import compare, read_rows

    return {(m, p): (b.emission, b.emission_ci, b.throughput, b.throughput_ci) for (m, _, p), b in
            compare(read_rows(csvs)).items()}  # fmt: skip


def _table(csv_path: Path) -> dict[tuple[str, float], dict[str, str]]:
    return {(r["method"], float(r["penetration"])): r for r in _read(csv_path)}


def task_check() -> str:
    """Fixed controllers on 40 real tasks (``benchmarks/task_check.py``)."""
    t = _table(ROOT / "benchmarks/results/task_check/table.csv")
    labels = {"sumo": "AVs left to SUMO (AV vehicle type, no control)", "glosa": "GLOSA"}
    lines = ["| controller | 30 % emission | 30 % throughput | 100 % emission | 100 % throughput |",
             "| --- | --- | --- | --- | --- |"]  # fmt: skip
    for method, label in labels.items():
        cells = []
        for pen in (0.3, 1.0):
            r = t[(method, pen)]
            cells += [f"{float(r['emission_benefit_pct']):.2f} ± {float(r['emission_ci95']):.2f}",
                      f"{float(r['throughput_benefit_pct']):.2f} ± {float(r['throughput_ci95']):.2f}"]  # fmt: skip
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def quickstart() -> str:
    """The quick start's evaluation (``results/quickstart``: the CSVs ``mrmel-sb3 quickstart`` wrote)."""
    folder = ROOT / "results/quickstart"
    b = _benefits([folder / f"eval_{m}.csv" for m in ("idm", "mrmel", "sumo")])
    lines = ["| % of the all-human baseline | MRMEL (quick start) | AVs left to SUMO (no control) |",
             "| --- | ---: | ---: |"]  # fmt: skip
    for pen in (0.3, 1.0):
        for i, what in ((0, "emission"), (2, "throughput")):
            lines.append(
                f"| {pen * 100:g} % AVs, {what} benefit | {b[('mrmel', pen)][i]:.2f} | {b[('sumo', pen)][i]:.2f} |"
            )
    return "\n".join(lines) + "\n"


#: the four benefit cells of a row: (penetration, column) in the tables' order
_CELLS = [(p, k) for p in (0.3, 1.0) for k in ("emission_benefit_pct", "throughput_benefit_pct")]


def _reference_lines(refs: dict[tuple[str, float], dict[str, str]]) -> list[str]:
    """The SUMO and GLOSA rows of a validation table."""
    return [f"| {label} | " + " | ".join(f"{float(refs[(m, p)][k]):.2f}" for p, k in _CELLS) + " |"
            for m, label in (("sumo", "AVs left to SUMO (no control)"), ("glosa", "GLOSA"))]  # fmt: skip


def _curve_points(curve: Path) -> list[tuple[int, list[float]]]:
    """``(AV decisions, the four benefits)`` of every held-out evaluation in an ``eval_curve.csv``."""
    by_step: dict[int, dict[float, dict[str, str]]] = {}
    for r in _read(curve):
        by_step.setdefault(int(r["av_decisions"]), {})[float(r["penetration"])] = r
    return [(step, [float(pens[p][k]) for p, k in _CELLS]) for step, pens in sorted(by_step.items())]


def _curves_table(folder: Path, labels: dict[str, str] | None = None) -> str:
    """References (``references_validation.csv``) and every ``<run>_eval_curve.csv`` of a folder, one line
    per held-out evaluation; ``labels`` names the runs (default: the file names)."""
    lines = ["| validation, 1 seed (% of all-human) | 30 % emission | 30 % throughput | 100 % emission | 100 % throughput |",
             "| --- | ---: | ---: | ---: | ---: |"]  # fmt: skip
    lines += _reference_lines(_table(folder / "references_validation.csv"))

    def run_of(curve: Path) -> str:
        return curve.name[: -len("_eval_curve.csv")]

    # by label: the sessions' runs stay together (session 4's labels start "session 4: ")
    for curve in sorted(folder.glob("*_eval_curve.csv"), key=lambda c: (labels or {}).get(run_of(c), run_of(c))):
        run = run_of(curve)
        name = (labels or {}).get(run, f"{_read(curve)[0]['method']} `{run}`")
        for step, vals in _curve_points(curve):
            lines.append(f"| {name}, {step / 1e6:.2f} M AV decisions | " + " | ".join(f"{v:.2f}" for v in vals) + " |")
    return "\n".join(lines) + "\n"


def sweep() -> str:
    """The validation sweep of this recipe (``results/sweep-validation``: runs' curves and references)."""
    folder = ROOT / "results/sweep-validation"
    labels = {}
    for config in sorted(folder.glob("*_setting.txt")):
        labels[config.name[: -len("_setting.txt")]] = config.read_text().strip()
    return _curves_table(folder, labels)


def _compare_table(csvs: list[Path]) -> str:
    """The ``mrmel-sb3 compare`` markdown table of these evaluation CSVs."""
    sys.path.insert(0, str(ROOT))
    from mrmel_sb3.experiments.compare import compare, markdown, read_rows

    return markdown(compare(read_rows(csvs)))


def reproduction_seed0() -> str:
    """The default ``mrmel-sb3 reproduce`` (one training run per method): the seed-0 runs of the headline
    reproduction, which are exactly the default's runs (same settings, budget and seed)."""
    folder = ROOT / "results/reproduction/eval"
    return _compare_table(sorted(p for p in folder.glob("*.csv") if not re.search(r"_s\d+$", p.stem)))


def training_throughput() -> str:
    """AV decisions per second with learning (``benchmarks/training_throughput.py``)."""
    import statistics

    folder = ROOT / "benchmarks/results/training_throughput"
    rows = _read(folder / "throughput.csv")
    bound = {r["what"]: r["value"] for r in _read(folder / "bound.csv")}
    sides = {"mrmel": "MRMEL (inference on occupied slots)", "mrmel_all_slots": "MRMEL, inference on every slot",
             "ppo": 'plain `PPO("MlpPolicy")`'}  # fmt: skip
    by_rep: dict[str, dict[str, float]] = {}
    for r in rows:
        by_rep.setdefault(r["repeat"], {})[r["method"]] = float(r["decisions_per_s"])
    lines = ["| side | AV decisions/s (median) | ÷ plain PPO (median of repetitions) | fraction of the learner's FLOP bound |",
             "| --- | ---: | ---: | ---: |"]  # fmt: skip
    for side, label in sides.items():
        rate = statistics.median(float(r["decisions_per_s"]) for r in rows if r["method"] == side)
        ratio = statistics.median(v[side] / v["ppo"] for v in by_rep.values())
        frac = float(bound[f"{side}_fraction_of_bound"])
        lines.append(f"| {label} | {rate:.0f} | {ratio:.2f} | {frac:.0%} |")
    lines.append(f"| bound (matmul {float(bound['matmul_gflops_median']):.0f} GFLOP/s ÷ "
                 f"{float(bound['mrmel_flops_per_decision']) / 1e6:.1f} MFLOP per decision) | "
                 f"{float(bound['mrmel_bound_decisions_per_s']):.0f} | | 100% |")  # fmt: skip
    return "\n".join(lines) + "\n"


def _run_times(rows: list[dict[str, str]]) -> list[str]:
    """Header and one line per run of a ``times.csv``: its AV decisions and training minutes."""
    lines = ["| run | AV decisions | training (min) |", "| --- | ---: | ---: |"]
    return lines + [f"| {r['run']} | {int(r['av_decisions']):,} | {float(r['train_minutes']):.1f} |" for r in rows]


def reproduction_times() -> str:
    """Wall times of the headline reproduction's runs (``results/reproduction/times.csv``: each run's
    training from its config's write to its ``done.json``, and when its evaluation CSV was written)."""
    rows = _read(ROOT / "results/reproduction/times.csv")
    start = min(float(r["train_start"]) for r in rows)
    evals = sorted(float(r["eval_done"]) for r in rows if r["eval_done"])
    end = max(evals) if evals else max(float(r["train_end"]) for r in rows)
    seed0 = [r for r in rows if not re.search(r"_s\d+$", r["run"])]
    lines = _run_times(rows)
    lines.append(f"| **all runs, training in two parallel halves, then evaluation** | | "
                 f"**{(end - start) / 60:.0f} min wall** |")  # fmt: skip
    lines.append(f"| the one-run-per-method runs (what the default `reproduce` trains), training summed, each "
                 f"timed while the other half shared the cores | | "
                 f"{sum(float(r['train_minutes']) for r in seed0):.0f} min |")  # fmt: skip
    return "\n".join(lines) + "\n"


def default_reproduction_times() -> str:
    """The default ``mrmel-sb3 reproduce`` timed alone (``results/reproduction-default/times.csv``: each
    run's training wall time from its ``done.json``; ``wall.json``: the whole command, evaluation and
    figures included)."""
    folder = ROOT / "results/reproduction-default"
    rows = _read(folder / "times.csv")
    wall = json.loads((folder / "wall.json").read_text())
    lines = _run_times(rows)
    lines.append(f"| trainings summed | | {sum(float(r['train_minutes']) for r in rows):.1f} |")
    lines.append(f"| **`{wall['command']}`, alone on the machine: trainings, evaluations, table and figures** | | "
                 f"**{wall['wall_seconds'] / 60:.1f} min wall** |")  # fmt: skip
    return "\n".join(lines) + "\n"


def sweep32() -> str:
    """Session 5's validation on 32 tasks (``results/sweep-validation-32``): every held-out evaluation of
    every run, then each setting's mean of its final models over training seeds (``<run>_setting.txt``:
    setting, seed)."""
    folder = ROOT / "results/sweep-validation-32"
    head = ["| validation, 32 tasks, 1 traffic seed (% of all-human) | 30 % emission | 30 % throughput | 100 % emission | 100 % throughput |",
            "| --- | ---: | ---: | ---: | ---: |"]  # fmt: skip
    refs_lines = _reference_lines(_table(folder / "references_validation.csv"))
    settings: dict[str, list[tuple[int, list[tuple[int, list[float]]]]]] = {}
    for curve in folder.glob("*_eval_curve.csv"):
        run = curve.name[: -len("_eval_curve.csv")]
        setting, seed = (folder / f"{run}_setting.txt").read_text().split("\n")[:2]
        points = _curve_points(curve)
        settings.setdefault(setting, []).append((int(seed), points))
    runs, means = list(head), list(head)
    runs[0] = runs[0].replace("(% of all-human)", "(% of all-human), every held-out evaluation per training seed")
    means[0] = means[0].replace("(% of all-human)", "(% of all-human), final models, mean over training seeds")
    runs += refs_lines
    means += refs_lines
    for setting in sorted(settings):
        for train_seed, points in sorted(settings[setting]):
            for step, vals in points:
                runs.append(f"| {setting}, seed {train_seed}, {step / 1e6:.2f} M AV decisions | "
                            + " | ".join(f"{v:.2f}" for v in vals) + " |")  # fmt: skip
        n = len(settings[setting])
        mean = [sum(points[-1][1][i] for _, points in settings[setting]) / n for i in range(4)]
        means.append(f"| {setting} ({n} seed{'s' if n > 1 else ''}) | " + " | ".join(f"{v:.2f}" for v in mean) + " |")
    return "\n".join(runs) + "\n\n" + "\n".join(means) + "\n"


TASKGATE_SWEEP = ROOT / "results/sweep-validation-taskgate"
VALIDATION_32 = ROOT / "results/sweep-validation-32"


def taskgate_settings() -> dict[str, list[tuple[int, list[float]]]]:
    """Session 9's validation models by setting: ``setting -> [(training seed, the four benefits)]``, each
    model's ``<run>.csv`` of ``results/sweep-validation-taskgate`` (``<run>_setting.txt``: setting, seed)
    scored against the all-human baseline of ``results/sweep-validation-32``."""
    settings: dict[str, list[tuple[int, list[float]]]] = {}
    for setting_file in TASKGATE_SWEEP.glob("*_setting.txt"):
        run = setting_file.name[: -len("_setting.txt")]
        setting, seed = setting_file.read_text().split("\n")[:2]
        b = _benefits([VALIDATION_32 / "ref_idm.csv", TASKGATE_SWEEP / f"{run}.csv"])
        method = _read(TASKGATE_SWEEP / f"{run}.csv")[0]["method"]
        settings.setdefault(setting, []).append((int(seed), [b[(method, p)][i] for p in (0.3, 1.0) for i in (0, 2)]))
    return settings


def sweep_taskgate() -> str:
    """Session 9's validation of the task gate's residual policy (:func:`taskgate_settings`): every model,
    then each setting's mean."""
    head = ["| validation, 32 tasks, traffic seed 0 (% of all-human) | 30 % emission | 30 % throughput | 100 % emission | 100 % throughput |",
            "| --- | ---: | ---: | ---: | ---: |"]  # fmt: skip
    runs, means = list(head), list(head)
    means[0] = means[0].replace("(% of all-human)", "(% of all-human), mean over training seeds")
    runs += _reference_lines(_table(VALIDATION_32 / "references_validation.csv"))
    means += runs[2:4]
    settings = taskgate_settings()
    for setting in sorted(settings):
        for seed, vals in sorted(settings[setting]):
            runs.append(f"| {setting}, seed {seed} | " + " | ".join(f"{v:.2f}" for v in vals) + " |")
        n = len(settings[setting])
        mean = [sum(vals[i] for _, vals in settings[setting]) / n for i in range(4)]
        means.append(f"| {setting} ({n} seed{'s' if n > 1 else ''}) | " + " | ".join(f"{v:.2f}" for v in mean) + " |")
    return "\n".join(runs) + "\n\n" + "\n".join(means) + "\n"


def _include(path: str) -> Callable[[], str]:
    def make() -> str:
        return (ROOT / path).read_text()

    make.__doc__ = f"the table ``{path}`` as written by ``mrmel-sb3 compare``"
    return make


GENERATORS: dict[str, Callable[[], str]] = {
    "task-check": task_check,
    "quickstart": quickstart,
    "sweep": sweep,
    "sweep32": sweep32,
    "sweep-taskgate": sweep_taskgate,
    "training-throughput": training_throughput,
    "reproduction": _include("results/reproduction/table.md"),
    "reproduction-seed0": reproduction_seed0,
    "reproduction-times": reproduction_times,
    "default-reproduction": _include("results/reproduction-default/table.md"),
    "reproduction-taskgate": _include("results/reproduction-taskgate/table.md"),
    "reproduction-taskgate-32": _include("results/reproduction-taskgate/test32/table.md"),
    "reproduction-taskgate-158": _include("results/reproduction-taskgate/test158/table.md"),
    "default-reproduction-times": default_reproduction_times,
}


def render(text: str) -> str:
    """README text with every generated block rebuilt.

    :param text: README text
    :raises ValueError: on a block naming an unknown generator
    """

    def rebuild(m: re.Match[str]) -> str:
        name = m.group("name")
        if name not in GENERATORS:
            raise ValueError(f"README: generated block {name!r} is unknown; known: {sorted(GENERATORS)}")
        return m.group(1) + GENERATORS[name]() + m.group(4)

    return BLOCK.sub(rebuild, text)


def stale_blocks(text: str) -> list[str]:
    """Names of the generated blocks whose text differs from what the generators make.

    :param text: README text
    """
    fresh = {m.group("name"): m.group("body") for m in BLOCK.finditer(render(text))}
    return [m.group("name") for m in BLOCK.finditer(text) if m.group("body") != fresh[m.group("name")]]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="do not write; exit 1 when a table is stale")
    args = parser.parse_args(argv)
    text = README.read_text()
    if args.check:
        stale = stale_blocks(text)
        if stale:
            print(f"README.md: stale generated tables {stale}; run python tools/readme_tables.py")
            return 1
        print(f"README.md: {len(BLOCK.findall(text))} generated tables up to date")
        return 0
    README.write_text(render(text))
    print(f"README.md: {len(BLOCK.findall(text))} generated tables written")
    return 0


if __name__ == "__main__":
    sys.exit(main())
