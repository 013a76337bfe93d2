"""Generate the result tables of the README, the docs and the research log from the committed result files.

Every measured table of ``README.md``, ``docs/guide/results.rst`` and ``research/log/*.md`` sits between two
markers and is rebuilt by the generator ``NAME`` below from files committed under ``results/``,
``research/results/`` or ``benchmarks/results/``, so that no number of those tables is typed by hand.
In Markdown::

    <!-- generated: NAME -->
    | ... the table ... |
    <!-- end generated -->

and in reStructuredText (the same rows as a ``list-table``)::

    .. generated: NAME

    .. list-table:: ...

    .. end generated

Usage::

    python tools/readme_tables.py           # rewrite the tables in every target file
    python tools/readme_tables.py --check   # exit 1 (naming the files and tables) when one differs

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
RESULTS_RST = ROOT / "docs" / "guide" / "results.rst"
RESEARCH_LOG = ROOT / "research" / "log"
#: a generated block of a Markdown file
BLOCK = re.compile(r"(<!-- generated: (?P<name>[\w-]+) -->\n)(?P<body>.*?)(<!-- end generated -->)", re.S)
#: a generated block of a reStructuredText file
RST_BLOCK = re.compile(r"(\.\. generated: (?P<name>[\w-]+)\n)(?P<body>.*?)(\.\. end generated\n)", re.S)


def _read(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as fh:
        return list(csv.DictReader(fh))


def _benefits(csvs: list[Path]) -> dict[tuple[str, float], tuple[float, float, float, float]]:
    """``(method, penetration) -> (emission, emission CI, throughput, throughput CI)`` from evaluation CSVs."""
    sys.path.insert(0, str(ROOT))
    from mrmel_sb3.experiments.compare import compare, read_rows

    return {
        (m, p): (b.emission, b.emission_ci, b.throughput, b.throughput_ci)
        for (m, _, p), b in compare(read_rows(csvs)).items()
    }


def _table(csv_path: Path) -> dict[tuple[str, float], dict[str, str]]:
    return {(r["method"], float(r["penetration"])): r for r in _read(csv_path)}


def task_check() -> str:
    """Fixed controllers on 40 real tasks (``benchmarks/task_check.py``)."""
    t = _table(ROOT / "benchmarks/results/task_check/table.csv")
    labels = {"sumo": "AVs left to SUMO (AV vehicle type, no control)", "glosa": "GLOSA"}
    lines = [
        "| controller | 30 % emission | 30 % throughput | 100 % emission | 100 % throughput |",
        "| --- | --- | --- | --- | --- |",
    ]
    for method, label in labels.items():
        cells = []
        for pen in (0.3, 1.0):
            r = t[(method, pen)]
            cells += [
                f"{float(r['emission_benefit_pct']):.2f} ± {float(r['emission_ci95']):.2f}",
                f"{float(r['throughput_benefit_pct']):.2f} ± {float(r['throughput_ci95']):.2f}",
            ]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def quickstart() -> str:
    """The quick start's evaluation (``results/quickstart``: the CSVs ``mrmel-sb3 quickstart`` wrote)."""
    folder = ROOT / "results/quickstart"
    b = _benefits([folder / f"eval_{m}.csv" for m in ("idm", "mrmel", "sumo")])
    lines = [
        "| % of the all-human baseline | MRMEL (quick start) | AVs left to SUMO (no control) |",
        "| --- | ---: | ---: |",
    ]
    for pen in (0.3, 1.0):
        for i, what in ((0, "emission"), (2, "throughput")):
            lines.append(
                f"| {pen * 100:g} % AVs, {what} benefit | {b[('mrmel', pen)][i]:.2f} | {b[('sumo', pen)][i]:.2f} |"
            )
    return "\n".join(lines) + "\n"


#: the benefit columns of the validation tables' header
_BENEFIT_HEADER = "| 30 % emission | 30 % throughput | 100 % emission | 100 % throughput |"

#: the four benefit cells of a row: (penetration, column) in the tables' order
_CELLS = [(p, k) for p in (0.3, 1.0) for k in ("emission_benefit_pct", "throughput_benefit_pct")]


def _reference_lines(refs: dict[tuple[str, float], dict[str, str]]) -> list[str]:
    """The SUMO and GLOSA rows of a validation table."""
    return [
        f"| {label} | " + " | ".join(f"{float(refs[(m, p)][k]):.2f}" for p, k in _CELLS) + " |"
        for m, label in (("sumo", "AVs left to SUMO (no control)"), ("glosa", "GLOSA"))
    ]


