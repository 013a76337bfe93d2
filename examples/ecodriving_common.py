"""Shared plumbing of the eco-driving examples (``train_*.py``, ``evaluate_*.py``).

Each example is one method of the paper written with the Python API; this module holds what they
share, so every script shows only what makes its method different (its experts and gating):

- :func:`parse_args`: the common flags (``--timesteps``, ``--seed``, ``--horizon``, ``--out``, ``--paper``, ...);
- :func:`scenario_split`: training and held-out tasks of the built-in Salt Lake City dataset (IntersectionZoo's
  single-approach tasks; held-out tasks come from other intersections);
- :func:`train`: ``EcoDrivingVecEnv`` → ``MRMELVecEnv`` → ``ActiveVecNormalize`` → ``PPO(MRMELPolicy)``, with a
  budget in AV decisions (:class:`~mrmel_sb3.ActiveDecisionBudget`);
- :func:`evaluate` and :func:`print_result`: episodes on held-out scenarios against the all-human
  baseline, with the emission and throughput benefit computed as IntersectionZoo does.

The default budget is small (a couple of minutes on 2 cores) and so is the network; ``--paper`` switches
to the paper's 4×256 actor and critic (``PAPER_POLICY_KWARGS``) and learning rate 1e-4
(``PAPER_PPO_KWARGS``). A small budget gives a small (often negative) benefit: it is printed as measured.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from stable_baselines3 import PPO

from mrmel_sb3 import (
    PAPER_POLICY_KWARGS,
    PAPER_PPO_KWARGS,
    ActiveAgentRolloutBuffer,
    ActiveDecisionBudget,
    ActiveVecNormalize,
    ExpertUsageCallback,
    MRMELController,
    MRMELPolicy,
    MRMELVecEnv,
)
from mrmel_sb3.ecodriving.metrics import EpisodeMetrics, run_controller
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

#: A function ``raw EcoDrivingVecEnv -> MRMELVecEnv over it``: what defines a method (experts, gating).
MakeEnv = Callable[[EcoDrivingVecEnv], MRMELVecEnv]


class _HelpFormatter(argparse.ArgumentDefaultsHelpFormatter, argparse.RawDescriptionHelpFormatter):
    pass


def parse_args(description: str, argv: Sequence[str] | None, train: bool = True) -> argparse.Namespace:
    """The examples' command line.

    :param description: the script's one-line description
    :param argv: arguments (``None``: ``sys.argv[1:]``)
    :param train: add the training flags (``False`` for the fixed-controller scripts)
    """
    p = argparse.ArgumentParser(description=description, formatter_class=_HelpFormatter)
    p.add_argument("--seed", type=int, default=0, help="seed of the scenarios, the env and the model")
    p.add_argument("--horizon", type=float, default=200.0, help="episode length in s, 25 s warm-up included")
    p.add_argument("--n-train", type=int, default=8, help="training scenarios")
    p.add_argument("--n-test", type=int, default=2, help="held-out scenarios for the evaluation")
    p.add_argument("--eval-penetration", type=float, default=1.0, help="AV penetration of the evaluation episodes")
    if train:
        p.add_argument(
            "--timesteps", type=int, default=65536, help="training budget in AV decisions (slot-steps with an AV)"
        )
        p.add_argument("--out", default="runs/examples", help="folder for TensorBoard logs and the model")
        p.add_argument("--paper", action="store_true", help="the paper's 4x256 networks and learning rate 1e-4")
        p.add_argument("--n-sims", type=int, default=2, help="SUMO simulations (worker processes)")
        p.add_argument("--slots", type=int, default=16, help="AV slots per simulation")
        p.add_argument("--n-steps", type=int, default=64, help="PPO rollout length per slot")
        p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    args = p.parse_args(argv)
    if args.n_train < 1 or args.n_test < 1:
        p.error("--n-train and --n-test must be >= 1")
    return args


def scenario_split(args: argparse.Namespace) -> tuple[ScenarioSet, ScenarioSet]:
    """Training tasks from the dataset's train split, each at every penetration of :data:`TRAIN_PENETRATIONS`,
    and held-out tasks from its test split (other intersections).

    :param args: parsed arguments (``n_train``, ``n_test``, ``seed``)
    """
    splits = ScenarioSet.from_intersectionzoo(DATASET).split_by_intersection()
    train = splits["train"].subsample(args.n_train, seed=args.seed)
    train = ScenarioSet([ctx.replace(penetration=p) for ctx in train for p in TRAIN_PENETRATIONS])
    return train, splits["test"].subsample(args.n_test, seed=args.seed)


@dataclass
class Trained:
    """A trained model and what it needs to drive a simulation outside the VecEnv.

    :param model: the PPO model
    :param mixer: the :class:`~mrmel_sb3.ExpertMixer` it was trained with (experts, bounds, gating)
    :param active_index: index of the slot's active flag in the observation
    :param seconds: training wall time
    """

    model: PPO
    mixer: Any
    active_index: int
    seconds: float


def train(method: str, make_env: MakeEnv, args: argparse.Namespace) -> Trained:
    """Train ``PPO(MRMELPolicy)`` over a pool of experts on the training scenarios.

    :param method: run name (TensorBoard subfolder and model file)
    :param make_env: ``raw env -> MRMELVecEnv(raw, experts, ...)`` (the method)
    :param args: parsed arguments
    """
    train_set, _ = scenario_split(args)
    # One SB3 env per AV slot; every slot of every simulation is driven by the same policy.
    raw = EcoDrivingVecEnv(train_set, n_sims=args.n_sims, slots_per_sim=args.slots, horizon=args.horizon,
                           seed=args.seed)  # fmt: skip
    active = raw.layout.index("active")
    try:
        # Experts read the raw (physical) observation: MRMELVecEnv sits directly on the raw env.
        mixed = make_env(raw)
        # The env scales its own observations: only rewards are normalised, with statistics from active slots.
        env = ActiveVecNormalize(mixed, active_index=active, norm_obs=False, norm_reward=True)
        policy_kwargs = PAPER_POLICY_KWARGS if args.paper else SMALL_POLICY_KWARGS
        learning_rate = PAPER_PPO_KWARGS["learning_rate"] if args.paper else SMALL_LEARNING_RATE
        rollout = args.n_steps * env.num_envs
        model = PPO(
            MRMELPolicy,
            env,
            learning_rate=learning_rate,
            n_steps=args.n_steps,
            batch_size=max(32, rollout // 4),
            policy_kwargs=policy_kwargs,
            # Only slots holding a vehicle are trained on (empty slots are one-step dummy episodes).
            rollout_buffer_class=ActiveAgentRolloutBuffer,
            rollout_buffer_kwargs={"active_index": active},
            tensorboard_log=str(Path(args.out) / "tb"),
            seed=args.seed,
            device="cpu",
        )
        start = time.perf_counter()
        # ExpertUsageCallback logs mrmel/expert_share/<name> per rollout (the paper's Figure 4). The budget
        # counts AV decisions (empty slots are not decisions) and stops at the rollout that spends it.
        budget = ActiveDecisionBudget(args.timesteps, active_index=active, progress_bar=not args.no_progress)
        model.learn(10**12, callback=[ExpertUsageCallback(), budget], tb_log_name=method)
        seconds = time.perf_counter() - start
        model.save(Path(args.out) / f"{method}.zip")
        mixer = mixed.mixer  # the same experts, bounds and gating, to drive simulations outside the VecEnv
    finally:
        raw.close()
    print(f"trained {method} for {model.av_decisions} AV decisions ({model.num_timesteps} slot-steps) in {seconds:.0f} s "
          f"(TensorBoard: tensorboard --logdir {Path(args.out) / 'tb'})")  # fmt: skip
    return Trained(model, mixer, active, seconds)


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
    :param expert_shares: per expert, share of AV-steps (trained methods only)
    """

    method: str
    emission_benefit: float
    throughput_benefit: float
    episodes: list[tuple[EpisodeMetrics, EpisodeMetrics]]
    expert_shares: dict[str, float] = field(default_factory=dict)


