"""Plumbing shared by the eco-driving examples, so each script shows only what makes its method different.

- :func:`make_parser` / :func:`parse_settings`: the common flags (``--total-timesteps``, ``--seed``,
  ``--horizon``, ``--out``, ``--paper``, ...) as one typed :class:`Settings`;
- :func:`scenario_split` and :func:`make_raw_env`: training and held-out tasks of the built-in Salt Lake
  City dataset (IntersectionZoo's single-approach tasks; held-out tasks come from other intersections) and
  the many-vehicle :class:`~mrmel_sb3.ecodriving.vec_env.EcoDrivingVecEnv` over the training tasks;
- :func:`make_ppo` and :func:`learn`: PPO trained on the occupied slots only, with a budget in AV
  decisions (:class:`~mrmel_sb3.ActiveDecisionBudget`);
- :func:`baseline_episodes`, :func:`evaluate` and :func:`print_result`: episodes on held-out tasks against
  the all-human baseline, with the emission and throughput benefit computed as IntersectionZoo does.

The default budget is small (a couple of minutes on 2 cores) and so is the network; ``--paper`` switches
to the paper's 4×256 actor and critic (``PAPER_POLICY_KWARGS``) and learning rate 1e-4
(``PAPER_PPO_KWARGS``). A small budget gives a small (often negative) benefit: it is printed as measured.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.vec_env import VecEnv

from mrmel_sb3 import (
    PAPER_POLICY_KWARGS,
    PAPER_PPO_KWARGS,
    ActiveAgentRolloutBuffer,
    ActiveDecisionBudget,
    MRMELController,
    MRMELPolicy,
)
from mrmel_sb3.ecodriving.context import ScenarioContext
from mrmel_sb3.ecodriving.metrics import EpisodeMetrics
from mrmel_sb3.ecodriving.rollout import run_controller
from mrmel_sb3.ecodriving.scenarios import ScenarioSet
from mrmel_sb3.ecodriving.vec_env import EcoDrivingVecEnv
from mrmel_sb3.experiments.compare import aggregate_benefit

DATASET = "salt-lake-city"
#: AV penetrations of the training tasks (the penetration is a context feature the policy observes).
TRAIN_PENETRATIONS = (0.3, 1.0)
#: The examples' small network (``--paper`` uses ``PAPER_POLICY_KWARGS``, 4×256).
SMALL_POLICY_KWARGS: dict[str, Any] = {"net_arch": {"pi": [64, 64], "vf": [64, 64]}}
#: The examples' learning rate (``--paper`` uses ``PAPER_PPO_KWARGS``, 1e-4, which needs a long budget).
SMALL_LEARNING_RATE = 3e-4


@dataclass(frozen=True)
class Settings:
    """What every eco-driving example is run with (its command line, typed).

    :param timesteps: training budget in AV decisions (slot-steps with an AV)
    :param seed: seed of the scenarios, the env and the model
    :param horizon: episode length in s, warm-up included
    :param n_train: training tasks (each at every penetration of :data:`TRAIN_PENETRATIONS`)
    :param n_test: held-out tasks of the evaluation
    :param eval_penetration: AV penetration of the evaluation episodes
    :param out: folder of the TensorBoard logs and the model
    :param paper: the paper's networks and learning rate
    :param n_sims: SUMO simulations (worker processes)
    :param slots: AV slots per simulation
    :param n_steps: PPO rollout length per slot
    :param progress_bar: show the progress bar
    """

    timesteps: int = 65536
    seed: int = 0
    horizon: float = 200.0
    n_train: int = 8
    n_test: int = 2
    eval_penetration: float = 1.0
    out: Path = Path("runs/examples")
    paper: bool = False
    n_sims: int = 2
    slots: int = 16
    n_steps: int = 64
    progress_bar: bool = True

    @property
    def tensorboard(self) -> Path:
        """TensorBoard log folder."""
        return self.out / "tb"


class _HelpFormatter(argparse.ArgumentDefaultsHelpFormatter, argparse.RawDescriptionHelpFormatter):
    pass


def make_parser(description: str | None) -> argparse.ArgumentParser:
    """The examples' common flags; a script adds its own before :func:`parse_settings`.

    :param description: the script's docstring (``--help``)
    """
    d = Settings()
    p = argparse.ArgumentParser(description=description, formatter_class=_HelpFormatter)
    p.add_argument("--total-timesteps", "--timesteps", dest="timesteps", type=int, default=d.timesteps,
                   help="training budget in AV decisions (slot-steps with an AV)")  # fmt: skip
    p.add_argument("--seed", type=int, default=d.seed, help="seed of the scenarios, the env and the model")
    p.add_argument("--horizon", type=float, default=d.horizon, help="episode length in s, 25 s warm-up included")
    p.add_argument("--n-train", type=int, default=d.n_train, help="training scenarios")
    p.add_argument("--n-test", type=int, default=d.n_test, help="held-out scenarios for the evaluation")
    p.add_argument("--eval-penetration", type=float, default=d.eval_penetration,
                   help="AV penetration of the evaluation episodes")  # fmt: skip
    p.add_argument("--out", default=str(d.out), help="folder for TensorBoard logs and the model")
    p.add_argument("--paper", action="store_true", help="the paper's 4x256 networks and learning rate 1e-4")
    p.add_argument("--n-sims", type=int, default=d.n_sims, help="SUMO simulations (worker processes)")
    p.add_argument("--slots", type=int, default=d.slots, help="AV slots per simulation")
    p.add_argument("--n-steps", type=int, default=d.n_steps, help="PPO rollout length per slot")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    return p


def parse_settings(parser: argparse.ArgumentParser, argv: Sequence[str] | None) -> tuple[argparse.Namespace, Settings]:
    """Parse the command line: the script's own flags and the common :class:`Settings`.

    :param parser: from :func:`make_parser`, with the script's flags added
    :param argv: arguments (``None``: ``sys.argv[1:]``)
    """
    args = parser.parse_args(argv)
    if args.n_train < 1 or args.n_test < 1:
        parser.error("--n-train and --n-test must be >= 1")
    if args.timesteps < 1:
        parser.error("--total-timesteps must be >= 1")
    settings = Settings(
        timesteps=args.timesteps,
        seed=args.seed,
        horizon=args.horizon,
        n_train=args.n_train,
        n_test=args.n_test,
        eval_penetration=args.eval_penetration,
        out=Path(args.out),
        paper=args.paper,
        n_sims=args.n_sims,
        slots=args.slots,
        n_steps=args.n_steps,
        progress_bar=not args.no_progress,
    )
    return args, settings


def scenario_split(s: Settings) -> tuple[ScenarioSet, ScenarioSet]:
    """Training tasks from the dataset's train split, each at every penetration of :data:`TRAIN_PENETRATIONS`,
    and held-out tasks from its test split (other intersections).

    :param s: settings (``n_train``, ``n_test``, ``seed``)
    """
    splits = ScenarioSet.from_intersectionzoo(DATASET).split_by_intersection()
    train = splits["train"].subsample(s.n_train, seed=s.seed)
    train = ScenarioSet([ctx.replace(penetration=p) for ctx in train for p in TRAIN_PENETRATIONS])
    return train, splits["test"].subsample(s.n_test, seed=s.seed)


def make_raw_env(s: Settings) -> EcoDrivingVecEnv:
    """The raw env over the training tasks: one SB3 env per AV slot of each SUMO simulation.

    Every slot of every simulation is driven by the same policy. Close it when done (it owns worker
    processes).

    :param s: settings
    """
    train_set, _ = scenario_split(s)
    return EcoDrivingVecEnv(train_set, n_sims=s.n_sims, slots_per_sim=s.slots, horizon=s.horizon, seed=s.seed)


def make_ppo(env: VecEnv, s: Settings, active_index: int, policy: type | str = MRMELPolicy) -> PPO:
    """PPO trained on the occupied slots only (empty slots are one-step dummy episodes).

    :param env: the env stack (its bottom an :class:`EcoDrivingVecEnv`)
    :param s: settings (network size, rollout length, seed, TensorBoard folder)
    :param active_index: index of the slot's active flag in the observation
    :param policy: ``MRMELPolicy`` over an ``MRMELVecEnv``, or a plain SB3 policy over the raw env
    """
    policy_kwargs = dict(PAPER_POLICY_KWARGS if s.paper else SMALL_POLICY_KWARGS)
    if policy is MRMELPolicy:
        policy_kwargs["active_index"] = active_index  # rollout-time inference on the occupied slots only
    rollout = s.n_steps * env.num_envs
    return PPO(
        policy,
        env,
        learning_rate=PAPER_PPO_KWARGS["learning_rate"] if s.paper else SMALL_LEARNING_RATE,
        n_steps=s.n_steps,
        batch_size=max(32, rollout // 4),
        policy_kwargs=policy_kwargs,
        rollout_buffer_class=ActiveAgentRolloutBuffer,
        rollout_buffer_kwargs={"active_index": active_index},
        tensorboard_log=str(s.tensorboard),
        seed=s.seed,
        device="cpu",
    )


def learn(model: PPO, s: Settings, active_index: int, name: str, callbacks: Sequence[BaseCallback] = ()) -> Path:
    """Train for ``s.timesteps`` AV decisions, save ``<out>/<name>.zip`` and print what was trained.

    The budget counts AV decisions (empty slots are not decisions) and stops at the end of the rollout
    that spends it: SB3's ``total_timesteps`` is only an upper bound here.

    :param model: the model
    :param s: settings
    :param active_index: index of the slot's active flag in the observation
    :param name: run name (TensorBoard subfolder and model file)
    :param callbacks: more callbacks
    :return: the TensorBoard folder of this run (``<out>/tb/<name>_<n>``)
    """
    budget = ActiveDecisionBudget(s.timesteps, active_index=active_index, progress_bar=s.progress_bar)
    start = time.perf_counter()
    model.learn(10**12, callback=[*callbacks, budget], tb_log_name=name)
    seconds = time.perf_counter() - start
    model.save(s.out / f"{name}.zip")
    print(f"trained {name} for {getattr(model, 'av_decisions', 0)} AV decisions ({model.num_timesteps} slot-steps) "
          f"in {seconds:.0f} s (TensorBoard: tensorboard --logdir {s.tensorboard})")  # fmt: skip
    return Path(model.logger.get_dir() or s.tensorboard)


class UsageCounter:
    """Wrap an :class:`~mrmel_sb3.MRMELController` to count which expert the AVs in slots used.

    :param controller: the controller
    :param active_index: index of the active flag in the observation
    """

    def __init__(self, controller: MRMELController, active_index: int) -> None:
        self.controller = controller
        self.active_index = active_index
        self.weights = np.zeros(controller.mixer.n_experts)

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        applied = self.controller(obs)
        active = obs[:, self.active_index] > 0.5
        assert self.controller.last is not None
        self.weights += self.controller.last.weights[active].sum(axis=0)
        return applied

    def shares(self) -> dict[str, float]:
        """Share of active AV-steps per expert (mean gate weight with soft gating)."""
        total = self.weights.sum()
        names = self.controller.mixer.expert_names
        return {n: float(w / total) if total else float("nan") for n, w in zip(names, self.weights)}


@dataclass
class Result:
    """A held-out evaluation against the all-human baseline.

    :param method: what was evaluated
    :param emission_benefit: % less CO2 per vehicle than the baseline (IntersectionZoo's throughput rule)
    :param throughput_benefit: % more completed vehicles than the baseline
    :param episodes: per test scenario, ``(baseline, method)`` metrics
    :param expert_shares: per expert, share of AV-steps (for a :class:`UsageCounter`)
    """

    method: str
    emission_benefit: float
    throughput_benefit: float
    episodes: list[tuple[EpisodeMetrics, EpisodeMetrics]]
    expert_shares: dict[str, float] = field(default_factory=dict)


#: Held-out tasks with their all-human episode (computed once, compared with every controller).
Baseline = list[tuple[ScenarioContext, EpisodeMetrics]]


def baseline_episodes(s: Settings) -> Baseline:
    """One all-human episode per held-out task: every vehicle a human SUMO driver (penetration 0).

    :param s: settings (``horizon``, ``seed``)
    """
    _, test_set = scenario_split(s)
    return [(ctx, run_controller(ctx, None, seed=s.seed, horizon=s.horizon, penetration=0.0)) for ctx in test_set]


def evaluate(method: str, controller: Any, s: Settings, baseline: Baseline | None = None) -> Result:
    """One episode per held-out task with the controller, against the all-human episode of the same task and seed.

    :param method: name printed in the result
    :param controller: what ``run_controller`` accepts: ``"idm"``, ``"glosa"``, an expert, or a
        function ``raw observations -> accelerations`` (e.g. a :class:`UsageCounter`)
    :param s: settings (``horizon``, ``seed``, ``eval_penetration``)
    :param baseline: from :func:`baseline_episodes` (``None``: run it here)
    """
    baseline = baseline if baseline is not None else baseline_episodes(s)
    episodes = []
    for ctx, base in baseline:
        ours = run_controller(ctx, controller, seed=s.seed, horizon=s.horizon, penetration=s.eval_penetration)
        episodes.append((base, ours))
    # keyed (scenario, model seed, traffic seed), as compare() keys evaluation rows
    base_by_key = {(b.scenario, 0, b.seed): (b.co2_per_vehicle, float(b.throughput)) for b, _ in episodes}
    measured = {(m.scenario, 0, m.seed): (m.co2_per_vehicle, float(m.throughput)) for _, m in episodes}
    benefit = aggregate_benefit(measured, base_by_key)
    shares = controller.shares() if isinstance(controller, UsageCounter) else {}
    return Result(method, benefit.emission, benefit.throughput, episodes, shares)


def print_result(result: Result, s: Settings) -> None:
    """Print an evaluation readably: per scenario, then the aggregate benefit and the expert shares.

    :param result: output of :func:`evaluate`
    :param s: settings
    """
    print(f"\n{result.method} on {len(result.episodes)} held-out {DATASET} task(s), "
          f"AV penetration {s.eval_penetration:.0%}, horizon {s.horizon:g} s, seed {s.seed}:")  # fmt: skip
    print(f"  {'scenario':<24} {'CO2 g/veh (human)':>18} {'CO2 g/veh':>10} {'veh (human)':>12} {'veh':>5}")
    for base, ours in result.episodes:
        print(f"  {ours.scenario:<24} {base.co2_per_vehicle:>18.1f} {ours.co2_per_vehicle:>10.1f} "
              f"{base.throughput:>12d} {ours.throughput:>5d}")  # fmt: skip
    print(f"  emission benefit {result.emission_benefit:+.2f} %, throughput benefit {result.throughput_benefit:+.2f} % "
          "(vs. all human drivers; no emission credit where throughput drops)")  # fmt: skip
    if result.expert_shares:
        print("  expert shares: " + ", ".join(f"{n} {s:.0%}" for n, s in result.expert_shares.items()))
