"""Experiment configuration: one YAML per method, every number visible, strictly validated.

A config is a tree of frozen dataclasses. Loading refuses unknown keys and bad values with a one-line
message naming the key's dotted path (``ppo.learning_rate=-1 is invalid; must be > 0``). ``--set
key=value`` overrides use the same paths, values parsed as YAML scalars.
"""

from __future__ import annotations

import copy
import dataclasses
import types
import typing
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from mrmel_sb3.ecodriving.emissions import EMISSION_MODEL_NAMES
from mrmel_sb3.ecodriving.experts import ECO_EXPERTS
from mrmel_sb3.ecodriving.ray_backend import BACKENDS
from mrmel_sb3.ecodriving.reward import FLEET_MODES, SPEED_TERMS, STOP_PENALTIES
from mrmel_sb3.registry import CORE_EXPERTS

#: Expert names a config may list, in the paper's order: the eco-driving experts, then the core's.
#: (GLOSA and IDM, the three generic ones, then ``idm_av`` and ``sumo``, which are not in the paper's pool).
EXPERT_NAMES: tuple[str, ...] = (*ECO_EXPERTS[:2], *CORE_EXPERTS, *ECO_EXPERTS[2:])
CONTROLLERS = ("idm", "glosa", "sumo")
ACTIVATIONS = ("tanh", "relu", "elu", "leaky_relu")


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

        _check(
            self.stop_penalty in STOP_PENALTIES,
            f"{path}.stop_penalty",
            self.stop_penalty,
            f"allowed: {list(STOP_PENALTIES)}",
        )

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
        _check(
            (self.profile is None) != (self.dataset is None),
            f"{path}.profile",
            self.profile,
            "give exactly one of env.profile and env.dataset",
        )
        _check(
            self.tasks in ("approach", "intersection"),
            f"{path}.tasks",
            self.tasks,
            "allowed: ['approach', 'intersection']",
        )
        _check(
            self.eval_split in ("test", "validation"),
            f"{path}.eval_split",
            self.eval_split,
            "allowed: ['test', 'validation']",
        )
        _check(self.n_train_scenarios >= 1, f"{path}.n_train_scenarios", self.n_train_scenarios, "must be >= 1")
        _check(self.n_test_scenarios >= 1, f"{path}.n_test_scenarios", self.n_test_scenarios, "must be >= 1")
        _check(len(self.penetration) >= 1, f"{path}.penetration", self.penetration, "must list at least one rate")
        for i, p in enumerate(self.penetration):
            _check(0.0 <= p <= 1.0, f"{path}.penetration[{i}]", p, "must be in [0, 1]")
        _check(self.horizon > self.warmup, f"{path}.horizon", self.horizon, f"must exceed env.warmup={self.warmup}")
        _check(self.warmup >= 0, f"{path}.warmup", self.warmup, "must be >= 0")
        _check(self.n_sims >= 1, f"{path}.n_sims", self.n_sims, "must be >= 1")
        _check(self.slots_per_sim >= 1, f"{path}.slots_per_sim", self.slots_per_sim, "must be >= 1")
        _check(
            self.emission_model in EMISSION_MODEL_NAMES,
            f"{path}.emission_model",
            self.emission_model,
            f"allowed: {list(EMISSION_MODEL_NAMES)}",
        )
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

    def validate(self, path: str) -> None:
        _check(all(n >= 1 for n in self.net_arch), f"{path}.net_arch", self.net_arch, "layer sizes must be >= 1")
        if self.expert_prior is not None:
            _check(
                all(p > 0 for p in self.expert_prior),
                f"{path}.expert_prior",
                self.expert_prior,
                "initial expert probabilities must be > 0 (one per expert, in the order of experts)",
            )
        _check(self.activation in ACTIVATIONS, f"{path}.activation", self.activation, f"allowed: {list(ACTIVATIONS)}")
        for name in ("residual_entropy_weight", "expert_entropy_weight"):
            _check(getattr(self, name) >= 0, f"{path}.{name}", getattr(self, name), "must be >= 0")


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

    def validate(self, path: str) -> None:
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
class ExperimentConfig:
    """One method of the paper as a configuration of the same machinery.

    - ``controller`` set (``idm`` / ``glosa``): a fixed controller, no training;
    - otherwise PPO trains ``MRMELPolicy`` over ``experts``: multi-task RL = ``[zero]``, RRL(X) = ``[X]``,
      MRTL = ``[glosa]``, MRMEL = the pool of five.
    """

    method: str
    experts: list[str] = field(default_factory=list)
    gating: str = "hard"
    controller: str | None = None
    env: EnvSection = field(default_factory=EnvSection)
    policy: PolicySection = field(default_factory=PolicySection)
    ppo: PPOSection = field(default_factory=PPOSection)
    train: TrainSection = field(default_factory=TrainSection)
    evaluate: EvaluateSection = field(default_factory=EvaluateSection)

    def validate(self, path: str = "") -> None:
        p = f"{path}." if path else ""
        _check(
            bool(self.method) and self.method.replace("_", "").replace("-", "").isalnum(),
            f"{p}method",
            self.method,
            "use letters, digits, '_' or '-'",
        )
        _check(self.gating in ("hard", "soft"), f"{p}gating", self.gating, "allowed: ['hard', 'soft']")
        if self.controller is not None:
            _check(self.controller in CONTROLLERS, f"{p}controller", self.controller, f"allowed: {list(CONTROLLERS)}")
            _check(not self.experts, f"{p}experts", self.experts, "must be empty for a fixed controller")
        else:
            _check(len(self.experts) >= 1, f"{p}experts", self.experts, f"list at least one of {list(EXPERT_NAMES)}")
            for i, name in enumerate(self.experts):
                _check(name in EXPERT_NAMES, f"{p}experts[{i}]", name, f"allowed: {list(EXPERT_NAMES)}")
            _check(len(set(self.experts)) == len(self.experts), f"{p}experts", self.experts, "names must be unique")
            _check(
                self.gating == "hard" or "sumo" not in self.experts,
                f"{p}gating",
                self.gating,
                "must be hard with the 'sumo' expert (it hands the step over to SUMO: nothing to weigh)",
            )
            prior = self.policy.expert_prior
            if prior is not None:
                _check(
                    len(prior) == len(self.experts),
                    f"{p}policy.expert_prior",
                    prior,
                    f"needs {len(self.experts)} values, one per expert of {self.experts}",
                )
        self.env.validate(f"{p}env")
        self.policy.validate(f"{p}policy")
        self.ppo.validate(f"{p}ppo")
        self.train.validate(f"{p}train")
        self.evaluate.validate(f"{p}evaluate")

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
        value = yaml.safe_load(raw)
        if parts == ["method"]:
            _check_method_override(item, value, data.get("method"))
        node[parts[-1]] = value
    return data