def evaluate(method: str, controller: Any, args: argparse.Namespace) -> Result:
    """One episode per held-out scenario with the controller, and one with everyone human.

    :param method: name printed in the result
    :param controller: what ``run_controller`` accepts: ``"idm"``, ``"glosa"``, an expert, or a
        function ``raw observations -> accelerations`` (e.g. a :class:`UsageCounter`)
    :param args: parsed arguments (``horizon``, ``seed``, ``eval_penetration``)
    """
    _, test_set = scenario_split(args)
    episodes = []
    for ctx in test_set:
        # The baseline: the same scenario and seed, every vehicle a human SUMO driver (penetration 0).
        base = run_controller(ctx, None, seed=args.seed, horizon=args.horizon, penetration=0.0)
        ours = run_controller(ctx, controller, seed=args.seed, horizon=args.horizon, penetration=args.eval_penetration)
        episodes.append((base, ours))
    # keyed (scenario, model seed, traffic seed), as compare() keys evaluation rows
    baseline = {(b.scenario, 0, b.seed): (b.co2_per_vehicle, float(b.throughput)) for b, _ in episodes}
    measured = {(m.scenario, 0, m.seed): (m.co2_per_vehicle, float(m.throughput)) for _, m in episodes}
    benefit = aggregate_benefit(measured, baseline)
    shares = controller.shares() if isinstance(controller, UsageCounter) else {}
    return Result(method, benefit.emission, benefit.throughput, episodes, shares)