def _curve_points(curve: Path) -> list[tuple[int, list[float]]]:
    """``(AV decisions, the four benefits)`` of every held-out evaluation in an ``eval_curve.csv``."""
    by_step: dict[int, dict[float, dict[str, str]]] = {}
    for r in _read(curve):
        by_step.setdefault(int(r["av_decisions"]), {})[float(r["penetration"])] = r
    return [(step, [float(pens[p][k]) for p, k in _CELLS]) for step, pens in sorted(by_step.items())]


def _curves_table(folders: list[Path], labels: dict[str, str] | None = None) -> str:
    """References (``references_validation.csv`` of the first folder) and every ``<run>_eval_curve.csv`` of
    the folders, one line per held-out evaluation; ``labels`` names the runs (default: the file names)."""
    lines = [f"| validation, 1 seed (% of all-human) {_BENEFIT_HEADER}", "| --- | ---: | ---: | ---: | ---: |"]
    lines += _reference_lines(_table(folders[0] / "references_validation.csv"))

    def run_of(curve: Path) -> str:
        return curve.name[: -len("_eval_curve.csv")]

    curves = [c for folder in folders for c in folder.glob("*_eval_curve.csv")]
    # by label, so that the runs of one setting stay together
    for curve in sorted(curves, key=lambda c: (labels or {}).get(run_of(c), run_of(c))):
        run = run_of(curve)
        name = (labels or {}).get(run, f"{_read(curve)[0]['method']} `{run}`")
        for step, vals in _curve_points(curve):
            lines.append(f"| {name}, {step / 1e6:.2f} M AV decisions | " + " | ".join(f"{v:.2f}" for v in vals) + " |")
    return "\n".join(lines) + "\n"


#: the 16-task validation sweep: the runs of the package's settings, and those of the variants since moved
SWEEP_16 = ROOT / "results/sweep-validation"
SWEEP_16_RESEARCH = ROOT / "research/results/sweep-validation"


def _sweep(folders: list[Path]) -> str:
    labels = {}
    for folder in folders:
        for config in sorted(folder.glob("*_setting.txt")):
            labels[config.name[: -len("_setting.txt")]] = config.read_text().strip()
    return _curves_table(folders, labels)


def sweep() -> str:
    """The validation sweep that chose the recipe (``results/sweep-validation``: runs' curves and references)."""
    return _sweep([SWEEP_16])


def sweep_all() -> str:
    """The same sweep with the runs of the variants since moved to ``research/results/sweep-validation``."""
    return _sweep([SWEEP_16, SWEEP_16_RESEARCH])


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
    sides = {
        "mrmel": "MRMEL (inference on occupied slots)",
        "mrmel_all_slots": "MRMEL, inference on every slot",
        "ppo": 'plain `PPO("MlpPolicy")`',
    }
    by_rep: dict[str, dict[str, float]] = {}
    for r in rows:
        by_rep.setdefault(r["repeat"], {})[r["method"]] = float(r["decisions_per_s"])
    lines = [
        "| side | AV decisions/s (median) | ÷ plain PPO (median of repetitions) "
        "| fraction of the learner's FLOP bound |",
        "| --- | ---: | ---: | ---: |",
    ]
    for side, label in sides.items():
        rate = statistics.median(float(r["decisions_per_s"]) for r in rows if r["method"] == side)
        ratio = statistics.median(v[side] / v["ppo"] for v in by_rep.values())
        frac = float(bound[f"{side}_fraction_of_bound"])
        lines.append(f"| {label} | {rate:.0f} | {ratio:.2f} | {frac:.0%} |")
    lines.append(
        f"| bound (matmul {float(bound['matmul_gflops_median']):.0f} GFLOP/s ÷ "
        f"{float(bound['mrmel_flops_per_decision']) / 1e6:.1f} MFLOP per decision) | "
        f"{float(bound['mrmel_bound_decisions_per_s']):.0f} | | 100% |"
    )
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
    lines.append(
        f"| **all runs, training in two parallel halves, then evaluation** | | **{(end - start) / 60:.0f} min wall** |"
    )
    lines.append(
        f"| the one-run-per-method runs (what the default `reproduce` trains), training summed, each "
        f"timed while the other half shared the cores | | "
        f"{sum(float(r['train_minutes']) for r in seed0):.0f} min |"
    )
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
    lines.append(
        f"| **`{wall['command']}`, alone on the machine: trainings, evaluations, table and figures** | | "
        f"**{wall['wall_seconds'] / 60:.1f} min wall** |"
    )
    return "\n".join(lines) + "\n"


