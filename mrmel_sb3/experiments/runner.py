"""What the CLI runs: training with checkpoints and periodic evaluation, evaluation, the reproduction."""

from __future__ import annotations

import argparse
import json
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import yaml
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback, CallbackList

from mrmel_sb3.callbacks import ActiveDecisionBudget, ExpertUsageCallback
from mrmel_sb3.ecodriving.callbacks import SimMetricsCallback
from mrmel_sb3.experiments import factory
from mrmel_sb3.experiments.checkpoints import CheckpointEveryCallback, latest_checkpoint, load_env_state
from mrmel_sb3.experiments.compare import PAPER_ORDER, Benefit, aggregate_benefit, mean_by_key
from mrmel_sb3.experiments.config import EXPERT_NAMES, ExperimentConfig, from_dict, load_config
from mrmel_sb3.experiments.evaluation import make_tasks, model_tasks, run_tasks, write_rows

CONFIG_FILE = "config.yaml"
#: Held-out evaluation during training, one row per evaluation and penetration (``plot curves``).
CURVE_FILE = "eval_curve.csv"
MODEL_FILE = "model.zip"
TB_NAME = "tb"


@dataclass
class RunPaths:
    """Files of one training run folder.

    :param root: the run folder
    """

    root: Path

    @property
    def config(self) -> Path:
        return self.root / CONFIG_FILE

    @property
    def checkpoints(self) -> Path:
        return self.root / "checkpoints"

    @property
    def tensorboard(self) -> Path:
        return self.root / TB_NAME

    @property
    def model(self) -> Path:
        return self.root / MODEL_FILE


