"""Train a config's method into a run folder: checkpoints, resumption, held-out evaluation during training.

:func:`train` is what ``mrmel-sb3 train`` runs: the env stack and PPO model of
:mod:`~mrmel_sb3.experiments.factory`, a budget in AV decisions, a checkpoint every
``train.checkpoint_freq`` AV decisions (a run continues from its last one with ``resume=True``) and, every
``train.eval_freq`` AV decisions, an evaluation on held-out tasks (:class:`HeldOutEvalCallback`).
"""

from __future__ import annotations

import csv
import json
import math
import time
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import torch as th
import yaml
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback, CallbackList
from stable_baselines3.common.vec_env import VecNormalize

from mrmel_sb3.callbacks import ActiveDecisionBudget, ExpertUsageCallback
from mrmel_sb3.ecodriving.callbacks import SimMetricsCallback
from mrmel_sb3.experiments import factory
from mrmel_sb3.experiments.checkpoints import CheckpointEveryCallback, latest_checkpoint, load_env_state
from mrmel_sb3.experiments.compare import Benefit, aggregate_benefit, mean_by_key
from mrmel_sb3.experiments.config import ExperimentConfig, from_dict, load_config
from mrmel_sb3.experiments.evaluation import make_tasks, model_tasks, run_tasks
from mrmel_sb3.experiments.runs import CONFIG_FILE, RunPaths, write_config
from mrmel_sb3.experiments.usage import weighted_shares


class HeldOutEvalCallback(BaseCallback):
    """Every ``freq`` AV decisions, evaluate the current policy on held-out scenarios and log the benefits.

    Logged (TensorBoard): ``eval/emission_benefit_pct``, ``eval/throughput_benefit_pct`` (against the
    all-human baseline on the same scenarios and seed, IntersectionZoo's rule) and per penetration
    ``eval/p<pen>/...``; each evaluation also appends its rows to the run's ``eval_curve.csv``. (Expert
    shares during training come from :class:`~mrmel_sb3.callbacks.ExpertUsageCallback`.)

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
        """Run the evaluation now and log it.

        :return: the logged values
        """
        cfg = self.cfg
        common: dict[str, Any] = dict(city=self.city, seeds=[0], horizon=cfg.env.horizon, warmup=cfg.env.warmup,
                      n_slots=cfg.env.slots_per_sim, scenario_source=factory.scenario_source(cfg.env),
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
        logged.update(eval_details(rows))
        for key, value in logged.items():
            self.logger.record(key, value)
        self._pending = True
        self._append_curve(benefits)
        return logged

    def _append_curve(self, benefits: dict[float, Benefit]) -> None:
        """One row per penetration in ``eval_curve.csv``: the learning curve ``plot curves`` draws.

        :param benefits: the evaluation's benefit per penetration
        """
        path = self.run.curve
        new = not path.is_file()
        decisions = self._count()
        with path.open("a", newline="") as fh:
            writer = csv.writer(fh)
            if new:
                writer.writerow(["method", "av_decisions", "timesteps", "penetration", "emission_benefit_pct",
                                 "throughput_benefit_pct", "n_scenarios"])  # fmt: skip
            for pen, b in benefits.items():
                writer.writerow([self.cfg.method, decisions, self.num_timesteps, pen, f"{b.emission:.4f}",
                                 f"{b.throughput:.4f}", b.n_scenarios])  # fmt: skip


def eval_details(rows: Sequence[dict[str, Any]]) -> dict[str, float]:
    """Expert shares and traffic metrics of a held-out evaluation, per penetration (``eval/p<pen>/...``).

    Shares are weighted by each episode's vehicles; traffic metrics are episode means (NaN left out).

    :param rows: evaluation rows (:func:`~mrmel_sb3.experiments.evaluation.run_tasks`)
    """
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


def _resume_checkpoint(cfg: ExperimentConfig, run: RunPaths, resume: bool) -> Path | None:
    """The checkpoint to continue from (``None``: a new run), refusing to mix two experiments in one folder.

    :param cfg: the config to train
    :param run: the run folder
    :param resume: continue the run there
    """
    if not resume:
        if run.checkpoints.exists() and any(run.checkpoints.iterdir()):
            raise ValueError(
                f"{str(run.root)!r} already holds a run; pass --resume to continue it or choose another --out"
            )
        return None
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
    return checkpoint


def train(cfg: ExperimentConfig, run_dir: str | Path, resume: bool = False, progress_bar: bool = True) -> Path:
    """Train a config's method; checkpoints, TensorBoard and the final model go to ``run_dir``.

    :param cfg: experiment config (must be a learned method)
    :param run_dir: run folder
    :param resume: continue from the last checkpoint in ``run_dir`` (same config required)
    :param progress_bar: show SB3's progress bar
    :return: path of the final model
    """
    if not cfg.trains:
        raise ValueError(
            f"method {cfg.method!r} is the fixed controller {cfg.controller!r}; evaluate it instead of training"
        )
    run = RunPaths(Path(run_dir))
    checkpoint = _resume_checkpoint(cfg, run, resume)
    write_config(cfg, run.config)
    started = time.time()
    th.set_num_threads(cfg.train.torch_threads)  # the learner's share of the cores (the SUMO workers need theirs)

    train_set, test_set, city = factory.scenario_sets(cfg.env)
    raw = factory.make_env(cfg, factory.with_penetrations(train_set, cfg.env.penetration), seed=cfg.train.seed)
    try:
        if checkpoint is not None:
            state = load_env_state(checkpoint)
            if state is not None:
                raw.set_state(state)
            env = factory.wrap_env(cfg, raw)
            stats = checkpoint / "vecnormalize.pkl"
            if stats.is_file():  # the reward scale continues where the checkpoint left it
                env = VecNormalize.load(str(stats), env.venv)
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
    # wall_seconds: this invocation, evaluations included
    done = {"num_timesteps": int(model.num_timesteps), "av_decisions": int(getattr(model, "av_decisions", 0)),
            "time": time.time(), "wall_seconds": round(time.time() - started, 1)}  # fmt: skip
    run.done.write_text(json.dumps(done))
    return run.model


def train_from_config(
    path: str | Path,
    overrides: Sequence[str] = (),
    out: str | Path | None = None,
    resume: bool = False,
    progress_bar: bool = True,
) -> Path:
    """Load a config, train it and print where the model and the TensorBoard logs are (``mrmel-sb3 train``).

    :param path: YAML config
    :param overrides: ``KEY=VALUE`` overrides of config values by dotted path
    :param out: run folder (default ``<train.output_dir>/<method>``)
    :param resume: continue from the last checkpoint
    :param progress_bar: show the progress bar
    :return: path of the final model
    """
    cfg = load_config(path, overrides)
    run_dir = Path(out) if out else Path(cfg.train.output_dir) / cfg.method
    model = train(cfg, run_dir, resume=resume, progress_bar=progress_bar)
    print(f"model: {model}\ntensorboard --logdir {RunPaths(run_dir).tensorboard}")
    return model
