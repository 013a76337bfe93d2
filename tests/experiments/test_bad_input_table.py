"""One table of bad inputs for every entry point: each gives a one-line error naming the bad value and
what is allowed; at the CLI never a traceback (``mrmel-sb3: error: ...`` on stderr, exit status 2).

Kinds of rows:

- ``cli``: ``mrmel-sb3 ...`` (``main(argv)``) returns 2 and prints exactly one line
  ``mrmel-sb3: error: ...`` on stderr (captured at the file-descriptor level, so worker processes count);
- ``argparse``: a flag value argparse itself refuses (``SystemExit(2)``, its usage + one error line);
- ``api``: a Python call raises ``ValueError`` with a single-line message.

Every row lists the fragments the message must contain: the bad value (or file) and what is allowed.
"""

from __future__ import annotations

import json
import re
import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces

from mrmel_sb3.experiments.cli import main

ROOT = Path(__file__).resolve().parents[2]
CONFIG = ROOT / "configs" / "mrmel.yaml"
IDM_CONFIG = ROOT / "configs" / "idm.yaml"
ZOO = ROOT / "tests" / "fixtures" / "intersectionzoo" / "testville" / "0"
POOL = ["glosa", "idm", "const_acc", "const_dec", "zero"]


# Assets --------------------------------------------------------------------------------------------
class _FakeEcoEnv(gym.Env):
    """The eco-driving observation and action spaces, nothing else (enough to build and save models)."""

    def __init__(self) -> None:
        from mrmel_sb3.ecodriving.observation import ObservationLayout

        self.layout = ObservationLayout()
        self.observation_space = self.layout.observation_space()
        self.action_space = spaces.Box(-3.0, 3.0, (1,), np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        return self.layout.empty(1)[0], {}

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict]:
        return self.layout.empty(1)[0], 0.0, False, False, {}


class Assets:
    """Files the rows need, built once per module on first use.

    :param root: a module-scoped temporary folder
    """

    def __init__(self, root: Path) -> None:
        self.root = root
        self._cache: dict[str, Any] = {}

    def _once(self, key: str, make: Callable[[], Any]) -> Any:
        if key not in self._cache:
            self._cache[key] = make()
        return self._cache[key]

    def run_folder(self, name: str, model_bytes: bytes | None, config: bool = True) -> Path:
        folder = self.root / name
        folder.mkdir(parents=True, exist_ok=True)
        if config:
            shutil.copy(CONFIG, folder / "config.yaml")
        if model_bytes is not None:
            (folder / "model.zip").write_bytes(model_bytes)
        return folder

    def plain_ppo_zip(self) -> bytes:
        def make() -> bytes:
            from stable_baselines3 import PPO
            from stable_baselines3.common.vec_env import DummyVecEnv

            path = self.root / "plain_ppo.zip"
            PPO(
                "MlpPolicy",
                DummyVecEnv([_FakeEcoEnv]),
                n_steps=8,
                batch_size=8,
                policy_kwargs={"net_arch": [4]},
                device="cpu",
            ).save(path)
            return path.read_bytes()

        return self._once("plain", make)

    def mrmel_zip(self, experts: tuple[str, ...]) -> bytes:
        def make() -> bytes:
            from stable_baselines3 import PPO
            from stable_baselines3.common.vec_env import DummyVecEnv

            from mrmel_sb3 import MRMELPolicy, MRMELVecEnv
            from mrmel_sb3.experiments.factory import make_experts

            path = self.root / f"mrmel_{'_'.join(experts)}.zip"
            env = MRMELVecEnv(DummyVecEnv([_FakeEcoEnv]), make_experts(list(experts)))
            PPO(MRMELPolicy, env, n_steps=8, batch_size=8, policy_kwargs={"net_arch": [4]}, device="cpu").save(path)
            return path.read_bytes()

        return self._once(f"mrmel{experts}", make)


@pytest.fixture(scope="module")
def assets(tmp_path_factory: pytest.TempPathFactory) -> Assets:
    return Assets(tmp_path_factory.mktemp("bad-input-assets"))