# Training ------------------------------------------------------------------------------------------
class HeldOutEvalCallback(BaseCallback):
    """Every ``freq`` AV decisions, evaluate the current policy on held-out scenarios and log the benefits.

    Logged (TensorBoard): ``eval/emission_benefit_pct``, ``eval/throughput_benefit_pct`` (against the
    all-human baseline on the same scenarios and seed, IntersectionZoo's rule) and per penetration
    ``eval/p<pen>/...``. (Expert shares during training come from :class:`ExpertUsageCallback`.)

    :param cfg: experiment config
    :param scenarios: held-out scenarios
    :param city: city / profile name
    :param run: run paths (the current policy is saved there to be loaded by the workers)
    :param freq: interval in AV decisions (``model.av_decisions``; SB3 timesteps when the model has none)
    """

    def __init__(self, cfg: ExperimentConfig, scenarios: Any, city: str, run: RunPaths, freq: int) -> None:
        super().__init__()
        self.cfg, self.scenarios, self.city, self.run, self.freq = cfg, scenarios, city, run, freq
        self._next = 0
        self._baseline: dict[Any, tuple[float, float]] | None = None
        self._pending = False  # logged values not yet written (SB3 writes them at the end of the rollout)

    def _on_training_start(self) -> None:
        self._next = (self._count() // self.freq + 1) * self.freq

    def _on_rollout_end(self) -> None:
        self._pending = False

    def _on_training_end(self) -> None:
        # The budget stops training in the first step of the rollout after the budget is spent, before SB3
        # writes the log: write an evaluation made at that rollout's start here, or it never reaches TensorBoard.
        if self._pending:
            self.logger.dump(self.model.num_timesteps)  # the steps trained on
            self._pending = False

    def _count(self) -> int:
        return int(getattr(self.model, "av_decisions", self.num_timesteps))

    def _on_step(self) -> bool:
        return True

    def _on_rollout_start(self) -> None:
        # between rollouts: the policy evaluated is the one just trained
        if self._count() >= self._next:
            self._next = (self._count() // self.freq + 1) * self.freq
            print(f"evaluating on {len(self.scenarios)} held-out tasks at {self._count()} AV decisions ...", flush=True)
            self.evaluate()

    def evaluate(self) -> dict[str, float]:
        """Run the evaluation now and log it; returns the logged values."""
        cfg = self.cfg
        common: dict[str, Any] = dict(city=self.city, seeds=[0], horizon=cfg.env.horizon, warmup=cfg.env.warmup,
                      n_slots=cfg.env.slots_per_sim, scenario_source=_source(cfg.env),
                      emission_model=cfg.env.emission_model)  # fmt: skip
        workers = max(1, min(cfg.env.n_sims, len(self.scenarios)))
        if self._baseline is None:
            rows = run_tasks(make_tasks(self.scenarios, method="idm", controller="baseline",
                                        penetrations=cfg.env.penetration, **common),
                             workers=workers, progress=False)  # fmt: skip
            self._baseline = mean_by_key(rows)
        path = self.run.root / "eval_policy.zip"
        self.model.save(path)
        rows = run_tasks(model_tasks(cfg, self.scenarios, str(path), cfg.env.penetration, **common),
                         workers=workers, progress=False)  # fmt: skip
        benefits = {pen: aggregate_benefit(mean_by_key([r for r in rows if r["penetration"] == pen]), self._baseline)
                    for pen in cfg.env.penetration}  # fmt: skip
        logged: dict[str, float] = {}
        for pen, b in benefits.items():
            logged[f"eval/p{pen:g}/emission_benefit_pct"] = b.emission
            logged[f"eval/p{pen:g}/throughput_benefit_pct"] = b.throughput
        # the overall figure is the mean of the per-penetration benefits (each with its own throughput rule),
        # never a benefit of episodes averaged across penetrations
        pens = [f"{pen:g}" for pen in cfg.env.penetration]
        for name in ("emission_benefit_pct", "throughput_benefit_pct"):
            logged[f"eval/{name}"] = sum(logged[f"eval/p{p}/{name}"] for p in pens) / len(pens)
        logged.update(_eval_details(rows))
        for key, value in logged.items():
            self.logger.record(key, value)
        self._pending = True
        self._append_curve(cfg, benefits)
        return logged

    def _append_curve(self, cfg: ExperimentConfig, benefits: dict[float, Benefit]) -> None:
        """One row per penetration in ``eval_curve.csv``: the learning curve ``plot curves`` draws.

        :param cfg: experiment config
        :param benefits: the evaluation's benefit per penetration
        """
        import csv

        path = self.run.root / CURVE_FILE
        new = not path.is_file()
        decisions = int(getattr(self.model, "av_decisions", self.num_timesteps))
        with path.open("a", newline="") as fh:
            writer = csv.writer(fh)
            if new:
                writer.writerow(["method", "av_decisions", "timesteps", "penetration", "emission_benefit_pct",
                                 "throughput_benefit_pct", "n_scenarios"])  # fmt: skip
            for pen, b in benefits.items():
                writer.writerow([cfg.method, decisions, self.num_timesteps, pen, f"{b.emission:.4f}",
                                 f"{b.throughput:.4f}", b.n_scenarios])  # fmt: skip


def _eval_details(rows: list[dict[str, Any]]) -> dict[str, float]:
    """Expert shares and traffic metrics of a held-out evaluation, per penetration (``eval/p<pen>/...``).

    Shares are weighted by each episode's vehicles; traffic metrics are episode means (NaN left out).
    """
    from mrmel_sb3.experiments.usage import weighted_shares

    out: dict[str, float] = {}
    for pen in sorted({float(r["penetration"]) for r in rows}):
        sub = [r for r in rows if float(r["penetration"]) == pen]
        prefix = f"eval/p{pen:g}"
        for name, share in weighted_shares(sub).items():
            out[f"{prefix}/expert_share/{name}"] = share
        for metric in ("co2_per_vehicle", "travel_time", "throughput", "stops_per_vehicle", "collisions"):
            values = [float(r[metric]) for r in sub if math.isfinite(float(r[metric]))]
            if values:
                out[f"{prefix}/{metric}"] = sum(values) / len(values)
    return out


def _source(env_cfg: Any) -> str:
    """Scenario source written in evaluation rows: dataset (and task kind) or synthetic profile."""
    if env_cfg.dataset is not None:
        return f"{env_cfg.dataset}:{env_cfg.tasks}:{env_cfg.eval_split}"
    return f"profile:{env_cfg.profile}:seed{env_cfg.scenario_seed}"


def _write_config(cfg: ExperimentConfig, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(yaml.safe_dump(cfg.to_dict(), sort_keys=False))


def train(cfg: ExperimentConfig, run_dir: str | Path, resume: bool = False, progress_bar: bool = True) -> Path:
    """Train a config's method; checkpoints, TensorBoard and the final model go to ``run_dir``.

    :param cfg: experiment config (must be a learned method)
    :param run_dir: run folder
    :param resume: continue from the last checkpoint in ``run_dir`` (same config required)
    :param progress_bar: show SB3's progress bar
    :return: path of the final model
    """
    from stable_baselines3.common.vec_env import VecNormalize

    if not cfg.trains:
        raise ValueError(
            f"method {cfg.method!r} is the fixed controller {cfg.controller!r}; evaluate it instead of training"
        )
    run = RunPaths(Path(run_dir))
    checkpoint = None
    if resume:
        if not run.config.is_file():
            raise ValueError(f"--resume: {str(run.root)!r} has no {CONFIG_FILE}; nothing to resume")
        saved = from_dict(yaml.safe_load(run.config.read_text()))
        # Only the budget may change on resume (to extend a run); anything else would mix two experiments.
        if replace(saved, train=replace(saved.train, av_decisions=cfg.train.av_decisions)) != cfg:
            raise ValueError(
                f"--resume: the config differs from the run's {str(run.config)!r} beyond train.av_decisions; "
                "resume with that config"
            )
        checkpoint = latest_checkpoint(run.checkpoints)
        if checkpoint is None:
            raise ValueError(f"--resume: no checkpoint in {str(run.checkpoints)!r} yet; start without --resume")
    elif run.checkpoints.exists() and any(run.checkpoints.iterdir()):
        raise ValueError(f"{str(run.root)!r} already holds a run; pass --resume to continue it or choose another --out")
    _write_config(cfg, run.config)
    started = time.time()
    import torch as th

    th.set_num_threads(cfg.train.torch_threads)  # the learner's share of the cores (the SUMO workers need theirs)

    train_set, test_set, city = factory.scenario_sets(cfg.env)
    raw = factory.make_env(cfg, factory.with_penetrations(train_set, cfg.env.penetration), seed=cfg.train.seed)
    try:
        if checkpoint is not None:
            state = load_env_state(checkpoint)
            if state is not None:
                raw.set_state(state)
            mixed = factory.wrap_env(cfg, raw).venv
            env = VecNormalize.load(str(checkpoint / "vecnormalize.pkl"), mixed) if (checkpoint / "vecnormalize.pkl").is_file() else factory.wrap_env(cfg, raw)  # fmt: skip
            model = PPO.load(checkpoint / "model.zip", env=env, device="cpu", tensorboard_log=str(run.tensorboard))
            print(f"resuming {cfg.method} from {checkpoint.name} at {getattr(model, 'av_decisions', 0)} AV decisions")
        else:
            env = factory.wrap_env(cfg, raw)
            model = factory.make_model(cfg, env, str(run.tensorboard), seed=cfg.train.seed)
        # budgets, checkpoints and evaluations count AV decisions (active slot-steps), not slot-steps
        budget = ActiveDecisionBudget(cfg.train.av_decisions, active_index=raw.layout.index("active"),
                                      progress_bar=progress_bar)  # fmt: skip
        callbacks: list[BaseCallback] = [
            budget,
            ExpertUsageCallback(),
            SimMetricsCallback(window=20),  # traffic metrics, faults, AVs left to SUMO
            CheckpointEveryCallback(run.checkpoints, cfg.train.checkpoint_freq, unit="av_decisions"),
        ]
        if cfg.train.eval_freq > 0:
            callbacks.append(HeldOutEvalCallback(cfg, test_set, city, run, cfg.train.eval_freq))
        spent = int(getattr(model, "av_decisions", 0))
        rollout = cfg.ppo.n_steps * raw.num_envs
        print(f"{cfg.method}: run {run.root}; {raw.n_sims} simulation(s) x {raw.slots_per_sim} slots, rollout "
              f"{cfg.ppo.n_steps} steps x {raw.num_envs} slots = {rollout} slot-steps; budget "
              f"{cfg.train.av_decisions} AV decisions ({spent} done)", flush=True)  # fmt: skip
        if spent < cfg.train.av_decisions:
            # the budget callback ends training at a rollout boundary; SB3's own count is only an upper bound
            model.learn(10**12, callback=CallbackList(callbacks), progress_bar=False,
                        reset_num_timesteps=checkpoint is None, tb_log_name=cfg.method)  # fmt: skip
        model.save(run.model)
        env.save(str(run.root / "vecnormalize.pkl"))
    finally:
        raw.close()
    done = {"num_timesteps": int(model.num_timesteps), "av_decisions": int(getattr(model, "av_decisions", 0)),
            "time": time.time(), "wall_seconds": round(time.time() - started, 1)}  # this invocation, evaluations included  # fmt: skip
    (run.root / "done.json").write_text(json.dumps(done))
    return run.model


def train_from_config(
    path: str | Path, overrides: Sequence[str], out: str | None, resume: bool, progress_bar: bool
) -> Path:
    """``mrmel-sb3 train``: load the config, train, print where the model is.

    :param path: YAML config
    :param overrides: ``--set`` strings
    :param out: run folder (default ``<train.output_dir>/<method>``)
    :param resume: continue from the last checkpoint
    :param progress_bar: show the progress bar
    """
    cfg = load_config(path, overrides)
    run_dir = Path(out) if out else Path(cfg.train.output_dir) / cfg.method
    model = train(cfg, run_dir, resume=resume, progress_bar=progress_bar)
    print(f"model: {model}\ntensorboard --logdir {run_dir / TB_NAME}")
    return model


# Evaluation ----------------------------------------------------------------------------------------
def _model_and_config(what: str, config: str | None) -> tuple[Path, ExperimentConfig]:
    path = Path(what)
    if path.is_dir():
        model, cfg_path = path / MODEL_FILE, Path(config) if config else path / CONFIG_FILE
    elif path.suffix == ".zip" and path.is_file():
        model, cfg_path = path, Path(config) if config else path.parent / CONFIG_FILE
    else:
        raise ValueError(
            f"{what!r} is neither a run folder, a model .zip, nor a controller; allowed controllers: idm, glosa, sumo"
        )
    if not model.is_file():
        raise ValueError(f"{str(model)!r} does not exist; train first (mrmel-sb3 train CONFIG)")
    if not cfg_path.is_file():
        raise ValueError(f"{str(cfg_path)!r} does not exist; pass --config with the model's training config")
    cfg = load_config(cfg_path)
    check_model_file(model, cfg, cfg_path)
    return model, cfg


def check_model_file(model: Path, cfg: ExperimentConfig, cfg_path: Path | None = None) -> None:
    """Refuse, before any episode runs, a model file that the config's experts and gating cannot drive.

    Reads only the zip's ``data`` entry (the pickled spaces), not the weights.

    :param model: a saved model ``.zip``
    :param cfg: the config the model is said to be trained with
    :param cfg_path: where that config came from (for the message)
    :raises ValueError: unreadable zip, no MRMEL action space, other experts or gating than the config's
    """
    import warnings
    import zipfile

    from stable_baselines3.common.save_util import json_to_data

    from mrmel_sb3.spaces import MRMELActionSpace

    allowed = "allowed: a model.zip saved by mrmel-sb3 train (PPO with MRMELPolicy)"
    try:
        with zipfile.ZipFile(model) as archive:
            text = archive.read("data").decode()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # an undeserialisable space is reported below, in one line
            data = json_to_data(text)
    except Exception as err:  # a truncated or corrupt zip fails in many ways (BadZipFile, zlib, JSON, pickle)
        reason = " ".join(str(err).split()) or type(err).__name__
        raise ValueError(
            f"model file {str(model)!r} is unreadable ({type(err).__name__}: {reason}); {allowed}"
        ) from None
    space = data.get("action_space")
    if not isinstance(space, MRMELActionSpace):
        raise ValueError(
            f"model file {str(model)!r} has action space {space}, not an MRMELActionSpace "
            f"(another version or a plain SB3 policy); {allowed}"
        )
    if tuple(space.expert_names) != tuple(cfg.experts) or space.gating != cfg.gating:
        where = f"the config {str(cfg_path)!r}" if cfg_path is not None else "the config"
        raise ValueError(
            f"model file {str(model)!r} was trained with experts {list(space.expert_names)} ({space.gating} gating) "
            f"but {where} has experts={list(cfg.experts)} ({cfg.gating}); pass --config with the model's training config"
        )


#: ``mrmel-sb3 evaluate expert:<name>``: one built-in expert drives every AV
EXPERT_PREFIX = "expert:"


def _fixed_expert(command: str, what: str, config: str | None) -> tuple[str, ExperimentConfig]:
    """The expert of ``expert:<name>`` and the config whose tasks it drives.

    :param command: the CLI command, for the message
    :param what: ``expert:<name>``
    :param config: ``--config`` (``None``: the recipe's, the tasks, slots and horizon of the learned configs)
    """
    name = what[len(EXPERT_PREFIX) :]
    if name not in EXPERT_NAMES:
        raise ValueError(
            f"{command} {what!r}: expert {name!r} is unknown; allowed: expert:<one of {list(EXPERT_NAMES)}>"
        )
    return name, load_config(config if config else default_configs_dir() / "mrmel.yaml")


def evaluate_cli(args: argparse.Namespace) -> Path:
    """``mrmel-sb3 evaluate``: scenario × penetration × seed episodes into a per-scenario CSV.

    :param args: parsed CLI arguments
    """
    residual_scale = getattr(args, "residual_scale", 1.0)
    experts: tuple[str, ...]
    fixed = args.what in ("idm", "glosa", "sumo") or str(args.what).startswith(EXPERT_PREFIX)
    if fixed and residual_scale != 1.0:
        raise ValueError(
            f"--residual-scale={residual_scale} is invalid for {args.what!r}: it has no residual; use it with a trained model"
        )
    if str(args.what).startswith(EXPERT_PREFIX):
        name, cfg = _fixed_expert("evaluate", args.what, args.config)
        experts = (name,)
        model_path, model_seed = None, 0
        controller = "expert"
        method = args.method or f"{name}_expert"
    elif args.what in ("idm", "glosa", "sumo"):
        # without --config, the controller's packaged config: the same tasks, slots and horizon as the
        # packaged configs of the learned methods, so their rows compare
        cfg = load_config(args.config if args.config else default_configs_dir() / f"{args.what}.yaml")
        experts = ()
        model_path, model_seed = None, 0
        # The table's IDM row is the baseline: everyone a human SUMO-IDM driver (penetration 0); "sumo" is the
        # reference of AVs with the AV vehicle type left to SUMO.
        controller = "baseline" if args.what == "idm" else args.what
        method = args.method or args.what
    else:
        model, cfg = _model_and_config(args.what, args.config)
        model_path, experts, controller = str(model), (), "model"  # model_tasks takes the experts from cfg
        model_seed = cfg.train.seed  # rows of independently trained models pool into one cell of compare
        method = args.method or cfg.method
    env_cfg = cfg.env
    if args.dataset or args.profile:
        env_cfg = type(env_cfg)(
            **{**env_cfg.__dict__, "dataset": args.dataset, "profile": None if args.dataset else args.profile}
        )
        env_cfg.validate("env")
    train_set, test_set, city = factory.scenario_sets(env_cfg)
    scenarios = {"test": test_set, "train": train_set, "all": [*train_set, *test_set]}[args.split]
    if args.n_scenarios is not None:
        if args.n_scenarios < 1:
            raise ValueError(f"--n-scenarios={args.n_scenarios} is invalid; must be >= 1")
        scenarios = list(scenarios)[: args.n_scenarios]
    seeds = args.seeds if args.seeds is not None else cfg.evaluate.seeds
    pens = args.penetration if args.penetration is not None else cfg.evaluate.penetration
    for p in pens:
        if not 0.0 <= p <= 1.0:
            raise ValueError(f"--penetration={p} is invalid; must be in [0, 1]")
    horizon = args.horizon if args.horizon is not None else env_cfg.horizon
    emission_model = getattr(args, "emission_model", None) or env_cfg.emission_model
    common: dict[str, Any] = dict(city=city, seeds=seeds, horizon=horizon, warmup=env_cfg.warmup, n_slots=env_cfg.slots_per_sim,
                  scenario_source=_source(env_cfg), emission_model=emission_model, model_seed=model_seed,
                  residual_scale=residual_scale)  # fmt: skip
    if controller == "model":
        assert model_path is not None
        tasks = model_tasks(cfg, scenarios, model_path, pens, method=method, **common)
    else:
        tasks = make_tasks(scenarios, method=method, controller=controller, penetrations=pens, experts=experts,
                           **common)  # fmt: skip
    rows = run_tasks(tasks, backend=args.backend, workers=args.workers, ray_address=args.ray_address)
    return write_rows(rows, args.out)


def time_space_cli(args: argparse.Namespace) -> Path:
    """``mrmel-sb3 plot time-space``: record one episode's trajectories and draw them.

    :param args: parsed CLI arguments
    """
    from mrmel_sb3.experiments.evaluation import EvalTask, make_controller
    from mrmel_sb3.experiments.plots import plot_time_space
    from mrmel_sb3.experiments.timespace import record_time_space

    task_kwargs: dict[str, Any]
    if str(args.what).startswith(EXPERT_PREFIX):
        name, cfg = _fixed_expert("plot time-space", args.what, args.config)
        task_kwargs, label = {"controller": "expert", "experts": (name,)}, f"expert {name}"
    elif args.what in ("idm", "glosa", "sumo"):
        cfg = load_config(args.config if args.config else default_configs_dir() / f"{args.what}.yaml")
        task_kwargs = {"controller": "baseline" if args.what == "idm" else args.what}
        label = {"idm": "all human (IDM)", "glosa": "GLOSA", "sumo": "AVs left to SUMO"}[args.what]
    else:
        model, cfg = _model_and_config(args.what, args.config)
        task_kwargs = {
            "controller": "model",
            "model_path": str(model),
            "experts": tuple(cfg.experts),
            "gating": cfg.gating,
        }
        label = cfg.method
    env_cfg = _env_with_source(cfg.env, args.profile, args.dataset)
    _, test_set, city = factory.scenario_sets(env_cfg)
    if not 0 <= args.scenario < len(test_set):
        raise ValueError(f"--scenario={args.scenario} is out of range; the test split has {len(test_set)} scenarios")
    if not 0.0 <= args.penetration <= 1.0:
        raise ValueError(f"--penetration={args.penetration} is invalid; must be in [0, 1]")
    context = test_set[args.scenario]
    penetration = 0.0 if task_kwargs["controller"] == "baseline" else args.penetration
    task = EvalTask(cfg.method, city, args.scenario, context.to_dict(), penetration, args.seed, args.horizon,
                    env_cfg.warmup, **task_kwargs)  # fmt: skip
    recorder, metrics = record_time_space(context.replace(penetration=penetration), make_controller(task),
                                          seed=args.seed, horizon=args.horizon, warmup=env_cfg.warmup)  # fmt: skip
    title = (f"{label}, {context.name}, approach {recorder.approach}, {penetration:.0%} AVs: "
             f"CO2 {metrics.co2_per_vehicle:.1f} g/veh, {metrics.throughput} veh")  # fmt: skip
    return plot_time_space(recorder.trajectories, recorder.signal, 0.0, args.out, title=title)


def _env_with_source(env_cfg: Any, profile: str | None, dataset: str | None) -> Any:
    """The env section with ``--profile`` / ``--dataset`` applied (validated)."""
    if not (profile or dataset):
        return env_cfg
    env_cfg = replace(env_cfg, dataset=dataset, profile=None if dataset else profile)
    env_cfg.validate("env")
    return env_cfg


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
#: Methods trained ``--train-seeds`` times (MRMEL and the strongest learned baseline).
DEFAULT_SEEDED_METHODS: tuple[str, ...] = ("mrmel", "mrtl")
#: MRMEL variants, in the table with ``reproduce --variants``: soft gating (behind the recipe on validation).
VARIANTS: tuple[str, ...] = ("mrmel_soft",)
#: Training / evaluation order of a default reproduction: the table's (the paper's), after the baseline.
METHOD_ORDER = tuple(m for m in PAPER_ORDER if m != "idm" and m not in VARIANTS)


def default_configs_dir() -> Path:
    """The packaged ``configs`` folder (one YAML per method)."""
    return Path(__file__).resolve().parents[1] / "configs"


def _evaluate_method(cfg: ExperimentConfig, run_dir: Path | None, out_csv: Path, workers: int) -> Path:
    """Evaluate one method on its config's held-out scenarios (the baseline for ``idm``).

    The rows' ``model_seed`` is the config's ``train.seed``, so rows of independently trained models of
    one method pool into one table cell whose CI spans them.
    """
    _, test_set, city = factory.scenario_sets(cfg.env)
    common: dict[str, Any] = dict(city=city, penetrations=cfg.evaluate.penetration, seeds=cfg.evaluate.seeds, horizon=cfg.env.horizon,
                  warmup=cfg.env.warmup, n_slots=cfg.env.slots_per_sim, scenario_source=_source(cfg.env),
                  emission_model=cfg.env.emission_model, model_seed=cfg.train.seed if cfg.trains else 0)  # fmt: skip
    pens = common.pop("penetrations")
    if cfg.trains:
        assert run_dir is not None
        tasks = model_tasks(cfg, test_set, str(RunPaths(run_dir).model), pens, **common)
    else:
        controller = "baseline" if cfg.controller == "idm" else str(cfg.controller)
        tasks = make_tasks(test_set, method=cfg.method, controller=controller, penetrations=pens, **common)
    return write_rows(run_tasks(tasks, workers=workers), out_csv)


def reproduce_methods(methods: Sequence[str] | None, variants: bool = False) -> list[str]:
    """The methods a reproduction trains and evaluates, the all-human baseline ``idm`` first.

    :param methods: ``--methods`` (default: :data:`METHOD_ORDER`)
    :param variants: ``--variants``: add :data:`VARIANTS`
    """
    out = list(methods) if methods else list(METHOD_ORDER)
    out += [m for m in VARIANTS if variants and m not in out]
    return ["idm", *[m for m in out if m != "idm"]]  # the baseline every benefit is relative to


def reproduce(args: argparse.Namespace) -> None:
    """``mrmel-sb3 reproduce``: train every method, evaluate, tabulate and plot into ``results/``.

    Interrupted reproductions resume: finished trainings and evaluations are kept, an unfinished
    training continues from its last checkpoint.

    :param args: parsed CLI arguments
    """
    from mrmel_sb3.experiments.compare import compare, read_rows, write_table
    from mrmel_sb3.experiments.plots import (
        per_scenario_benefits,
        plot_benefit_distribution,
        plot_expert_usage,
        plot_learning_curves,
        reference_lines,
    )
    from mrmel_sb3.experiments.usage import expert_usage_table, plot_usage_by_feature, write_usage_table

    configs_dir = Path(args.configs) if args.configs else default_configs_dir()
    budget = args.budget if args.budget is not None else REPRODUCE_BUDGET
    if budget < 1:
        raise ValueError(f"--budget={budget} is invalid; must be >= 1 AV decision")
    methods = reproduce_methods(args.methods, getattr(args, "variants", False))
    # one held-out evaluation half-way through training and one at its end: the learning curves
    overrides = [*REPRODUCE_SETTINGS, f"train.av_decisions={budget}", f"train.eval_freq={max(1, budget // 2)}",
                 *args.overrides]  # fmt: skip
    train_seeds = int(getattr(args, "train_seeds", 1) or 1)
    if train_seeds < 1:
        raise ValueError(f"--train-seeds={train_seeds} is invalid; must be >= 1")
    seeded = list(getattr(args, "seeded_methods", None) or DEFAULT_SEEDED_METHODS)
    unknown = [m for m in seeded if m not in methods]
    if train_seeds > 1 and unknown:
        raise ValueError(f"--seeded-methods: {unknown} are not among the methods {methods}")
    configs = {}
    for method in methods:
        path = configs_dir / f"{method}.yaml"
        if not path.is_file():
            raise ValueError(
                f"--methods: no config {str(path)!r}; allowed: {sorted(p.stem for p in configs_dir.glob('*.yaml'))}"
            )
        configs[method] = load_config(path, overrides)
    # (method, training seed, run folder, evaluation CSV): seed 0 keeps the single-run names
    jobs: list[tuple[str, ExperimentConfig, Path | None, str]] = []
    for method, cfg in configs.items():
        n = train_seeds if (cfg.trains and method in seeded) else 1
        for k in range(n):
            seed = cfg.train.seed + k
            name = method if k == 0 else f"{method}_s{seed}"
            job_cfg = replace(cfg, train=replace(cfg.train, seed=seed))
            jobs.append((method, job_cfg, Path(args.runs) / name if cfg.trains else None, name))
    out, runs = Path(args.out), Path(args.runs)
    started = time.time()
    print(f"reproduce: {len(methods)} methods, budget {budget} AV decisions each"
          f"{f', {train_seeds} training seeds for {seeded}' if train_seeds > 1 else ''}; settings: {' '.join(overrides)}")  # fmt: skip
    for _, cfg, run_dir, name in jobs:
        if run_dir is not None:
            if _trained(run_dir, budget):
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
            _evaluate_method(cfg, run_dir, csv_path, workers)
        csvs.append(csv_path)
    rows = read_rows(csvs)
    results = compare(rows)
    _, md_path = write_table(results, out)
    figures = []
    if "mrmel" in configs:
        figures.append(plot_expert_usage(RunPaths(runs / "mrmel").tensorboard, out / "expert_usage_mrmel.png",
                                         title="MRMEL: use of each nominal policy during training"))  # fmt: skip
        full = [r for r in rows if r["method"] == "idm" or float(r["penetration"]) == 1.0]
        figures.append(plot_benefit_distribution(per_scenario_benefits(full, "mrmel"), out / "benefits_mrmel_100.png",
                                                 title="MRMEL at 100% AVs: emission benefit per scenario"))  # fmt: skip
        ns = argparse.Namespace(what=str(runs / "mrmel"), config=None, profile=None, dataset=None, scenario=0,
                                penetration=1.0, seed=0, horizon=configs["mrmel"].env.horizon,
                                out=str(out / "time_space_mrmel.png"))  # fmt: skip
        figures.append(time_space_cli(ns))
        ns.what, ns.config, ns.out = "idm", None, str(out / "time_space_idm.png")
        figures.append(time_space_cli(ns))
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
    stamp = time.strftime("%Y-%m-%d")
    seeds = configs["idm"].evaluate.seeds
    summary = [
        f"# Reproduction ({stamp})",
        "",
        f"Budget: {budget} AV decisions of training per method; held-out tasks: {configs['idm'].env.n_test_scenarios} "
        f"from {_source(configs['idm'].env)}; traffic seeds {seeds}; horizon {configs['idm'].env.horizon:g} s; "
        f"wall time {minutes:.1f} min (this invocation).",
        "",
        "Training runs per learned method: "
        + ", ".join(f"{m} {sum(1 for j in jobs if j[0] == m)}" for m, c in configs.items() if c.trains)
        + " (a cell of a method with one run rests on that single training run; its ± spans traffic seeds only).",
        "",
        f"Settings: `{' '.join(overrides)}`",
        "",
        "Benefits in % relative to the all-human IDM baseline (IntersectionZoo's aggregate ratio of sums, ",
        "throughput rule applied), ± 95 % CI over seeds.",
        "",
        md_path.read_text(),
        *[f"![{p.stem}]({p.name})" for p in figures],
        "",
    ]
    (out / "README.md").write_text("\n".join(summary))
    print(md_path.read_text())
    print(f"wrote {out / 'README.md'}, {md_path} and {len(figures)} figures in {minutes:.1f} min")


def _trained(run_dir: Path, budget: int) -> bool:
    """Whether a run folder holds a finished training of at least ``budget`` AV decisions."""
    done = run_dir / "done.json"
    return done.is_file() and int(json.loads(done.read_text()).get("av_decisions") or 0) >= budget


def quickstart(timesteps: int | None, out: Path) -> None:
    """``mrmel-sb3 quickstart``: a few minutes of MRMEL training and a readable evaluation.

    :param timesteps: training budget in AV decisions (default: the quick-start config's)
    :param out: run folder
    """
    from mrmel_sb3.experiments.compare import compare, read_rows, table

    overrides = [f"train.av_decisions={timesteps}"] if timesteps is not None else []
    cfg = load_config(default_configs_dir() / "quickstart.yaml", overrides)
    print(f"quickstart: MRMEL (pool of five: {', '.join(cfg.experts)}) on {cfg.env.n_train_scenarios} "
          f"{_source(cfg.env)} tasks, {cfg.train.av_decisions} AV decisions; config {default_configs_dir() / 'quickstart.yaml'}")  # fmt: skip
    run_dir = out / "run"
    if not _trained(run_dir, cfg.train.av_decisions):
        train(cfg, run_dir, resume=latest_checkpoint(RunPaths(run_dir).checkpoints) is not None)
    print(f"evaluating on {cfg.env.n_test_scenarios} held-out tasks against the all-human baseline ...")
    same = [f"env.{k}={v}" for k, v in (
        ("n_train_scenarios", cfg.env.n_train_scenarios), ("n_test_scenarios", cfg.env.n_test_scenarios),
        ("horizon", cfg.env.horizon), ("scenario_seed", cfg.env.scenario_seed))] + [
        f"evaluate.seeds={cfg.evaluate.seeds}", f"evaluate.penetration={cfg.evaluate.penetration}"]  # fmt: skip
    base = load_config(default_configs_dir() / "idm.yaml", same)
    reference = load_config(default_configs_dir() / "sumo.yaml", same)
    csvs = [_evaluate_method(base, None, out / "eval_idm.csv", cfg.env.n_sims),
            _evaluate_method(cfg, run_dir, out / "eval_mrmel.csv", cfg.env.n_sims),
            _evaluate_method(reference, None, out / "eval_sumo.csv", cfg.env.n_sims)]  # fmt: skip
    results = compare(read_rows(csvs))
    header, body = table(results)
    rows = {row[0]: row for row in body}
    print("\nBenefit over all-human driving (positive = better; % of the baseline), MRMEL beside the reference of")
    print("AVs with the AV vehicle type left to SUMO (no control): the vehicle's own effect, before any controller:")
    print(f"  {'':40s} {'MRMEL':>16s} {'AVs left to SUMO':>18s}")
    for i, name in enumerate(header[1:], start=1):
        print(f"  {name:40s} {rows['mrmel'][i]:>16s} {rows['sumo'][i]:>18s}")
    print(f"\nTensorBoard: tensorboard --logdir {RunPaths(run_dir).tensorboard}\nCSV: {csvs[1]}")