def _check_method_override(item: str, value: Any, current: Any) -> None:
    """``--set method=...`` would only relabel the run: what trains is the config's experts, gating and controller.

    :param item: the ``--set`` string, for the message
    :param value: the method it names
    :param current: the config's own method
    :raises ConfigError: a method that is not a packaged config's, or another one than the config's
    """
    # the methods of the packaged configs (quickstart.yaml trains mrmel: a config's name is not always its method)
    names = sorted(
        {str(read_config_data(PACKAGED_CONFIGS / f"{name}.yaml").get("method")) for name in packaged_config_names()}
    )
    if value not in names:
        raise ConfigError(
            f"--set {item!r}: method {value!r} is unknown; allowed: {names} (a method is its config: "
            "mrmel-sb3 train <method>; a new one is a YAML file with its own method: label)"
        )
    if current is not None and value != current:
        raise ConfigError(
            f"--set {item!r} would only relabel {current!r}'s run (its experts, gating and controller stay); "
            f"train {value!r} with its config: mrmel-sb3 train {value}"
        )


#: The configs shipped with the package (one YAML per method, each a short override of ``base.yaml``).
PACKAGED_CONFIGS = Path(__file__).resolve().parents[1] / "configs"
#: The key naming the config a file inherits from.
BASE_KEY = "base"