@pytest.fixture(scope="module")
def eco_env() -> Any:
    """A one-simulation, two-slot eco-driving env (in-process), reset once."""
    pytest.importorskip("libsumo")
    from mrmel_sb3.ecodriving.scenarios import ScenarioSet
    from mrmel_sb3.ecodriving.vec_env import EcoDrivingVecEnv

    scenarios = ScenarioSet.from_profile("salt-lake-city", 1, seed=0, length_scale=0.3)
    env = EcoDrivingVecEnv(scenarios, n_sims=1, slots_per_sim=2, horizon=40.0, warmup=5.0, start_method="inprocess")
    env.reset()
    yield env
    env.close()


# Row builders ----------------------------------------------------------------------------------------
def _config_text(tmp: Path, text: str) -> Path:
    path = tmp / "bad.yaml"
    path.write_text(text)
    return path


def _zoo_city(tmp: Path, drop: str | None = None, inflows: str | None = None) -> Path:
    city = tmp / "city"
    shutil.copytree(ZOO, city / "0")
    if drop is not None:
        (city / "0" / drop).unlink()
    if inflows is not None:
        (city / "0" / "inflows.txt").write_text(inflows)
    return city


def _scenario_file(tmp: Path, edit: Callable[[dict], Any]) -> Path:
    from mrmel_sb3.ecodriving.scenarios import ScenarioSet

    path = tmp / "set.json"
    ScenarioSet.from_profile("salt-lake-city", 2, seed=0).save(path)
    data = json.loads(path.read_text())
    edit(data)
    path.write_text(json.dumps(data))
    return path


def _load_set(path: Path) -> Callable[[], Any]:
    from mrmel_sb3.ecodriving.scenarios import ScenarioSet

    return lambda: ScenarioSet.load(path)


