"""Experiment configuration: one YAML per method, every number visible, strictly validated.

A config is a tree of frozen dataclasses. Loading refuses unknown keys and bad values with a one-line
message naming the key's dotted path (``ppo.learning_rate=-1 is invalid; must be > 0``). ``--set
key=value`` overrides use the same paths, values parsed as YAML scalars.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from mrmel_sb3.ecodriving.emissions import EMISSION_MODEL_NAMES
from mrmel_sb3.ecodriving.ray_backend import BACKENDS
from mrmel_sb3.registry import BUILTIN_EXPERTS

#: Expert names a config may list: the registry's built-ins (see :mod:`mrmel_sb3.registry`).
EXPERT_NAMES = BUILTIN_EXPERTS
CONTROLLERS = ("idm", "glosa", "sumo")
ACTIVATIONS = ("tanh", "relu", "elu", "leaky_relu")
GATE_CREDITS = ("joint", "counterfactual", "baseline")
TRAIN_ON = ("all", "own")  # task_gate.train_on


class ConfigError(ValueError):
    """A config key is unknown or its value is invalid (the message names the key's path)."""


def _check(cond: bool, path: str, value: Any, allowed: str) -> None:
    if not cond:
        raise ConfigError(f"{path}={value!r} is invalid; {allowed}")


@dataclass(frozen=True)
class RewardSection:
    """The paper's reward ``r = v − w_emission·e − w_stop·s − w_accel·|a|`` and the fleet-sharing probability."""

    w_emission: float = 30.0
    w_stop: float = 15.0
    w_accel: float = 10.0
    p_shared: float = 0.2
    speed_term: str = "deficit"
    fleet: str = "lane"
    stop_penalty: str = "event"

    def validate(self, path: str) -> None:
        from mrmel_sb3.ecodriving.reward import FLEET_MODES, SPEED_TERMS, STOP_PENALTIES

        _check(self.stop_penalty in STOP_PENALTIES, f"{path}.stop_penalty", self.stop_penalty,
               f"allowed: {list(STOP_PENALTIES)}")  # fmt: skip

        for name in ("w_emission", "w_stop", "w_accel"):
            _check(getattr(self, name) >= 0, f"{path}.{name}", getattr(self, name), "must be >= 0")
        _check(0.0 <= self.p_shared <= 1.0, f"{path}.p_shared", self.p_shared, "must be in [0, 1]")
        _check(self.speed_term in SPEED_TERMS, f"{path}.speed_term", self.speed_term, f"allowed: {list(SPEED_TERMS)}")
        _check(self.fleet in FLEET_MODES, f"{path}.fleet", self.fleet, f"allowed: {list(FLEET_MODES)}")


@dataclass(frozen=True)
class EnvSection:
    """Where scenarios come from and how the eco-driving simulation runs."""

    profile: str | None = None
    dataset: str | None = "salt-lake-city"
    tasks: str = "approach"
    eval_split: str = "test"
    n_train_scenarios: int = 64
    n_test_scenarios: int = 8
    scenario_seed: int = 0
    penetration: list[float] = field(default_factory=lambda: [0.3, 1.0])
    horizon: float = 1000.0
    warmup: float = 25.0
    n_sims: int = 2
    slots_per_sim: int = 32
    emission_model: str = "neuralmoves"
    backend: str = "local"
    ray_address: str | None = None
    reward: RewardSection = field(default_factory=RewardSection)

    def validate(self, path: str) -> None:
        _check((self.profile is None) != (self.dataset is None), f"{path}.profile", self.profile,
               "give exactly one of env.profile and env.dataset")  # fmt: skip
        _check(self.tasks in ("approach", "intersection"), f"{path}.tasks", self.tasks,
               "allowed: ['approach', 'intersection']")  # fmt: skip
        _check(self.eval_split in ("test", "validation"), f"{path}.eval_split", self.eval_split,
               "allowed: ['test', 'validation']")  # fmt: skip
        _check(self.n_train_scenarios >= 1, f"{path}.n_train_scenarios", self.n_train_scenarios, "must be >= 1")
        _check(self.n_test_scenarios >= 1, f"{path}.n_test_scenarios", self.n_test_scenarios, "must be >= 1")
        _check(len(self.penetration) >= 1, f"{path}.penetration", self.penetration, "must list at least one rate")
        for i, p in enumerate(self.penetration):
            _check(0.0 <= p <= 1.0, f"{path}.penetration[{i}]", p, "must be in [0, 1]")
        _check(self.horizon > self.warmup, f"{path}.horizon", self.horizon, f"must exceed env.warmup={self.warmup}")
        _check(self.warmup >= 0, f"{path}.warmup", self.warmup, "must be >= 0")
        _check(self.n_sims >= 1, f"{path}.n_sims", self.n_sims, "must be >= 1")
        _check(self.slots_per_sim >= 1, f"{path}.slots_per_sim", self.slots_per_sim, "must be >= 1")
        _check(self.emission_model in EMISSION_MODEL_NAMES, f"{path}.emission_model", self.emission_model,
               f"allowed: {list(EMISSION_MODEL_NAMES)}")  # fmt: skip
        _check(self.backend in BACKENDS, f"{path}.backend", self.backend, f"allowed: {list(BACKENDS)}")
        self.reward.validate(f"{path}.reward")


@dataclass(frozen=True)
class PolicySection:
    """Network and MRMEL policy options (the paper: 4×256 actor and critic)."""

    net_arch: list[int] = field(default_factory=lambda: [256, 256, 256, 256])
    activation: str = "tanh"
    log_std_init: float = 0.0
    residual_entropy_weight: float = 1.0
    expert_entropy_weight: float = 1.0
    expert_prior: list[float] | None = None
    residual_per_expert: bool = False
    gate_temperature: float = 1.0

    def validate(self, path: str) -> None:
        _check(all(n >= 1 for n in self.net_arch), f"{path}.net_arch", self.net_arch, "layer sizes must be >= 1")
        if self.expert_prior is not None:
            _check(all(p > 0 for p in self.expert_prior), f"{path}.expert_prior", self.expert_prior,
                   "initial expert probabilities must be > 0 (one per expert, in the order of experts)")  # fmt: skip
        _check(self.activation in ACTIVATIONS, f"{path}.activation", self.activation, f"allowed: {list(ACTIVATIONS)}")
        for name in ("residual_entropy_weight", "expert_entropy_weight"):
            _check(getattr(self, name) >= 0, f"{path}.{name}", getattr(self, name), "must be >= 0")
        _check(math.isfinite(self.gate_temperature) and self.gate_temperature > 0, f"{path}.gate_temperature",
               self.gate_temperature, "must be finite and > 0")  # fmt: skip


@dataclass(frozen=True)
class PPOSection:
    """PPO hyperparameters (the paper: learning rate 1e-4); passed to ``stable_baselines3.PPO``."""

    learning_rate: float = 1e-4
    n_steps: int = 128
    batch_size: int = 1024
    n_epochs: int = 10
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip_range: float = 0.2
    ent_coef: float = 0.0
    vf_coef: float = 0.5
    max_grad_norm: float = 0.5
    normalize_reward: bool = True
    #: credit of the expert choice: ``joint`` (PPO, the paper: one advantage for the whole action),
    #: ``counterfactual`` or ``baseline`` (:class:`~mrmel_sb3.CounterfactualGatePPO`: the chosen expert's
    #: action value, or the step's return, against the gate's expectation of the experts' action values;
    #: hard gating only)
    gate_credit: str = "joint"

    def validate(self, path: str) -> None:
        _check(
            self.gate_credit in GATE_CREDITS, f"{path}.gate_credit", self.gate_credit, f"allowed: {list(GATE_CREDITS)}"
        )
        _check(self.learning_rate > 0, f"{path}.learning_rate", self.learning_rate, "must be > 0")
        for name in ("n_steps", "batch_size", "n_epochs"):
            _check(getattr(self, name) >= 1, f"{path}.{name}", getattr(self, name), "must be >= 1")
        _check(0 < self.gamma <= 1, f"{path}.gamma", self.gamma, "must be in (0, 1]")
        _check(0 <= self.gae_lambda <= 1, f"{path}.gae_lambda", self.gae_lambda, "must be in [0, 1]")
        _check(self.clip_range > 0, f"{path}.clip_range", self.clip_range, "must be > 0")
        for name in ("ent_coef", "vf_coef", "max_grad_norm"):
            _check(getattr(self, name) >= 0, f"{path}.{name}", getattr(self, name), "must be >= 0")


@dataclass(frozen=True)
class TrainSection:
    """Budget, seed, checkpoints and periodic evaluation, all counted in AV decisions.

    An AV decision is one active slot-step: one AV choosing an action. SB3's timesteps count every slot of
    every step, empty slots included, so a budget in timesteps would depend on how many slots are empty.

    ``torch_threads`` is the learner's intra-op thread count. The SUMO workers need the cores too: on this
    2-core machine, 2 torch threads made a rollout and update 4.2x slower than 1 (measured).
    """

    av_decisions: int = 200_000
    seed: int = 0
    checkpoint_freq: int = 20_000
    eval_freq: int = 50_000
    eval_episodes: int = 1
    output_dir: str = "runs"
    torch_threads: int = 1

    def validate(self, path: str) -> None:
        _check(self.av_decisions >= 1, f"{path}.av_decisions", self.av_decisions, "must be >= 1")
        _check(self.checkpoint_freq >= 1, f"{path}.checkpoint_freq", self.checkpoint_freq, "must be >= 1")
        _check(self.eval_freq >= 0, f"{path}.eval_freq", self.eval_freq, "must be >= 0 (0 disables)")
        _check(self.eval_episodes >= 1, f"{path}.eval_episodes", self.eval_episodes, "must be >= 1")
        _check(self.torch_threads >= 1, f"{path}.torch_threads", self.torch_threads, "must be >= 1")


@dataclass(frozen=True)
class EvaluateSection:
    """Evaluation protocol: seeds and episodes per scenario, penetrations."""

    seeds: list[int] = field(default_factory=lambda: [0, 1, 2])
    episodes: int = 1
    penetration: list[float] = field(default_factory=lambda: [0.3, 1.0])

    def validate(self, path: str) -> None:
        _check(len(self.seeds) >= 1, f"{path}.seeds", self.seeds, "must list at least one seed")
        _check(len(set(self.seeds)) == len(self.seeds), f"{path}.seeds", self.seeds, "seeds must be distinct")
        _check(self.episodes >= 1, f"{path}.episodes", self.episodes, "must be >= 1")
        for i, p in enumerate(self.penetration):
            _check(0.0 <= p <= 1.0, f"{path}.penetration[{i}]", p, "must be in [0, 1]")


@dataclass(frozen=True)
class TaskGateSection:
    """A task-level gate (:class:`~mrmel_sb3.context_gate.ContextGate`): one expert per task and penetration.

    Before PPO trains, each of ``experts`` drives the first ``fit_tasks`` tasks of the train split alone
    (every penetration of ``env.penetration``, traffic ``seeds``), beside the all-human baseline; the gate is
    fit on those fleet outcomes (CO2 per vehicle with the throughput rule, as the table scores it). At
    evaluation, a task the gate gives to the trained pool's expert is driven by the trained policy (its
    residual on that expert); any other expert drives its task alone. Empty ``experts``: no task gate.
    ``train_on``: ``all`` trains PPO on every train task and penetration; ``own`` only on the (task,
    penetration) pairs the fitted gate gives to the trained pool's expert, the ones its policy will drive.
    """

    experts: list[str] = field(default_factory=list)
    fit_tasks: int = 256
    seeds: list[int] = field(default_factory=lambda: [0])
    l2: float = 0.1
    hidden: int = 0
    train_on: str = "all"

    @property
    def enabled(self) -> bool:
        """Whether the config has a task gate."""
        return bool(self.experts)

    def validate(self, path: str) -> None:
        _check(self.train_on in TRAIN_ON, f"{path}.train_on", self.train_on, f"allowed: {list(TRAIN_ON)}")
        if not self.experts:
            return
        _check(
            len(self.experts) >= 2, f"{path}.experts", self.experts, "list two or more experts (or none: no task gate)"
        )
        for i, name in enumerate(self.experts):
            _check(name in EXPERT_NAMES, f"{path}.experts[{i}]", name, f"allowed: {list(EXPERT_NAMES)}")
        _check(len(set(self.experts)) == len(self.experts), f"{path}.experts", self.experts, "names must be unique")
        _check(self.fit_tasks >= 2, f"{path}.fit_tasks", self.fit_tasks, "must be >= 2")
        _check(len(self.seeds) >= 1 and len(set(self.seeds)) == len(self.seeds), f"{path}.seeds", self.seeds,
               "list at least one seed, each once")  # fmt: skip
        _check(math.isfinite(self.l2) and self.l2 >= 0, f"{path}.l2", self.l2, "must be finite and >= 0")
        _check(self.hidden >= 0, f"{path}.hidden", self.hidden, "must be >= 0 (0: a linear gate)")


@dataclass(frozen=True)
class ExperimentConfig:
    """One method of the paper as a configuration of the same machinery.

    - ``controller`` set (``idm`` / ``glosa``): a fixed controller, no training;
    - otherwise PPO trains ``MRMELPolicy`` over ``experts``: multi-task RL = ``[zero]``, RRL(X) = ``[X]``,
      MRTL = ``[glosa]``, MRMEL = the pool of five.

    ``hold_steps`` keeps each chosen expert for that many steps (:class:`~mrmel_sb3.hold.ExpertHold`);
    ``1`` is the paper's choice at every step.
    """

    method: str
    experts: list[str] = field(default_factory=list)
    gating: str = "hard"
    hold_steps: int = 1
    controller: str | None = None
    env: EnvSection = field(default_factory=EnvSection)
    policy: PolicySection = field(default_factory=PolicySection)
    ppo: PPOSection = field(default_factory=PPOSection)
    train: TrainSection = field(default_factory=TrainSection)
    evaluate: EvaluateSection = field(default_factory=EvaluateSection)
    task_gate: TaskGateSection = field(default_factory=TaskGateSection)

    def validate(self, path: str = "") -> None:
        p = f"{path}." if path else ""
        _check(bool(self.method) and self.method.replace("_", "").replace("-", "").isalnum(), f"{p}method",
               self.method, "use letters, digits, '_' or '-'")  # fmt: skip
        _check(self.gating in ("hard", "soft"), f"{p}gating", self.gating, "allowed: ['hard', 'soft']")
        _check(isinstance(self.hold_steps, int) and not isinstance(self.hold_steps, bool) and self.hold_steps >= 1,
               f"{p}hold_steps", self.hold_steps, "must be an integer >= 1 (1: choose an expert every step)")  # fmt: skip
        _check(self.hold_steps == 1 or self.gating == "hard", f"{p}hold_steps", self.hold_steps,
               "needs gating: hard (soft gating has no choice to hold)")  # fmt: skip
        if self.ppo.gate_credit != "joint":
            _check(self.gating == "hard" and self.hold_steps == 1 and not self.policy.residual_per_expert,
                   f"{p}ppo.gate_credit", self.ppo.gate_credit,
                   "needs gating: hard, hold_steps: 1 and policy.residual_per_expert: false")  # fmt: skip
        if self.controller is not None:
            _check(self.controller in CONTROLLERS, f"{p}controller", self.controller, f"allowed: {list(CONTROLLERS)}")
            _check(not self.experts, f"{p}experts", self.experts, "must be empty for a fixed controller")
        else:
            _check(len(self.experts) >= 1, f"{p}experts", self.experts, f"list at least one of {list(EXPERT_NAMES)}")
            for i, name in enumerate(self.experts):
                _check(name in EXPERT_NAMES, f"{p}experts[{i}]", name, f"allowed: {list(EXPERT_NAMES)}")
            _check(len(set(self.experts)) == len(self.experts), f"{p}experts", self.experts, "names must be unique")
            _check(self.gating == "hard" or "sumo" not in self.experts, f"{p}gating", self.gating,
                   "must be hard with the 'sumo' expert (it hands the step over to SUMO: nothing to weigh)")  # fmt: skip
            prior = self.policy.expert_prior
            if prior is not None:
                _check(len(prior) == len(self.experts), f"{p}policy.expert_prior", prior,
                       f"needs {len(self.experts)} values, one per expert of {self.experts}")  # fmt: skip
        self.env.validate(f"{p}env")
        self.policy.validate(f"{p}policy")
        self.ppo.validate(f"{p}ppo")
        self.train.validate(f"{p}train")
        self.evaluate.validate(f"{p}evaluate")
        self.task_gate.validate(f"{p}task_gate")
        if self.task_gate.enabled:
            _check(self.controller is None and len(self.experts) == 1 and self.experts[0] in self.task_gate.experts,
                   f"{p}experts", self.experts,
                   f"a task gate needs a learned method with one expert, one of task_gate.experts {self.task_gate.experts}: "
                   "the trained policy drives the tasks the gate gives to it")  # fmt: skip

    @property
    def trains(self) -> bool:
        """Whether this method is learned (False for the fixed controllers)."""
        return self.controller is None

    def to_dict(self) -> dict[str, Any]:
        """Plain-dict form (round-trips through :func:`from_dict`)."""
        return dataclasses.asdict(self)


# Generic strict loading ------------------------------------------------------------------------------
def _convert(tp: Any, value: Any, path: str) -> Any:
    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, Mapping):
            raise ConfigError(
                f"{path}={value!r} is invalid; expected a mapping of {[f.name for f in dataclasses.fields(tp)]}"
            )
        return _build(tp, value, path)
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(tp)
        if value is None and type(None) in args:
            return None
        inner = [a for a in args if a is not type(None)]
        return _convert(inner[0], value, path)
    if origin is list:
        (item,) = typing.get_args(tp)
        if not isinstance(value, Sequence) or isinstance(value, str):
            raise ConfigError(f"{path}={value!r} is invalid; expected a list")
        return [_convert(item, v, f"{path}[{i}]") for i, v in enumerate(value)]
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{path}={value!r} is invalid; expected true or false")
        return value
    if tp is int:
        if isinstance(value, bool) or not (isinstance(value, int) or (isinstance(value, float) and value.is_integer())):
            raise ConfigError(f"{path}={value!r} is invalid; expected an integer")
        return int(value)
    if tp is float:
        if isinstance(value, str):
            try:
                value = float(value)  # YAML 1.1 reads "1e-4" as a string
            except ValueError:
                raise ConfigError(f"{path}={value!r} is invalid; expected a number") from None
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{path}={value!r} is invalid; expected a number")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{path}={value!r} is invalid; expected a string")
        return value
    raise TypeError(f"unsupported config type {tp} at {path}")


