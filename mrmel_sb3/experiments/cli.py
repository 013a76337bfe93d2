"""The ``mrmel-sb3`` command line: train, evaluate, compare, plot, reproduce, quickstart.

The only place that parses arguments: each command calls a library function with typed arguments
(:mod:`~mrmel_sb3.experiments.train`, :mod:`~mrmel_sb3.experiments.evaluate`,
:mod:`~mrmel_sb3.experiments.compare`, :mod:`~mrmel_sb3.experiments.plots`,
:mod:`~mrmel_sb3.experiments.reproduce`). Every user error ends as one line ``mrmel-sb3: error: ...`` and
exit status 2, never a traceback. Run it as ``mrmel-sb3``, ``python -m mrmel_sb3`` or
``python -m mrmel_sb3.experiments.cli``.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from collections.abc import Sequence
from pathlib import Path

from mrmel_sb3.ecodriving.emissions import EMISSION_MODEL_NAMES
from mrmel_sb3.ecodriving.ray_backend import BACKENDS
from mrmel_sb3.experiments.checkpoints import latest_checkpoint
from mrmel_sb3.experiments.citymap import read_city_roads, roads_source
from mrmel_sb3.experiments.compare import compare, read_rows, write_table
from mrmel_sb3.experiments.config import load_config
from mrmel_sb3.experiments.evaluate import evaluate
from mrmel_sb3.experiments.plots import (
    benefit_map_title,
    per_scenario_benefits,
    plot_benefit_distribution,
    plot_expert_usage,
    plot_learning_curves,
    reference_lines,
    time_space_figure,
)
from mrmel_sb3.experiments.reproduce import quickstart, reproduce
from mrmel_sb3.experiments.runs import RunPaths
from mrmel_sb3.experiments.train import train_from_config
from mrmel_sb3.experiments.usage import expert_usage_table, plot_usage_by_feature, write_usage_table
from mrmel_sb3.version import __version__


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="mrmel-sb3", description="MRMEL for Stable-Baselines3: eco-driving on SUMO")
    parser.add_argument("--version", action="version", version=f"mrmel-sb3 {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("train", help="train a method from a YAML config (configs/*.yaml)")
    p.add_argument("config", help="YAML config file, or a packaged config's name (mrmel, mrtl, glosa, ...)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config value by its dotted path, e.g. --set ppo.learning_rate=3e-4")  # fmt: skip
    p.add_argument("--out", default=None, help="run folder (default: <train.output_dir>/<method>)")
    p.add_argument("--resume", action="store_true", help="continue from the last checkpoint in the run folder")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    p.add_argument("--backend", choices=BACKENDS, default=None,
                   help="where the simulations run: local worker processes or Ray actors "
                        "(default: the config's env.backend, local)")  # fmt: skip
    p.add_argument("--ray-address", default=None,
                   help="Ray cluster address for --backend ray: auto, HOST:6379 or ray://HOST:10001 "
                        "(default: a local instance on 127.0.0.1)")  # fmt: skip

    p = sub.add_parser("evaluate", help="evaluate a trained model or a built-in controller on a scenario set")
    p.add_argument(
        "what",
        help="a run folder / model .zip, a built-in controller: idm (baseline), glosa, sumo (AVs left to SUMO), "
        "or expert:<name>, one built-in expert of the pools driving every AV (e.g. expert:idm_av)",
    )
    p.add_argument("--config", default=None, help="config of the trained model (default: the run folder's config.yaml)")
    p.add_argument("--profile", default=None, help="built-in scenario profile (default: the config's)")
    p.add_argument("--dataset", default=None,
                   help="IntersectionZoo city or intersection folder instead of a profile "
                        "(default: the config's)")  # fmt: skip
    p.add_argument("--split", choices=("test", "train", "all"), default="test",
                   help="test: the config's held-out split (env.eval_split: test or validation); train; all "
                        "(default: %(default)s)")  # fmt: skip
    p.add_argument("--n-scenarios", type=int, default=None,
                   help="only the first N scenarios of the split "
                        "(default: all of them, env.n_test_scenarios for test)")  # fmt: skip
    p.add_argument("--penetration", type=float, action="append", default=None,
                   help="AV penetration, repeatable "
                        "(default: the config's evaluate.penetration; [0.3, 1.0] in the packaged configs)")  # fmt: skip
    p.add_argument("--seeds", type=int, nargs="+", default=None,
                   help="simulation seeds "
                        "(default: the config's evaluate.seeds; [0, 1, 2] in the packaged configs)")  # fmt: skip
    p.add_argument("--horizon", type=float, default=None, help="episode length in s (default: the config's)")
    p.add_argument("--method", default=None,
                   help="method name written in the CSV (default: the config's method, or the controller's name; "
                        "<name>_expert for expert:<name>)")  # fmt: skip
    p.add_argument("--emission-model", choices=EMISSION_MODEL_NAMES, default=None,
                   help="CO2 model: neuralmoves (the paper's MOVES surrogates, default) or sumo (HBEFA4)")  # fmt: skip
    p.add_argument("--residual-scale", type=float, default=1.0,
                   help="factor on a trained model's residual; 0 applies its chosen experts alone, an ablation "
                        "(default: %(default)s)")  # fmt: skip
    p.add_argument("--workers", type=int, default=1, help="local worker processes (default: %(default)s)")
    p.add_argument(
        "--backend", choices=BACKENDS, default="local", help="where to run the episodes (default: %(default)s)"
    )
    p.add_argument("--ray-address", default=None, help="Ray cluster address (default: start a local instance)")
    p.add_argument("--out", required=True, help="per-scenario CSV to write")

    p = sub.add_parser("compare", help="the paper's Table 1 from evaluation CSVs")
    p.add_argument("csv", nargs="+", help="evaluation CSVs (the baseline's included)")
    p.add_argument("--baseline", default="idm", help="baseline method name (default: %(default)s)")
    p.add_argument("--out", default="results", help="folder for table.csv and table.md (default: %(default)s)")

    p = sub.add_parser("plot", help="figures: expert usage, time-space diagram, benefit distribution")
    kinds = p.add_subparsers(dest="kind", required=True)
    q = kinds.add_parser("usage", help="expert usage over training (Figure 4) from TensorBoard logs")
    q.add_argument("logdir", help="TensorBoard folder of a run")
    q.add_argument("--out", default="results/expert_usage.png", help="PNG to write (default: %(default)s)")
    q = kinds.add_parser("curves", help="held-out benefit against AV decisions for training runs (learning curves)")
    q.add_argument("runs", nargs="+",
                   help="training run folders (each with the eval_curve.csv training writes), or "
                        "<name>_eval_curve.csv files as results/*/runs/ keep them, or folders of those")  # fmt: skip
    q.add_argument("--reference", nargs="+", default=[], metavar="CSV",
                   help="evaluation CSVs of fixed controllers and the baseline on the same held-out tasks: "
                        "dashed lines")  # fmt: skip
    q.add_argument("--colour-by", choices=("method", "run"), default="method",
                   help="one colour per method (training seeds alike) or per run (a sweep) "
                        "(default: %(default)s)")  # fmt: skip
    q.add_argument("--out", default="results/learning_curves.png", help="PNG to write (default: %(default)s)")
    q = kinds.add_parser("time-space", help="time-space diagram of one scenario (Figure 3)")
    q.add_argument("what", help="a run folder / model .zip, idm / glosa / sumo, or expert:<name>")
    q.add_argument("--config", default=None, help="config of the model (default: the run folder's config.yaml)")
    q.add_argument("--profile", default=None, help="built-in scenario profile (default: the config's)")
    q.add_argument("--dataset", default=None, help="IntersectionZoo city or folder (default: the config's)")
    q.add_argument("--scenario", type=int, default=0, help="index in the held-out split (default: %(default)s)")
    q.add_argument("--penetration", type=float, default=1.0, help="AV penetration (default: %(default)s)")
    q.add_argument("--seed", type=int, default=0, help="simulation seed (default: %(default)s)")
    q.add_argument("--horizon", type=float, default=300.0, help="seconds simulated (default: %(default)s)")
    q.add_argument("--out", default="results/time_space.png", help="PNG to write (default: %(default)s)")
    q = kinds.add_parser("benefits", help="per-task emission and throughput benefit on the city's map (Figure 2)")
    q.add_argument("csv", nargs="+", help="evaluation CSVs of the method and the baseline")
    q.add_argument("--method", required=True, help="method whose per-scenario benefit is drawn")
    q.add_argument("--baseline", default="idm", help="baseline method name (default: %(default)s)")
    q.add_argument("--penetration", type=float, default=None, help="only this AV penetration (default: all rows)")
    q.add_argument("--out", default="results/benefits.png", help="PNG to write (default: %(default)s)")
    q.add_argument("--roads", default=None,
                   help="city whose roads are drawn: a built-in dataset or an IntersectionZoo folder, or 'none' "
                        "(default: the rows' dataset)")  # fmt: skip

    q = kinds.add_parser("expert-shares", help="expert usage at evaluation by penetration and scenario feature")
    q.add_argument("csv", nargs="+", help="evaluation CSVs of trained models (rows with expert_shares)")
    q.add_argument("--method", default=None, help="method to draw (default: the first); the table has all")
    q.add_argument("--out", default="results", help="folder for expert_usage.csv/.md/.png (default: %(default)s)")

    p = sub.add_parser("reproduce", help="train and evaluate every method, then write results/ (table, figures)")
    p.add_argument("--budget", type=int, default=None,
                   help="training budget per method in AV decisions (active slot-steps; "
                        "default: the reproduction's)")  # fmt: skip
    p.add_argument("--methods", nargs="+", default=None,
                   help="methods to train and evaluate "
                        "(default: the paper's table, the paper's MRMEL and the recipe's)")  # fmt: skip
    p.add_argument("--variants", action="store_true",
                   help="add our MRMEL variant: soft gating (behind the recipe on validation)")  # fmt: skip
    p.add_argument("--configs", default=None, help="folder of the YAML configs (default: the packaged ones)")
    p.add_argument("--train-seeds", type=int, default=1,
                   help="independently trained models of each --seeded-methods method "
                        "(default: %(default)s)")  # fmt: skip
    p.add_argument("--seeded-methods", nargs="+", default=None, metavar="METHOD",
                   help="methods trained --train-seeds times (default: mrmel mrtl)")  # fmt: skip
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a value of every method's config, e.g. --set env.n_test_scenarios=16")  # fmt: skip
    p.add_argument(
        "--out", default="results", help="folder for the table, figures and evaluation CSVs (default: %(default)s)"
    )
    p.add_argument("--runs", default="runs", help="folder for the training runs (default: %(default)s)")

    p = sub.add_parser("quickstart", help="a short MRMEL training and evaluation on the built-in default")
    p.add_argument("--budget", "--timesteps", dest="timesteps", type=int, default=None,
                   help="training budget in AV decisions, i.e. active slot-steps, not env timesteps "
                        "(default: the quick-start config's train.av_decisions)")  # fmt: skip
    p.add_argument("--out", default="runs/quickstart", help="run and evaluation folder (default: %(default)s)")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``mrmel-sb3`` console script.

    :param argv: arguments (default ``sys.argv[1:]``)
    :return: exit status
    """
    args = _parser().parse_args(argv)
    try:
        return _dispatch(args)
    except KeyboardInterrupt:
        print(f"mrmel-sb3: interrupted{_resume_hint(args)}", file=sys.stderr)
        return 130
    except (ValueError, FileNotFoundError, ImportError, RuntimeError) as err:
        message = " ".join(str(err).split()) or type(err).__name__
        print(f"mrmel-sb3: error: {message}", file=sys.stderr)
        return 2