def _truncated(data: bytes) -> bytes:
    return data[: len(data) // 2]


def _corrupt_member(data: bytes) -> bytes:
    # flip bytes in the middle of the archive (inside a member): the central directory stays readable
    mid = len(data) // 3
    return data[:mid] + bytes(b ^ 0xFF for b in data[mid : mid + 64]) + data[mid + 64 :]


def _mrmel_step(action: float) -> Callable[[], Any]:
    from stable_baselines3.common.vec_env import DummyVecEnv

    from mrmel_sb3 import MRMELVecEnv, ZeroExpert

    env = MRMELVecEnv(DummyVecEnv([_FakeEcoEnv, _FakeEcoEnv]), [ZeroExpert(), ZeroExpert(name="zero2")])
    env.reset()
    actions = np.array([[0.0, 1.0, 0.0], [action, 1.0, 0.0]], np.float32)
    return lambda: env.step(actions)


def _mrmel_step_expert_part(action: float) -> Callable[[], Any]:
    from stable_baselines3.common.vec_env import DummyVecEnv

    from mrmel_sb3 import MRMELVecEnv, ZeroExpert

    env = MRMELVecEnv(DummyVecEnv([_FakeEcoEnv]), [ZeroExpert(), ZeroExpert(name="zero2")])
    env.reset()
    return lambda: env.step(np.array([[0.0, action, 0.0]], np.float32))


def _controller_with_plain_model(tmp: Path, assets: Assets) -> Callable[[], Any]:
    from stable_baselines3 import PPO

    from mrmel_sb3.experiments.factory import make_mixer
    from mrmel_sb3.mixer import MRMELController

    path = tmp / "plain.zip"
    path.write_bytes(assets.plain_ppo_zip())
    model = PPO.load(path, device="cpu")
    return lambda: MRMELController(model, make_mixer(POOL))


def _check_model(assets: Assets, tmp: Path, data: bytes) -> Callable[[], Any]:
    from mrmel_sb3.experiments.config import load_config
    from mrmel_sb3.experiments.runs import check_model_file

    path = tmp / "model.zip"
    path.write_bytes(data)
    return lambda: check_model_file(path, load_config(CONFIG), CONFIG)


@dataclass(frozen=True)
class Row:
    """One bad input.

    :param kind: ``cli``, ``argparse`` or ``api``
    :param make: ``(tmp_path, assets) ->`` argv (cli, argparse) or a zero-argument callable (api)
    :param must: fragments the error line must contain (the bad value, what is allowed)
    """

    kind: str
    make: Callable[[Path, Assets], Any]
    must: tuple[str, ...]


def _train(*extra: Any) -> Callable[[Path, Assets], list[str]]:
    return lambda tmp, a: ["train", str(CONFIG), "--out", str(tmp / "run"), *map(str, extra)]


def _evaluate_idm(*extra: Any) -> Callable[[Path, Assets], list[str]]:
    return lambda tmp, a: ["evaluate", "idm", "--out", str(tmp / "x.csv"), *map(str, extra)]


def _evaluate(target: Callable[[Path, Assets], Path]) -> Callable[[Path, Assets], list[str]]:
    return lambda tmp, a: ["evaluate", str(target(tmp, a)), "--out", str(tmp / "x.csv"), "--n-scenarios", "1"]


# fmt: off
TABLE: list[Any] = [
    # --- configs ------------------------------------------------------------------------------------
    pytest.param(
        Row(
            "cli",
            lambda tmp, a: [
                "train",
                str(_config_text(tmp, CONFIG.read_text().replace("\nenv:\n", "\nenv:\n  n_simz: 2\n", 1))),
                "--out",
                str(tmp / "run"),
            ],
            ("env.n_simz is an unknown key", "allowed here", "n_sims"),
        ),
        id="config-unknown-key",
    ),
    pytest.param(
        Row("cli", _train("--set", "ppo.nsteps=8"), ("ppo.nsteps is an unknown key", "n_steps")),
        id="config-unknown-key-set",
    ),
    pytest.param(
        Row("cli", _train("--set", "ppo.n_steps=abc"), ("ppo.n_steps='abc' is invalid", "expected an integer")),
        id="config-wrong-type-int",
    ),
    pytest.param(
        Row(
            "cli",
            _train("--set", "ppo.normalize_reward=maybe"),
            ("ppo.normalize_reward='maybe' is invalid", "expected true or false"),
        ),
        id="config-wrong-type-bool",
    ),
    pytest.param(
        Row("cli", _train("--set", "env.penetration=0.5"), ("env.penetration=0.5 is invalid", "expected a list")),
        id="config-wrong-type-list",
    ),
    pytest.param(
        Row("cli", _train("--set", "ppo.gamma=1.5"), ("ppo.gamma=1.5 is invalid", "must be in (0, 1]")),
        id="config-out-of-range",
    ),
    pytest.param(
        Row("cli", _train("--set", "ppo.learning_rate=-1"), ("ppo.learning_rate=-1.0 is invalid", "must be > 0")),
        id="config-out-of-range-negative",
    ),
    pytest.param(
        Row(
            "cli",
            _train("--set", "env.penetration=[0.3,1.5]"),
            ("env.penetration[1]=1.5 is invalid", "must be in [0, 1]"),
        ),
        id="config-out-of-range-list",
    ),
    pytest.param(
        Row("cli", _train("--set", "experts=[glosa,pid]"), ("experts[1]='pid' is invalid", "allowed", "'idm'")),
        id="config-unknown-expert",
    ),
    pytest.param(
        Row("cli", _train("--set", "gating=medium"), ("gating='medium' is invalid", "'hard', 'soft'")),
        id="config-bad-gating",
    ),
    pytest.param(
        Row("cli", _train("--set", "method=nosuch"), ("method 'nosuch' is unknown", "allowed", "'mrtl'", "'mrmel'")),
        id="config-unknown-method-set",
    ),
    pytest.param(
        Row("cli", _train("--set", "method=mrtl"), ("would only relabel 'mrmel'", "mrmel-sb3 train mrtl")),
        id="config-relabelling-method-set",
    ),
    pytest.param(
        Row(
            "cli",
            lambda tmp, a: ["train", str(tmp / "missing.yaml"), "--out", str(tmp / "run")],
            ("missing.yaml", "does not exist"),
        ),
        id="config-missing-file",
    ),
    pytest.param(
        Row(
            "cli",
            lambda tmp, a: [
                "train",
                str(_config_text(tmp, "method: mrmel\nexperts: [glosa, idm\n")),
                "--out",
                str(tmp / "run"),
            ],
            ("bad.yaml", "is not valid YAML"),
        ),
        id="config-invalid-yaml",
    ),
    pytest.param(
        Row(
            "cli",
            lambda tmp, a: ["train", str(_config_text(tmp, "- glosa\n- idm\n")), "--out", str(tmp / "r")],
            ("bad.yaml' is invalid", "expected a mapping at the top level"),
        ),
        id="config-not-a-mapping",
    ),
    pytest.param(
        Row(
            "cli",
            lambda tmp, a: ["train", str(IDM_CONFIG), "--out", str(tmp / "run")],
            ("method 'idm' is the fixed controller 'idm'", "evaluate it instead"),
        ),
        id="train-fixed-controller",
    ),
    # --- CLI flags ----------------------------------------------------------------------------------
    pytest.param(
        Row("cli", _train("--set", "novalue"), ("--set 'novalue' is invalid", "use key.path=value")),
        id="flag-set-no-equals",
    ),
    pytest.param(
        Row("cli", _train("--set", "=3"), ("--set '=3' is invalid", "use key.path=value")), id="flag-set-no-key"
    ),
    pytest.param(
        Row("cli", _train("--set", "ppo..n_steps=1"), ("--set 'ppo..n_steps=1' is invalid", "use key.path=value")),
        id="flag-set-empty-key-part",
    ),
    pytest.param(
        Row("cli", _train("--set", "ppo.n_steps.x=1"), ("ppo.n_steps.x=1", "n_steps is not a section")),
        id="flag-set-not-a-section",
    ),
    pytest.param(
        Row("cli", _evaluate_idm("--penetration", "1.5"), ("--penetration=1.5 is invalid", "must be in [0, 1]")),
        id="flag-penetration",
    ),
    pytest.param(
        Row("cli", _evaluate_idm("--penetration", "-0.1"), ("--penetration=-0.1 is invalid", "must be in [0, 1]")),
        id="flag-penetration-negative",
    ),
    pytest.param(
        Row(
            "cli",
            _evaluate_idm("--residual-scale", "0"),
            ("--residual-scale=0.0 is invalid for 'idm'", "trained model"),
        ),
        id="flag-residual-scale-no-model",
    ),
    pytest.param(
        Row("cli", _evaluate_idm("--n-scenarios", "0"), ("--n-scenarios=0 is invalid", "must be >= 1")),
        id="flag-n-scenarios",
    ),
    pytest.param(
        Row("cli", _evaluate_idm("--n-scenarios", "-1"), ("--n-scenarios=-1 is invalid", "must be >= 1")),
        id="flag-n-scenarios-negative",
    ),
    pytest.param(
        Row("cli", _evaluate_idm("--workers", "0"), ("workers=0 is invalid", "must be >= 1")), id="flag-workers"
    ),
    pytest.param(
        Row("argparse", _evaluate_idm("--backend", "spark"), ("--backend", "invalid choice: 'spark'", "local")),
        id="flag-backend",
    ),
    pytest.param(
        Row("argparse", _evaluate_idm("--split", "dev"), ("--split", "invalid choice: 'dev'", "test")), id="flag-split"
    ),
    pytest.param(
        Row("argparse", _evaluate_idm("--n-scenarios", "two"), ("--n-scenarios", "invalid int value: 'two'")),
        id="flag-n-scenarios-not-int",
    ),
    pytest.param(
        Row(
            "cli",
            _evaluate(lambda tmp, a: tmp / "nowhere" / "model.zip"),
            ("nowhere", "is neither a run folder, a model .zip, nor a controller", "idm, glosa"),
        ),
        id="flag-nonexistent-model",
    ),
    pytest.param(
        Row(
            "cli",
            _evaluate(lambda tmp, a: a.run_folder(f"nomodel-{tmp.name}", None)),
            ("model.zip' does not exist", "train first"),
        ),
        id="run-folder-without-model",
    ),
    pytest.param(
        Row(
            "cli",
            _evaluate(lambda tmp, a: a.run_folder(f"noconfig-{tmp.name}", b"x", config=False)),
            ("config.yaml' does not exist", "pass --config"),
        ),
        id="run-folder-without-config",
    ),
    pytest.param(
        Row(
            "cli",
            lambda tmp, a: ["train", str(CONFIG), "--out", str(tmp / "empty"), "--resume"],
            ("--resume", "empty", "has no config.yaml", "nothing to resume"),
        ),
        id="resume-without-run",
    ),
    # --- scenario files -----------------------------------------------------------------------------
    pytest.param(
        Row("api", lambda tmp, a: _load_set(tmp / "nope.json"), ("nope.json", "does not exist")),
        id="scenarios-missing-file",
    ),
    pytest.param(
        Row("api", lambda tmp, a: _load_set(_config_text(tmp, "{not json")), ("bad.yaml", "is not valid JSON")),
        id="scenarios-invalid-json",
    ),
    pytest.param(
        Row(
            "api",
            lambda tmp, a: _load_set(_scenario_file(tmp, lambda d: d.update(format="other"))),
            ("set.json", "is not a scenario set", "'mrmel-sb3-scenarios'"),
        ),
        id="scenarios-wrong-format",
    ),
    pytest.param(
        Row(
            "api",
            lambda tmp, a: _load_set(_scenario_file(tmp, lambda d: d.update(version=99))),
            ("version=99", "allowed 1"),
        ),
        id="scenarios-wrong-version",
    ),
    pytest.param(
        Row(
            "api",
            lambda tmp, a: _load_set(_scenario_file(tmp, lambda d: d["contexts"][1].update(penetration=1.5))),
            ("contexts[1]", "penetration", "1.5"),
        ),
        id="scenarios-bad-context-value",
    ),
    pytest.param(
        Row(
            "api",
            lambda tmp, a: _load_set(_scenario_file(tmp, lambda d: d["contexts"][0].update(colour=1))),
            ("contexts[0]", "unknown fields ['colour']", "allowed"),
        ),
        id="scenarios-unknown-context-field",
    ),
    # --- IntersectionZoo folders --------------------------------------------------------------------
    pytest.param(
        Row("api", lambda tmp, a: _zoo(_zoo_city(tmp, drop="net.net.xml")), ("missing file net.net.xml",)),
        id="zoo-missing-net",
    ),
    pytest.param(
        Row(
            "api",
            lambda tmp, a: _zoo(_zoo_city(tmp, inflows="6000\nlots\n8000\n12000\n")),
            ("inflows.txt line 2 is not a number", "'lots'"),
        ),
        id="zoo-malformed-inflows",
    ),
    pytest.param(
        Row(
            "api",
            lambda tmp, a: _zoo(_zoo_city(tmp, inflows="6000\n-5\n8000\n12000\n")),
            ("inflows.txt line 2 is -5.0", "must be a number >= 0"),
        ),
        id="zoo-negative-inflow",
    ),
    pytest.param(
        Row("api", lambda tmp, a: _zoo(tmp / "no-city"), ("no-city", "does not exist")), id="zoo-missing-folder"
    ),
    pytest.param(
        Row(
            "cli",
            lambda tmp, a: [
                "evaluate",
                "idm",
                "--dataset",
                str(_zoo_city(tmp, drop="net.net.xml")),
                "--out",
                str(tmp / "x.csv"),
            ],
            ("missing file net.net.xml",),
        ),
        id="zoo-missing-net-cli",
    ),
    pytest.param(
        Row(
            "cli",
            lambda tmp, a: [
                "evaluate",
                "idm",
                "--dataset",
                str(_zoo_city(tmp, inflows="x\n")),
                "--out",
                str(tmp / "x.csv"),
            ],
            ("inflows.txt line 1 is not a number", "'x'"),
        ),
        id="zoo-malformed-inflows-cli",
    ),
    # --- saved models -------------------------------------------------------------------------------
    pytest.param(
        Row(
            "cli",
            _evaluate(lambda tmp, a: a.run_folder(f"plain-{tmp.name}", a.plain_ppo_zip())),
            ("model.zip' has action space Box(", "not an MRMELActionSpace", "allowed"),
        ),
        id="model-plain-ppo",
    ),
    pytest.param(
        Row(
            "cli",
            _evaluate(lambda tmp, a: a.run_folder(f"k2-{tmp.name}", a.mrmel_zip(("glosa", "idm")))),
            (
                "experts ['glosa', 'idm']",
                "has experts=['glosa', 'idm', 'const_acc', 'const_dec', 'zero']",
                "pass --config",
            ),
        ),
        id="model-other-experts",
    ),
    pytest.param(
        Row(
            "cli",
            _evaluate(lambda tmp, a: a.run_folder(f"trunc-{tmp.name}", _truncated(a.mrmel_zip(tuple(POOL))))),
            ("model.zip' is unreadable", "allowed: a model.zip saved by mrmel-sb3 train"),
        ),
        id="model-truncated-zip",
    ),
    pytest.param(
        Row(
            "cli",
            _evaluate(lambda tmp, a: a.run_folder(f"garbage-{tmp.name}", b"PK\x03\x04 not a zip")),
            ("model.zip' is unreadable", "allowed"),
        ),
        id="model-garbage-zip",
    ),
    pytest.param(
        Row(
            "api",
            lambda tmp, a: _check_model(a, tmp, _corrupt_member(a.mrmel_zip(tuple(POOL)))),
            ("model.zip' is unreadable", "allowed"),
        ),
        id="model-corrupt-member",
    ),
    pytest.param(
        Row("api", _controller_with_plain_model, ("action space Box(", "does not match", "experts")),
        id="model-plain-ppo-controller",
    ),
    # --- actions with NaN / inf ---------------------------------------------------------------------
    pytest.param(
        Row("api", lambda tmp, a: _mrmel_step(np.nan), ("NaN/inf for envs [1]", "must be finite")),
        id="actions-nan-mrmel",
    ),
    pytest.param(
        Row("api", lambda tmp, a: _mrmel_step(np.inf), ("NaN/inf for envs [1]", "must be finite")),
        id="actions-inf-mrmel",
    ),
    pytest.param(
        Row("api", lambda tmp, a: _mrmel_step_expert_part(np.nan), ("NaN/inf for envs [0]", "must be finite")),
        id="actions-nan-in-expert-part-mrmel",
    ),
]
# fmt: on


def _zoo(path: Path) -> Callable[[], Any]:
    from mrmel_sb3.ecodriving.scenarios import ScenarioSet

    return lambda: ScenarioSet.from_intersectionzoo(path)


def _check_line(line: str, must: tuple[str, ...]) -> None:
    for fragment in must:
        assert fragment in line, f"{fragment!r} not in {line!r}"


@pytest.mark.parametrize("row", TABLE)
def test_bad_input(row: Row, tmp_path: Path, assets: Assets, capfd: pytest.CaptureFixture[str]) -> None:
    made = row.make(tmp_path, assets)
    if row.kind == "api":
        with pytest.raises(ValueError, match=re.escape(row.must[0])) as err:
            made()
        message = str(err.value)
        assert "\n" not in message, message
        _check_line(message, row.must)
        return
    capfd.readouterr()
    if row.kind == "argparse":
        with pytest.raises(SystemExit) as exit_info:
            main(made)
        assert exit_info.value.code == 2
        err = capfd.readouterr().err
        assert "Traceback" not in err
        _check_line(err.strip().splitlines()[-1], row.must)
        return
    assert main(made) == 2
    err = capfd.readouterr().err
    assert "Traceback" not in err, err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("mrmel-sb3: error: "), err
    _check_line(lines[0], row.must)
    for output in ("x.csv", "run", "empty"):  # nothing written: no CSV, no run folder (train, --resume)
        assert not (tmp_path / output).exists(), output


@pytest.mark.parametrize(("value", "shown"), [(np.nan, "nan"), (np.inf, "inf"), (-np.inf, "-inf")])
def test_non_finite_actions_to_the_eco_driving_env(eco_env: Any, value: float, shown: str) -> None:
    actions = np.zeros((eco_env.num_envs, 1), np.float32)
    actions[1, 0] = value
    with pytest.raises(ValueError, match=re.escape("env 1 (sim 0, slot 1)")) as err:
        eco_env.step(actions)
    message = str(err.value)
    assert "\n" not in message
    _check_line(message, ("env 1 (sim 0, slot 1)", f"is {shown}", "actions must be finite"))
    eco_env.step(np.zeros((eco_env.num_envs, 1), np.float32))  # the env still works after the refusal