VALIDATION_32 = ROOT / "results/sweep-validation-32"
VALIDATION_32_RESEARCH = ROOT / "research/results/sweep-validation-32"


def _sweep32(folders: list[Path], runs_matching: str = r".*") -> str:
    """The validation on 32 tasks: every held-out evaluation of every run whose name matches
    ``runs_matching``, then each setting's mean of its final models over training seeds
    (``<run>_setting.txt``: setting, seed); references from ``results/sweep-validation-32``."""
    head = [
        f"| validation, 32 tasks, 1 traffic seed (% of all-human) {_BENEFIT_HEADER}",
        "| --- | ---: | ---: | ---: | ---: |",
    ]
    refs_lines = _reference_lines(_table(VALIDATION_32 / "references_validation.csv"))
    settings: dict[str, list[tuple[int, list[tuple[int, list[float]]]]]] = {}
    for folder in folders:
        for curve in folder.glob("*_eval_curve.csv"):
            run = curve.name[: -len("_eval_curve.csv")]
            if not re.fullmatch(runs_matching, run):
                continue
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
                runs.append(
                    f"| {setting}, seed {train_seed}, {step / 1e6:.2f} M AV decisions | "
                    + " | ".join(f"{v:.2f}" for v in vals)
                    + " |"
                )
        n = len(settings[setting])
        mean = [sum(points[-1][1][i] for _, points in settings[setting]) / n for i in range(4)]
        means.append(f"| {setting} ({n} seed{'s' if n > 1 else ''}) | " + " | ".join(f"{v:.2f}" for v in mean) + " |")
    return "\n".join(runs) + "\n\n" + "\n".join(means) + "\n"


def sweep32() -> str:
    """The validation on 32 tasks of the package's settings (``results/sweep-validation-32``)."""
    return _sweep32([VALIDATION_32])


#: runs of the research log's entries on the 32 validation tasks (by run name)
_GATE_CREDIT_RUNS = r"mrmel_(cf|cfb|avidm|duo|hold40)_s\d|m\w+_std16_s0|mrmel_soft_s3|mrmel_recipe\w*_mc0[68]"
_HANDOVER_RUNS = r"mrmel_sumo\w*"


def log_validation32() -> str:
    """Research log, 2026-12-15: the recipe over training seeds and the first settings on 32 tasks."""
    return _sweep32([VALIDATION_32, VALIDATION_32_RESEARCH], rf"(?!({_GATE_CREDIT_RUNS}|{_HANDOVER_RUNS})$).*")


def log_gate_credit() -> str:
    """Research log, 2026-12-15: the gate's own credit, larger and smaller pools, holds, the fallback rule."""
    return _sweep32([VALIDATION_32, VALIDATION_32_RESEARCH], _GATE_CREDIT_RUNS)


def log_handover() -> str:
    """Research log, 2026-12-18: an expert that hands the step over to SUMO's driver (``mrmel_sumo``)."""
    return _sweep32([VALIDATION_32, VALIDATION_32_RESEARCH], _HANDOVER_RUNS)


TASKGATE_SWEEP = ROOT / "research/results/sweep-validation-taskgate"


def taskgate_settings() -> dict[str, list[tuple[int, list[float]]]]:
    """The task gate's validation models by setting: ``setting -> [(training seed, the four benefits)]``,
    each model's ``<run>.csv`` of ``research/results/sweep-validation-taskgate`` (``<run>_setting.txt``:
    setting, seed) scored against the all-human baseline of ``results/sweep-validation-32``."""
    settings: dict[str, list[tuple[int, list[float]]]] = {}
    for setting_file in TASKGATE_SWEEP.glob("*_setting.txt"):
        run = setting_file.name[: -len("_setting.txt")]
        setting, seed = setting_file.read_text().split("\n")[:2]
        b = _benefits([VALIDATION_32 / "ref_idm.csv", TASKGATE_SWEEP / f"{run}.csv"])
        method = _read(TASKGATE_SWEEP / f"{run}.csv")[0]["method"]
        settings.setdefault(setting, []).append((int(seed), [b[(method, p)][i] for p in (0.3, 1.0) for i in (0, 2)]))
    return settings