def evaluate_trained(method: str, trained: Trained, args: argparse.Namespace) -> Result:
    """:func:`evaluate` a trained model through an :class:`~mrmel_sb3.MRMELController` (deterministic).

    :param method: name printed in the result
    :param trained: output of :func:`train`
    :param args: parsed arguments
    """
    # VecNormalize only normalised rewards, so the controller feeds the raw observation to the policy.
    controller = MRMELController(trained.model, trained.mixer, deterministic=True)
    return evaluate(method, UsageCounter(controller, trained.active_index), args)


def print_result(result: Result, args: argparse.Namespace) -> None:
    """Print the evaluation readably: per scenario, then the aggregate benefit and the expert shares.

    :param result: output of :func:`evaluate`
    :param args: parsed arguments
    """
    print(f"\n{result.method} on {len(result.episodes)} held-out {DATASET} task(s), "
          f"AV penetration {args.eval_penetration:.0%}, horizon {args.horizon:g} s, seed {args.seed}:")  # fmt: skip
    print(f"  {'scenario':<24} {'CO2 g/veh (human)':>18} {'CO2 g/veh':>10} {'veh (human)':>12} {'veh':>5}")
    for base, ours in result.episodes:
        print(f"  {ours.scenario:<24} {base.co2_per_vehicle:>18.1f} {ours.co2_per_vehicle:>10.1f} "
              f"{base.throughput:>12d} {ours.throughput:>5d}")  # fmt: skip
    print(f"  emission benefit {result.emission_benefit:+.2f} %, throughput benefit {result.throughput_benefit:+.2f} % "
          "(vs. all human drivers; no emission credit where throughput drops)")  # fmt: skip
    if result.expert_shares:
        print("  expert shares: " + ", ".join(f"{n} {s:.0%}" for n, s in result.expert_shares.items()))


def run_training_example(method: str, description: str, make_env: MakeEnv, argv: Sequence[str] | None) -> Result:
    """The whole training example: parse, train, evaluate on held-out scenarios, print.

    :param method: run name
    :param description: the script's description (``--help``)
    :param make_env: ``raw env -> MRMELVecEnv(raw, experts, ...)`` (the method)
    :param argv: command-line arguments
    """
    args = parse_args(description, argv)
    trained = train(method, make_env, args)
    result = evaluate_trained(method, trained, args)
    print_result(result, args)
    return result


def run_controller_example(method: str, description: str, controller: Any, argv: Sequence[str] | None) -> Result:
    """The fixed-controller example: evaluate it against the all-human baseline and print.

    :param method: name printed
    :param description: the script's description (``--help``)
    :param controller: ``"idm"``, ``"glosa"`` or an expert
    :param argv: command-line arguments
    """
    args = parse_args(description, argv, train=False)
    result = evaluate(method, controller, args)
    print_result(result, args)
    return result
