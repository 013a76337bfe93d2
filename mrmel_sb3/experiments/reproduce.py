"""The one-command reproduction of the paper's table and figures, and the few-minute quick start.

:func:`reproduce` trains every method with :data:`REPRODUCE_SETTINGS`, evaluates them on the same
held-out tasks, and writes the table, the figures and a summary into one folder; an interrupted
reproduction resumes (finished trainings and evaluations are kept, an unfinished training continues from
its last checkpoint). :func:`quickstart` trains MRMEL for a few minutes and prints its benefit beside the
reference of AVs left to SUMO.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path

from mrmel_sb3.experiments.checkpoints import latest_checkpoint
from mrmel_sb3.experiments.citymap import read_city_roads, roads_source
from mrmel_sb3.experiments.compare import PAPER_ORDER, compare, read_rows, table, write_table
from mrmel_sb3.experiments.config import ExperimentConfig, load_config
from mrmel_sb3.experiments.evaluate import evaluate_method
from mrmel_sb3.experiments.factory import scenario_source
from mrmel_sb3.experiments.plots import (
    benefit_map_title,
    per_scenario_benefits,
    plot_benefit_distribution,
    plot_expert_usage,
    plot_learning_curves,
    reference_lines,
    time_space_figure,
)
from mrmel_sb3.experiments.runs import CURVE_FILE, RunPaths, default_configs_dir, is_trained
from mrmel_sb3.experiments.train import train
from mrmel_sb3.experiments.usage import expert_usage_table, plot_usage_by_feature, write_usage_table

#: Overrides of every method's config for the one-command reproduction (about 60 minutes on 2 cores).
REPRODUCE_SETTINGS: tuple[str, ...] = (
    "env.n_train_scenarios=2000",  # tasks of the train split drawn from (the paper trains on thousands)
    "env.n_test_scenarios=8",  # held-out tasks of the test split (other intersections)
    "env.eval_split=test",
    "env.n_sims=2",
    "train.checkpoint_freq=100000",
    "evaluate.seeds=[0, 1, 2]",
    "evaluate.penetration=[0.3, 1.0]",
)
REPRODUCE_BUDGET = 400_000
#: Methods trained ``train_seeds`` times (MRMEL and the strongest learned baseline).
DEFAULT_SEEDED_METHODS: tuple[str, ...] = ("mrmel", "mrtl")
#: MRMEL variants, in the table with ``variants=True``: soft gating (behind the recipe on validation).
VARIANTS: tuple[str, ...] = ("mrmel_soft",)
#: Training / evaluation order of a default reproduction: the table's (the paper's), after the baseline.
METHOD_ORDER = tuple(m for m in PAPER_ORDER if m != "idm" and m not in VARIANTS)


def reproduce_methods(methods: Sequence[str] | None, variants: bool = False) -> list[str]:
    """The methods a reproduction trains and evaluates, the all-human baseline ``idm`` first.

    :param methods: the methods asked for (default: :data:`METHOD_ORDER`)
    :param variants: add :data:`VARIANTS`
    """
    out = list(methods) if methods else list(METHOD_ORDER)
    out += [m for m in VARIANTS if variants and m not in out]
    return ["idm", *[m for m in out if m != "idm"]]  # the baseline every benefit is relative to


#: One reproduction job: (method, config with its training seed, run folder or ``None``, CSV name).
Job = tuple[str, ExperimentConfig, Path | None, str]


def _jobs(configs: dict[str, ExperimentConfig], runs: Path, train_seeds: int, seeded: Sequence[str]) -> list[Job]:
    """The trainings and evaluations of a reproduction; seed ``k > 0`` of a method is ``<method>_s<seed>``.

    :param configs: method -> config
    :param runs: folder of the run folders
    :param train_seeds: independently trained models of each of ``seeded``
    :param seeded: the methods trained ``train_seeds`` times
    """
    jobs: list[Job] = []
    for method, cfg in configs.items():
        n = train_seeds if (cfg.trains and method in seeded) else 1
        for k in range(n):
            seed = cfg.train.seed + k
            name = method if k == 0 else f"{method}_s{seed}"  # seed 0 keeps the single-run names
            job_cfg = replace(cfg, train=replace(cfg.train, seed=seed))
            jobs.append((method, job_cfg, runs / name if cfg.trains else None, name))
    return jobs


def reproduce(
    out: str | Path = "results",
    runs: str | Path = "runs",
    *,
    budget: int | None = None,
    methods: Sequence[str] | None = None,
    variants: bool = False,
    configs_dir: str | Path | None = None,
    train_seeds: int = 1,
    seeded_methods: Sequence[str] | None = None,
    overrides: Sequence[str] = (),
) -> Path:
    """Train every method, evaluate them on the same held-out tasks, tabulate and plot (``mrmel-sb3 reproduce``).

    :param out: folder for the table, the figures, the evaluation CSVs and the summary ``README.md``
    :param runs: folder for the training runs
    :param budget: training budget per method in AV decisions (default: :data:`REPRODUCE_BUDGET`)
    :param methods: methods to train and evaluate (default: :data:`METHOD_ORDER`; ``idm`` is always added)
    :param variants: add :data:`VARIANTS`
    :param configs_dir: folder of the YAML configs (default: the packaged ones)
    :param train_seeds: independently trained models of each of ``seeded_methods``
    :param seeded_methods: methods trained ``train_seeds`` times (default: :data:`DEFAULT_SEEDED_METHODS`)
    :param overrides: ``KEY=VALUE`` overrides of every method's config, after the reproduction's settings
    :return: the summary ``README.md``
    :raises ValueError: an invalid argument or a missing config, before any training
    """
    configs_path = Path(configs_dir) if configs_dir else default_configs_dir()
    budget = budget if budget is not None else REPRODUCE_BUDGET
    if budget < 1:
        raise ValueError(f"--budget={budget} is invalid; must be >= 1 AV decision")
    all_methods = reproduce_methods(methods, variants)
    # one held-out evaluation half-way through training and one at its end: the learning curves
    settings = [*REPRODUCE_SETTINGS, f"train.av_decisions={budget}", f"train.eval_freq={max(1, budget // 2)}",
                *overrides]  # fmt: skip
    if train_seeds < 1:
        raise ValueError(f"--train-seeds={train_seeds} is invalid; must be >= 1")
    seeded = list(seeded_methods or DEFAULT_SEEDED_METHODS)
    unknown = [m for m in seeded if m not in all_methods]
    if train_seeds > 1 and unknown:
        raise ValueError(f"--seeded-methods: {unknown} are not among the methods {all_methods}")
    configs = {}
    for method in all_methods:
        path = configs_path / f"{method}.yaml"
        if not path.is_file():
            raise ValueError(
                f"--methods: no config {str(path)!r}; allowed: {sorted(p.stem for p in configs_path.glob('*.yaml'))}"
            )
        configs[method] = load_config(path, settings)
    out, runs = Path(out), Path(runs)
    jobs = _jobs(configs, runs, train_seeds, seeded)
    started = time.time()
    seeds_note = f", {train_seeds} training seeds for {seeded}" if train_seeds > 1 else ""
    print(f"reproduce: {len(all_methods)} methods, budget {budget} AV decisions each{seeds_note}; "
          f"settings: {' '.join(settings)}")  # fmt: skip
    for _, cfg, run_dir, name in jobs:
        if run_dir is not None:
            if is_trained(run_dir, budget):
                print(f"[{name}] trained already ({run_dir})")
            else:
                print(f"[{name}] training ({budget} AV decisions, seed {cfg.train.seed})")
                train(cfg, run_dir, resume=latest_checkpoint(RunPaths(run_dir).checkpoints) is not None)
    workers = max(cfg.env.n_sims for cfg in configs.values())
    csvs = []
    for _, cfg, run_dir, name in jobs:
        csv_path = out / "eval" / f"{name}.csv"
        if not csv_path.is_file():
            print(f"[{name}] evaluating on held-out scenarios")
            evaluate_method(cfg, run_dir, csv_path, workers)
        csvs.append(csv_path)
    rows = read_rows(csvs)
    results = compare(rows)
    _, md_path = write_table(results, out)
    figures = []
    if "mrmel" in configs:
        figures.append(plot_expert_usage(RunPaths(runs / "mrmel").tensorboard, out / "expert_usage_mrmel.png",
                                         title="MRMEL: use of each nominal policy during training"))  # fmt: skip
        full = [r for r in rows if r["method"] == "idm" or float(r["penetration"]) == 1.0]
        source = roads_source(full)
        figures.append(plot_benefit_distribution(per_scenario_benefits(full, "mrmel"), out / "benefits_mrmel_100.png",
                                                 title=benefit_map_title(full, "mrmel", penetration=1.0),
                                                 roads=read_city_roads(source) if source else None))  # fmt: skip
        horizon = configs["mrmel"].env.horizon
        figures.append(time_space_figure(str(runs / "mrmel"), out / "time_space_mrmel.png", horizon=horizon))
        figures.append(time_space_figure("idm", out / "time_space_idm.png", horizon=horizon))
        # which expert MRMEL uses where: per penetration and by scenario feature, at evaluation
        usage = expert_usage_table([r for r in rows if r["method"] == "mrmel"])
        write_usage_table(usage, out)
        figures.append(plot_usage_by_feature(usage, out / "expert_usage.png"))
    curve_runs = [run_dir for _, _, run_dir, _ in jobs if run_dir is not None and (run_dir / CURVE_FILE).is_file()]
    if curve_runs:
        # the fixed controllers' cells of the table, as the curves' reference lines
        fixed = {m for m, c in configs.items() if not c.trains}
        refs = reference_lines({k: b for k, b in results.items() if k[0] in fixed})
        figures.append(plot_learning_curves(curve_runs, out / "learning_curves.png", references=refs))
    minutes = (time.time() - started) / 60
    base = configs["idm"]
    summary = [
        f"# Reproduction ({time.strftime('%Y-%m-%d')})",
        "",
        f"Budget: {budget} AV decisions of training per method; held-out tasks: {base.env.n_test_scenarios} "
        f"from {scenario_source(base.env)}; traffic seeds {base.evaluate.seeds}; horizon {base.env.horizon:g} s; "
        f"wall time {minutes:.1f} min (this invocation).",
        "",
        "Training runs per learned method: "
        + ", ".join(f"{m} {sum(1 for j in jobs if j[0] == m)}" for m, c in configs.items() if c.trains)
        + " (a cell of a method with one run rests on that single training run; its ± spans traffic seeds only).",
        "",
        f"Settings: `{' '.join(settings)}`",
        "",
        "Benefits in % relative to the all-human IDM baseline (IntersectionZoo's aggregate ratio of sums, ",
        "throughput rule applied), ± 95 % CI over seeds.",
        "",
        md_path.read_text(),
        *[f"![{p.stem}]({p.name})" for p in figures],
        "",
    ]
    readme = out / "README.md"
    readme.write_text("\n".join(summary))
    print(md_path.read_text())
    print(f"wrote {readme}, {md_path} and {len(figures)} figures in {minutes:.1f} min")
    return readme


def quickstart_banner(cfg: ExperimentConfig, cfg_path: Path) -> str:
    """The quick start's first line: what trains, on which split's tasks, and where it is evaluated.

    :param cfg: the quick-start config
    :param cfg_path: its file
    """
    env = cfg.env
    if env.dataset is not None:
        # training tasks come from the train split; scenario_source names the held-out split of the rows
        source = f"{env.dataset} ({env.tasks} tasks)"
        where = f"the train split of {source}"
        held_out = f"its {env.eval_split} split"
    else:
        where = f"the training part of profile {env.profile} (seed {env.scenario_seed})"
        held_out = "its held-out part"
    return (
        f"quickstart: MRMEL (pool of five: {', '.join(cfg.experts)}) trained on {env.n_train_scenarios} tasks from "
        f"{where}, {cfg.train.av_decisions} AV decisions; evaluated on {env.n_test_scenarios} held-out tasks from "
        f"{held_out}; config {cfg_path}"
    )


def quickstart(timesteps: int | None = None, out: str | Path = "runs/quickstart") -> Path:
    """A few minutes of MRMEL training and a readable evaluation (``mrmel-sb3 quickstart``).

    :param timesteps: training budget in AV decisions (default: the quick-start config's)
    :param out: run and evaluation folder
    :return: the evaluation CSV of MRMEL
    """
    out = Path(out)
    overrides = [f"train.av_decisions={timesteps}"] if timesteps is not None else []
    cfg_path = default_configs_dir() / "quickstart.yaml"
    cfg = load_config(cfg_path, overrides)
    print(quickstart_banner(cfg, cfg_path))
    run_dir = out / "run"
    if not is_trained(run_dir, cfg.train.av_decisions):
        train(cfg, run_dir, resume=latest_checkpoint(RunPaths(run_dir).checkpoints) is not None)
    print(f"evaluating on {cfg.env.n_test_scenarios} held-out tasks against the all-human baseline ...")
    # the baseline and the reference on the quick start's tasks, seeds and penetrations
    same = [f"env.{k}={v}" for k, v in (
        ("n_train_scenarios", cfg.env.n_train_scenarios), ("n_test_scenarios", cfg.env.n_test_scenarios),
        ("horizon", cfg.env.horizon), ("scenario_seed", cfg.env.scenario_seed))] + [
        f"evaluate.seeds={cfg.evaluate.seeds}", f"evaluate.penetration={cfg.evaluate.penetration}"]  # fmt: skip
    base = load_config(default_configs_dir() / "idm.yaml", same)
    reference = load_config(default_configs_dir() / "sumo.yaml", same)
    csvs = [evaluate_method(base, None, out / "eval_idm.csv", cfg.env.n_sims),
            evaluate_method(cfg, run_dir, out / "eval_mrmel.csv", cfg.env.n_sims),
            evaluate_method(reference, None, out / "eval_sumo.csv", cfg.env.n_sims)]  # fmt: skip
    results = compare(read_rows(csvs))
    header, body = table(results)
    rows = {row[0]: row for row in body}
    print("\nBenefit over all-human driving (positive = better; % of the baseline), MRMEL beside the reference of")
    print("AVs with the AV vehicle type left to SUMO (no control): the vehicle's own effect, before any controller:")
    print(f"  {'':40s} {'MRMEL':>16s} {'AVs left to SUMO':>18s}")
    for i, name in enumerate(header[1:], start=1):
        print(f"  {name:40s} {rows['mrmel'][i]:>16s} {rows['sumo'][i]:>18s}")
    print(f"\nTensorBoard: tensorboard --logdir {RunPaths(run_dir).tensorboard}\nCSV: {csvs[1]}")
    return csvs[1]