def _resume_hint(args: argparse.Namespace) -> str:
    """How to continue after Ctrl-C: the command that works from what is on disk (empty if nothing to say)."""
    if args.command == "quickstart":
        return f"; `mrmel-sb3 quickstart --out {shlex.quote(args.out)}` continues from the last checkpoint"
    if args.command == "reproduce":
        return "; the same command continues (finished trainings and evaluations are kept)"
    if args.command != "train":
        return ""
    try:
        cfg = load_config(args.config, args.overrides)
    except (ValueError, FileNotFoundError):  # pragma: no cover - interrupted while the config loaded
        return ""
    run = RunPaths(Path(args.out) if args.out else Path(cfg.train.output_dir) / cfg.method)
    command = ["mrmel-sb3", "train", str(args.config), "--out", str(run.root)]
    command += [arg for item in args.overrides for arg in ("--set", item)]  # --resume needs the same config
    try:
        checkpoint = latest_checkpoint(run.checkpoints)
    except ValueError:  # pragma: no cover - a half-written pointer
        checkpoint = None
    if checkpoint is None:
        return (
            f" before the first checkpoint (every {cfg.train.checkpoint_freq} AV decisions): nothing to resume; "
            f"start over with `{shlex.join(command)}`"
        )
    return f"; resume from {checkpoint.name} with `{shlex.join([*command, '--resume'])}`"


