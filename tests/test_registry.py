"""Experts by name: built-ins, mappings with keyword arguments, import paths, and where they are accepted."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from helpers_envs import PointMassEnv
from stable_baselines3.common.vec_env import DummyVecEnv

from mrmel_sb3 import ConstantExpert, MRMELVecEnv, ZeroExpert
from mrmel_sb3.experts_pendulum import BalanceExpert
from mrmel_sb3.registry import CORE_EXPERTS, make_expert, make_experts, register_expert, registered_experts


def obs_batch(n: int = 3, dim: int = 1) -> np.ndarray:
    return np.zeros((n, 2 * dim), dtype=np.float32)


def test_builtin_generic_experts() -> None:
    acc, dec, zero = make_experts(["const_acc", "const_dec", "zero"])
    assert isinstance(acc, ConstantExpert) and acc.name == "const_acc" and acc.value.tolist() == [np.float32(0.1)]
    assert isinstance(dec, ConstantExpert) and dec.name == "const_dec" and dec.value.tolist() == [np.float32(-0.1)]
    assert isinstance(zero, ZeroExpert) and zero.name == "zero" and zero.action_dim == 1


def test_mapping_passes_keyword_arguments_and_label() -> None:
    acc = make_expert({"name": "const_acc", "value": 0.2})
    assert acc.name == "const_acc" and acc.act(obs_batch()).tolist() == [[np.float32(0.2)]] * 3
    dec = make_expert({"name": "const_dec", "value": 0.5, "label": "brake"})
    assert dec.name == "brake" and dec.act(obs_batch(1)).tolist() == [[-0.5]]
    balance = make_expert({"name": "mrmel_sb3.experts_pendulum:BalanceExpert", "kp": 7.0, "label": "pd7"})
    assert isinstance(balance, BalanceExpert) and balance.kp == 7.0 and balance.name == "pd7"


def test_builtins_follow_the_action_dimension() -> None:
    zero, acc = make_experts(["zero", {"name": "const_acc", "value": 0.3}], action_dim=2)
    assert zero.act(obs_batch(4, 2)).shape == (4, 2)
    np.testing.assert_allclose(acc.act(obs_batch(1, 2)), [[0.3, 0.3]])


@pytest.mark.parametrize(
    "path", ["mrmel_sb3.experts_pendulum:BalanceExpert", "mrmel_sb3.experts_pendulum.BalanceExpert"]
)
def test_import_paths(path: str) -> None:
    assert isinstance(make_expert(path), BalanceExpert)


def test_package_level_names_resolve() -> None:
    # What an rl-zoo3 user writes first: the package's own class by dotted name.
    assert isinstance(make_expert("mrmel_sb3.ZeroExpert"), ZeroExpert)


def test_expert_objects_pass_through() -> None:
    expert = ConstantExpert(0.7, name="c07")
    assert make_experts([expert, "zero"])[0] is expert


def test_eco_driving_experts_by_name_take_the_layout() -> None:
    from mrmel_sb3.ecodriving.experts import GLOSAExpert, IDMExpert
    from mrmel_sb3.ecodriving.observation import ObservationLayout

    layout = ObservationLayout()
    glosa, idm = make_experts(["glosa", {"name": "idm", "time_headway": 1.5}], layout=layout)
    assert isinstance(glosa, GLOSAExpert) and glosa.layout is layout
    assert isinstance(idm, IDMExpert) and idm.params["time_headway"] == 1.5 and idm.name == "idm"
    # importing the eco-driving package registered its experts after the core's
    assert registered_experts() == (*CORE_EXPERTS, "glosa", "idm", "idm_av", "sumo")


def test_register_expert_adds_a_name_once() -> None:
    def build(context: Any, kwargs: dict[str, Any]) -> ZeroExpert:
        return ZeroExpert(context.action_dim, name="still")

    register_expert("still_for_test", build)
    register_expert("still_for_test", build)  # the same builder again: a module imported twice
    assert make_expert("still_for_test", action_dim=2).name == "still"
    with pytest.raises(ValueError, match=r"expert 'still_for_test' is already registered"):
        register_expert("still_for_test", lambda context, kwargs: ZeroExpert())
    with pytest.raises(ValueError, match=r"name='a.b' is invalid"):
        register_expert("a.b", build)


@pytest.mark.parametrize(
    ("spec", "match"),
    [
        (
            "pid",
            r"expert 'pid' is unknown; allowed: \['const_acc', 'const_dec', 'zero'.*\] or an import path",
        ),
        ({"value": 0.2}, r"a mapping needs a string 'name' key"),
        ({"name": "const_acc", "valu": 0.2}, r"expert 'const_acc': keyword arguments \['valu'\] are invalid"),
        ({"name": "const_acc", "value": -1.0}, r"value=-1.0 is invalid; must be > 0"),
        ("no_such_pkg.mod:Thing", r"cannot import module 'no_such_pkg.mod'"),
        ("mrmel_sb3.experts_pendulum:Nope", r"module 'mrmel_sb3.experts_pendulum' has no attribute 'Nope'"),
        ("mrmel_sb3.experts_pendulum:MAX_TORQUE", r"is not callable"),
        ("mrmel_sb3.experts_pendulum:pendulum_energy", r"keyword arguments \[\] are invalid"),
        (3, r"expert 3 is invalid; an expert needs a str `name` and `act\(obs\)`"),
    ],
)
def test_bad_specs_get_one_line_errors(spec: Any, match: str) -> None:
    with pytest.raises(ValueError, match=match) as err:
        make_expert(spec)
    assert "\n" not in str(err.value)


def test_a_string_is_not_a_pool() -> None:
    with pytest.raises(ValueError, match=r"experts='zero' is invalid; give a list"):
        make_experts("zero")  # type: ignore[arg-type]


def test_mrmel_vec_env_accepts_specs() -> None:
    venv = DummyVecEnv([lambda: PointMassEnv(dim=2) for _ in range(2)])
    env = MRMELVecEnv(venv, ["zero", {"name": "const_acc", "value": 0.2}, ConstantExpert([1.0, 2.0], name="c")])
    assert env.expert_names == ("zero", "const_acc", "c")
    env.reset()
    np.testing.assert_allclose(env.nominal_actions[0], [[0.0, 0.0], [0.2, 0.2], [1.0, 2.0]])
    with pytest.raises(ValueError, match=r"^MRMELVecEnv: expert 'pid' is unknown"):
        MRMELVecEnv(venv, ["pid"])
    with pytest.raises(ValueError, match=r"expert names \['zero'\] appear twice"):
        MRMELVecEnv(venv, ["zero", "zero"])


def test_configs_and_factory_use_the_registry() -> None:
    from mrmel_sb3.experiments.config import EXPERT_NAMES
    from mrmel_sb3.experiments.factory import make_experts as factory_make_experts

    assert EXPERT_NAMES == ("glosa", "idm", "const_acc", "const_dec", "zero", "idm_av", "sumo")
    assert set(EXPERT_NAMES) <= set(registered_experts())
    pool = factory_make_experts(list(EXPERT_NAMES))
    assert [e.name for e in pool] == list(EXPERT_NAMES)
    # only SUMO's own driver hands the step over (the env must then accept NaN)
    assert [e.name for e in pool if getattr(e, "hands_over", False)] == ["sumo"]
    with pytest.raises(ValueError, match="expert 'pid' is unknown"):
        factory_make_experts(["pid"])


def test_registry_imports_no_eco_driving_module_until_asked() -> None:
    code = (
        "import sys, mrmel_sb3.registry as r; r.make_experts(['zero', 'const_acc', 'const_dec']);"
        "print(sorted(m for m in sys.modules if m.startswith('mrmel_sb3.ecodriving')))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        check=True,
        timeout=120,
        cwd=Path(__file__).resolve().parents[1],
    )
    assert out.stdout.strip() == "[]"