def _build(cls: Any, data: Mapping[str, Any], path: str) -> Any:
    hints = typing.get_type_hints(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    unknown = [k for k in data if k not in names]
    if "total_timesteps" in unknown and "av_decisions" in names:
        raise ConfigError(
            f"{path}.total_timesteps was renamed {path}.av_decisions: budgets count AV decisions (active slot-steps)"
        )
    if unknown:
        where = f"{path}.{unknown[0]}" if path else str(unknown[0])
        raise ConfigError(f"{where} is an unknown key; allowed here: {names}")
    kwargs = {k: _convert(hints[k], v, f"{path}.{k}" if path else k) for k, v in data.items()}
    try:
        return cls(**kwargs)
    except TypeError as err:  # a required key is missing
        raise ConfigError(f"{path or 'config'}: {err}".replace("__init__() ", "")) from None


def from_dict(data: Mapping[str, Any]) -> ExperimentConfig:
    """Build and validate a config from a plain mapping.

    :param data: parsed YAML
    """
    if not isinstance(data, Mapping):
        raise ConfigError(f"config={data!r} is invalid; expected a mapping at the top level")
    config = _build(ExperimentConfig, data, "")
    config.validate()
    return config


def apply_overrides(data: dict[str, Any], overrides: Sequence[str]) -> dict[str, Any]:
    """Apply ``key.path=value`` overrides (values parsed as YAML) to a raw config mapping.

    :param data: raw mapping (modified copy returned)
    :param overrides: strings like ``"ppo.learning_rate=3e-4"``
    """
    import copy

    data = copy.deepcopy(data)
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"--set {item!r} is invalid; use key.path=value")
        key, raw = item.split("=", 1)
        parts = key.strip().split(".")
        if not all(parts):
            raise ConfigError(f"--set {item!r} is invalid; use key.path=value")
        node = data
        for part in parts[:-1]:
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                raise ConfigError(f"--set {item!r}: {part} is not a section")
        node[parts[-1]] = yaml.safe_load(raw)
    return data


#: The configs shipped with the package (one YAML per method).
PACKAGED_CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def load_config(path: str | Path, overrides: Sequence[str] = ()) -> ExperimentConfig:
    """Read a YAML config file, apply ``--set`` overrides and validate.

    :param path: YAML file, or the name of a packaged config (``mrmel``, ``mrtl``, ``glosa``... the files of
        ``mrmel_sb3/configs``), so that ``mrmel-sb3 train mrmel`` works outside the repository
    :param overrides: ``key.path=value`` strings
    """
    path = Path(path)
    packaged = PACKAGED_CONFIGS / f"{path.name}.yaml"
    if not path.is_file() and path.suffix == "" and path.parent == Path(".") and packaged.is_file():
        path = packaged
    if not path.is_file():
        names = sorted(p.stem for p in PACKAGED_CONFIGS.glob("*.yaml"))
        raise ConfigError(f"config file {str(path)!r} does not exist; give a YAML file or a packaged config: {names}")
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as err:
        first = str(err).splitlines()[0]
        raise ConfigError(f"config file {str(path)!r} is not valid YAML: {first}") from None
    return from_dict(apply_overrides(data, overrides))