def _dispatch(args: argparse.Namespace) -> int:
    if args.command == "compare":
        results = compare(read_rows(args.csv), baseline=args.baseline)
        csv_path, md_path = write_table(results, args.out)
        print(md_path.read_text(), end="")
        print(f"wrote {csv_path} and {md_path}")
        return 0
    if args.command == "plot" and args.kind == "usage":
        print(f"wrote {plot_expert_usage(args.logdir, args.out)}")
        return 0
    if args.command == "plot" and args.kind == "expert-shares":
        table = expert_usage_table(read_rows(args.csv))
        csv_path, md_path = write_usage_table(table, args.out)
        png = plot_usage_by_feature(table, Path(args.out) / "expert_usage.png", method=args.method)
        print(md_path.read_text(), end="")
        print(f"wrote {csv_path}, {md_path} and {png}")
        return 0
    if args.command == "plot" and args.kind == "curves":
        refs = reference_lines(compare(read_rows(args.reference))) if args.reference else None
        print(f"wrote {plot_learning_curves(args.runs, args.out, references=refs, colour_by=args.colour_by)}")
        return 0
    if args.command == "plot" and args.kind == "benefits":
        rows = read_rows(args.csv)
        if args.penetration is not None:
            rows = [r for r in rows if r["method"] == args.baseline or float(r["penetration"]) == args.penetration]
        points = per_scenario_benefits(rows, args.method, args.baseline)
        source = roads_source(rows) if args.roads is None else None if args.roads == "none" else args.roads
        roads = read_city_roads(source) if source is not None else None
        title = benefit_map_title(rows, args.method, args.baseline, args.penetration)
        print(f"wrote {plot_benefit_distribution(points, args.out, title=title, roads=roads)}")
        return 0

    # The rest needs the SUMO task.
    if args.command == "train":
        if args.backend is not None:
            args.overrides.append(f"env.backend={args.backend}")
        if args.ray_address is not None:
            args.overrides.append(f"env.ray_address={json.dumps(args.ray_address)}")  # quoted: a str for YAML
        train_from_config(args.config, args.overrides, out=args.out, resume=args.resume,
                          progress_bar=not args.no_progress)  # fmt: skip
        return 0
    if args.command == "evaluate":
        path = evaluate(args.what, args.out, config=args.config, profile=args.profile, dataset=args.dataset,
                        split=args.split, n_scenarios=args.n_scenarios, penetrations=args.penetration,
                        seeds=args.seeds, horizon=args.horizon, method=args.method,
                        emission_model=args.emission_model, residual_scale=args.residual_scale,
                        workers=args.workers, backend=args.backend, ray_address=args.ray_address)  # fmt: skip
        print(f"wrote {path}")
        return 0
    if args.command == "plot" and args.kind == "time-space":
        png = time_space_figure(args.what, args.out, config=args.config, profile=args.profile, dataset=args.dataset,
                                scenario=args.scenario, penetration=args.penetration, seed=args.seed,
                                horizon=args.horizon)  # fmt: skip
        print(f"wrote {png}")
        return 0
    if args.command == "reproduce":
        reproduce(args.out, args.runs, budget=args.budget, methods=args.methods, variants=args.variants,
                  configs_dir=args.configs, train_seeds=args.train_seeds, seeded_methods=args.seeded_methods,
                  overrides=args.overrides)  # fmt: skip
        return 0
    if args.command == "quickstart":
        quickstart(args.timesteps, args.out)
        return 0
    raise ValueError(f"unknown command {args.command!r}")


if __name__ == "__main__":
    sys.exit(main())