def packaged_config_names() -> list[str]:
    """Names of the packaged configs that run as a method (``base`` only holds the shared settings)."""
    return sorted(p.stem for p in PACKAGED_CONFIGS.glob("*.yaml") if p.stem != "base")


def merge_config_data(base: Mapping[str, Any], override: Mapping[str, Any]) -> dict[str, Any]:
    """Deep-merge two raw config mappings: sections merge key by key, any other value (a list too) is replaced.

    :param base: the inherited mapping
    :param override: the mapping whose values win
    """
    merged: dict[str, Any] = copy.deepcopy(dict(base))
    for key, value in override.items():
        if isinstance(value, Mapping) and isinstance(merged.get(key), Mapping):
            merged[key] = merge_config_data(merged[key], value)
        else:
            merged[key] = copy.deepcopy(value)
    return merged


def _read_yaml(path: Path) -> dict[str, Any]:
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as err:
        first = str(err).splitlines()[0]
        raise ConfigError(f"config file {str(path)!r} is not valid YAML: {first}") from None
    if not isinstance(data, Mapping):
        raise ConfigError(f"config file {str(path)!r} is invalid; expected a mapping at the top level")
    return dict(data)


def _base_path(name: Any, child: Path) -> Path:
    """Where ``base: name`` of ``child`` points: a file beside ``child``, else a packaged config."""
    if not isinstance(name, str) or not name:
        raise ConfigError(f"{str(child)!r}: {BASE_KEY}={name!r} is invalid; expected the name of a config")
    candidates = [child.parent / name, child.parent / f"{name}.yaml"]
    if Path(name).suffix == "" and Path(name).parent == Path("."):
        candidates.append(PACKAGED_CONFIGS / f"{name}.yaml")
    for candidate in candidates:
        if candidate.is_file():
            return candidate.resolve()
    raise ConfigError(
        f"{str(child)!r}: {BASE_KEY}={name!r} does not exist; give a YAML file beside it or a packaged config: "
        f"{sorted(p.stem for p in PACKAGED_CONFIGS.glob('*.yaml'))}"
    )


def read_config_data(path: str | Path) -> dict[str, Any]:
    """Read a YAML config and the chain of configs it inherits from (``base: name``), merged into one mapping.

    ``base`` names a YAML file beside the config (``.yaml`` may be left out) or a packaged config. Sections
    merge key by key; lists and scalars of the inheriting file replace the base's. The result has no
    ``base`` key and is what :func:`from_dict` validates.

    :param path: YAML file
    """
    chain: list[Path] = []
    layers: list[dict[str, Any]] = []
    current = Path(path).resolve()
    while True:
        if current in chain:
            loop = " -> ".join(p.name for p in [*chain[chain.index(current) :], current])
            raise ConfigError(f"config file {str(path)!r}: {BASE_KEY} inheritance has a cycle: {loop}")
        chain.append(current)
        data = _read_yaml(current)
        layers.append(data)
        if BASE_KEY not in data:
            break
        current = _base_path(data.pop(BASE_KEY), current)
    merged: dict[str, Any] = {}
    for layer in reversed(layers):
        merged = merge_config_data(merged, layer)
    return merged


def load_config(path: str | Path, overrides: Sequence[str] = ()) -> ExperimentConfig:
    """Read a YAML config file (with its ``base:`` chain), apply ``--set`` overrides and validate.

    :param path: YAML file, or the name of a packaged config (``mrmel``, ``mrtl``, ``glosa``... the files of
        ``mrmel_sb3/configs``), so that ``mrmel-sb3 train mrmel`` works outside the repository
    :param overrides: ``key.path=value`` strings
    """
    path = Path(path)
    packaged = PACKAGED_CONFIGS / f"{path.name}.yaml"
    if not path.is_file() and path.suffix == "" and path.parent == Path(".") and packaged.is_file():
        path = packaged
    if not path.is_file():
        names = packaged_config_names()
        raise ConfigError(f"config file {str(path)!r} does not exist; give a YAML file or a packaged config: {names}")
    return from_dict(apply_overrides(read_config_data(path), overrides))