def sweep_taskgate() -> str:
    """The validation of the task gate's residual policy (:func:`taskgate_settings`): every model, then each
    setting's mean."""
    head = [
        f"| validation, 32 tasks, traffic seed 0 (% of all-human) {_BENEFIT_HEADER}",
        "| --- | ---: | ---: | ---: | ---: |",
    ]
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
    "sweep-all": sweep_all,
    "sweep32": sweep32,
    "log-validation32": log_validation32,
    "log-gate-credit": log_gate_credit,
    "log-handover": log_handover,
    "sweep-taskgate": sweep_taskgate,
    "training-throughput": training_throughput,
    "reproduction": _include("results/reproduction/table.md"),
    "reproduction-seed0": reproduction_seed0,
    "reproduction-times": reproduction_times,
    "default-reproduction": _include("results/reproduction-default/table.md"),
    "reproduction-taskgate": _include("research/results/reproduction-taskgate/table.md"),
    "reproduction-taskgate-32": _include("research/results/reproduction-taskgate/test32/table.md"),
    "reproduction-taskgate-158": _include("research/results/reproduction-taskgate/test158/table.md"),
    "default-reproduction-times": default_reproduction_times,
    "generic-benchmark": _include("benchmarks/results/generic/table.md"),
}


def _rst_cell(cell: str) -> str:
    """A Markdown table cell as reST inline text (````code```` for ```code```)."""
    return re.sub(r"(?<!`)`([^`]+)`(?!`)", r"``\1``", cell.strip())


def to_rst(markdown: str) -> str:
    """Markdown pipe tables (separated by blank lines) as reST ``list-table`` directives, the same rows.

    :param markdown: what a generator makes: one or more tables, a header row and a ``---`` row each
    """
    out = []
    for table in (t for t in markdown.strip().split("\n\n") if t.strip()):
        rows = [[_rst_cell(c) for c in line.strip().strip("|").split("|")] for line in table.strip().splitlines()]
        if len(rows) < 2 or not all(set(c) <= set("-: ") for c in rows[1]):
            raise ValueError(f"not a Markdown table: {table[:80]!r}")
        lines = [".. list-table::", "   :header-rows: 1", ""]
        for row in [rows[0], *rows[2:]]:
            for i, cell in enumerate(row):
                lines.append(("   * -" if i == 0 else "     -") + (f" {cell}" if cell else ""))
        out.append("\n".join(lines))
    return "\n\n".join(out)


def _pattern(path: Path) -> re.Pattern[str]:
    return RST_BLOCK if path.suffix == ".rst" else BLOCK


def _make(name: str, path: Path) -> str:
    """The body of block ``name`` in a file like ``path`` (Markdown, or reST with blank lines around)."""
    if name not in GENERATORS:
        raise ValueError(f"{path.name}: generated block {name!r} is unknown; known: {sorted(GENERATORS)}")
    table = GENERATORS[name]()
    return "\n" + to_rst(table) + "\n\n" if path.suffix == ".rst" else table


def render(text: str, path: Path = README) -> str:
    """The text of a target file with every generated block rebuilt.

    :param text: the file's text
    :param path: the file (its suffix selects Markdown or reST markers)
    :raises ValueError: on a block naming an unknown generator
    """

    def rebuild(m: re.Match[str]) -> str:
        return m.group(1) + _make(m.group("name"), path) + m.group(4)

    return _pattern(path).sub(rebuild, text)


def stale_blocks(text: str, path: Path = README) -> list[str]:
    """Names of the generated blocks whose text differs from what the generators make.

    :param text: the file's text
    :param path: the file (its suffix selects Markdown or reST markers)
    """
    pattern = _pattern(path)
    fresh = {m.group("name"): m.group("body") for m in pattern.finditer(render(text, path))}
    return [m.group("name") for m in pattern.finditer(text) if m.group("body") != fresh[m.group("name")]]


def targets() -> list[Path]:
    """The files with generated tables: the README, the docs' guide pages (``results.rst`` among them) and
    the research log's entries."""
    docs = sorted(RESULTS_RST.parent.glob("*.rst"))
    return [p for p in (README, *docs, *sorted(RESEARCH_LOG.glob("*.md"))) if p.is_file()]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="do not write; exit 1 when a table is stale")
    args = parser.parse_args(argv)
    status = 0
    for path in targets():
        text = path.read_text()
        name = path.relative_to(ROOT)
        n = len(_pattern(path).findall(text))
        if n == 0:
            continue
        if args.check:
            stale = stale_blocks(text, path)
            if stale:
                print(f"{name}: stale generated tables {stale}; run python tools/readme_tables.py")
                status = 1
            else:
                print(f"{name}: {n} generated tables up to date")
            continue
        path.write_text(render(text, path))
        print(f"{name}: {n} generated tables written")
    return status


if __name__ == "__main__":
    sys.exit(main())
