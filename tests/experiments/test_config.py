"""Validation of the experiment configs in ``configs/`` and of ``--set`` overrides."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import yaml

from mrmel_sb3.experiments.config import (
    PACKAGED_CONFIGS,
    ConfigError,
    from_dict,
    load_config,
    packaged_config_names,
    read_config_data,
)

CONFIGS = Path(__file__).resolve().parents[2] / "configs"
#: Every packaged config written out in full, as it was before the configs became overrides of ``base.yaml``.
FULL_CONFIGS = Path(__file__).resolve().parents[1] / "fixtures" / "packaged_configs.json"
PAPER_METHODS = {
    "idm",
    "glosa",
    "multitask",
    "mrtl",
    "rrl_idm",
    "rrl_const_acc",
    "rrl_const_dec",
    "mrmel",
    "mrmel_soft",
    "mrmel_paper",
}


def test_every_paper_method_has_a_valid_config() -> None:
    found = {name: load_config(CONFIGS / f"{name}.yaml") for name in packaged_config_names()}
    assert set(found) >= PAPER_METHODS
    assert found["mrmel"].experts == ["glosa", "idm", "const_acc", "const_dec", "zero"]
    assert found["mrmel_soft"].gating == "soft"
    assert found["multitask"].experts == ["zero"] and found["mrtl"].experts == ["glosa"]
    assert not found["idm"].trains and not found["glosa"].trains and found["mrmel"].trains
    # The paper's numbers are shown, not hidden in defaults: its variant keeps them, the recipe names its changes.
    raw = yaml.safe_load((CONFIGS / "base.yaml").read_text())
    assert read_config_data(CONFIGS / "mrmel_paper.yaml") == {**raw, "method": "mrmel_paper"}
    assert raw["ppo"]["learning_rate"] == pytest.approx(1e-4) and raw["policy"]["net_arch"] == [256] * 4
    assert raw["ppo"]["gamma"] == pytest.approx(0.99) and "expert_prior" not in raw["policy"]
    assert raw["env"]["reward"] == {
        "w_emission": 30.0,
        "w_stop": 15.0,
        "w_accel": 10.0,
        "p_shared": 0.2,
        "speed_term": "deficit",
        "fleet": "lane",
        "stop_penalty": "event",
    }
    recipe = read_config_data(CONFIGS / "mrmel.yaml")
    assert recipe["policy"]["net_arch"] == [256] * 4 and recipe["gating"] == "hard"  # the paper's network and gating
    # every learned method trains on the same reward and PPO settings (a fair table)
    learned = [found[m] for m in sorted(PAPER_METHODS) if found[m].trains and m != "mrmel_paper"]
    assert {(c.env.reward, c.ppo.learning_rate, c.ppo.gamma, c.ppo.n_steps) for c in learned} == {
        (found["mrmel"].env.reward, 3e-4, 0.995, 256)
    }
    # The configs run on the built-in real dataset, not on a synthetic profile.
    assert raw["env"]["dataset"] == "salt-lake-city" and raw["env"]["profile"] is None
    assert found["mrmel"].env.dataset == "salt-lake-city" and found["mrmel"].env.profile is None
    assert found["sumo"].controller == "sumo" and not found["sumo"].trains


def test_overrides_apply_with_yaml_values() -> None:
    cfg = load_config(CONFIGS / "mrmel.yaml", ["ppo.learning_rate=3e-4", "env.penetration=[1.0]", "train.seed=7"])
    assert cfg.ppo.learning_rate == pytest.approx(3e-4) and cfg.env.penetration == [1.0] and cfg.train.seed == 7
    synthetic = load_config(CONFIGS / "mrmel.yaml", ["env.dataset=null", "env.profile=salt-lake-city"])
    assert synthetic.env.dataset is None and synthetic.env.profile == "salt-lake-city"


@pytest.mark.parametrize(
    ("overrides", "match"),
    [
        (["ppo.learning_rat=1"], r"ppo\.learning_rat is an unknown key"),
        (["ppo.learning_rate=-1"], r"ppo\.learning_rate=-1\.0 is invalid; must be > 0"),
        (["env.reward.p_shared=1.5"], r"env\.reward\.p_shared=1\.5 is invalid; must be in \[0, 1\]"),
        (["env.penetration=[0.3, 2]"], r"env\.penetration\[1\]=2\.0 is invalid"),
        (["experts=[glosa, nope]"], r"experts\[1\]='nope' is invalid; allowed"),
        (["ppo.n_steps=abc"], r"ppo\.n_steps='abc' is invalid; expected an integer"),
        (["gating=medium"], r"gating='medium' is invalid"),
        (
            ["experts=[glosa, sumo]", "policy.expert_prior=null", "gating=soft"],
            r"gating='soft' is invalid; must be hard with the 'sumo' expert",
        ),
        (["env.horizon=10"], r"env\.horizon=10\.0 is invalid; must exceed env\.warmup"),
        (["env.profile=salt-lake-city"], r"env\.profile='salt-lake-city' is invalid; give exactly one"),
        (["env.dataset=null"], r"env\.profile=None is invalid; give exactly one"),
        (["train.total_timesteps=5"], r"train\.total_timesteps was renamed train\.av_decisions"),
        (["train"], r"--set 'train' is invalid; use key\.path=value"),
        (["ppo.normalize_reward=maybe"], r"expected true or false"),
    ],
)
def test_bad_values_name_the_key_path(overrides: list[str], match: str) -> None:
    with pytest.raises(ConfigError, match=match) as err:
        load_config(CONFIGS / "mrmel.yaml", overrides)
    assert "\n" not in str(err.value)


def test_fixed_controller_refuses_experts_and_bad_files(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"experts=\['idm'\] is invalid; must be empty"):
        from_dict({"method": "idm", "controller": "idm", "experts": ["idm"]})
    with pytest.raises(ConfigError, match="does not exist"):
        load_config(tmp_path / "missing.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("method: [unclosed\n")
    with pytest.raises(ConfigError, match="is not valid YAML"):
        load_config(bad)


def test_round_trip() -> None:
    cfg = load_config(CONFIGS / "mrmel_soft.yaml")
    assert from_dict(cfg.to_dict()) == cfg


def test_packaged_configs_load_by_name_from_anywhere(tmp_path, monkeypatch):
    from mrmel_sb3.experiments.cli import main

    monkeypatch.chdir(tmp_path)  # outside the repository: no configs/ folder here
    assert load_config("mrmel").method == "mrmel" and load_config("sumo").controller == "sumo"
    with pytest.raises(ConfigError, match=r"'nosuch' does not exist; give a YAML file or a packaged config: \['glosa'"):
        load_config("nosuch")
    with pytest.raises(SystemExit) as exit_info:
        main(["--version"])
    assert exit_info.value.code == 0


def test_inheriting_configs_resolve_to_the_full_files() -> None:
    """Each packaged config, resolved through its ``base:`` chain, has the values of the full file it replaced."""
    full = json.loads(FULL_CONFIGS.read_text())
    assert set(full) <= set(packaged_config_names())
    for name, data in full.items():
        assert load_config(name).to_dict() == from_dict(data).to_dict(), name
    # The packaged files are short overrides, all rooted in base.yaml.
    for name in packaged_config_names():
        text = (PACKAGED_CONFIGS / f"{name}.yaml").read_text()
        assert yaml.safe_load(text)["base"] in ("base", "mrmel") and len(text.splitlines()) <= 25, name


def test_base_inheritance_merges_sections_and_replaces_lists(tmp_path: Path) -> None:
    (tmp_path / "parent.yaml").write_text("base: mrmel\nmethod: parent\nenv:\n  penetration: [1.0]\n")
    (tmp_path / "child.yaml").write_text("base: parent\nmethod: child\nenv:\n  reward:\n    w_stop: 1.0\n")
    child = load_config(tmp_path / "child.yaml", ["train.seed=3"])
    recipe = load_config("mrmel")
    assert child.method == "child" and child.env.penetration == [1.0] and child.train.seed == 3
    assert child.env.reward.w_stop == 1.0 and child.env.reward.w_emission == recipe.env.reward.w_emission
    assert child.ppo == recipe.ppo and child.experts == recipe.experts
    # A copy of a packaged config outside the package still finds its base among the packaged configs.
    copy = tmp_path / "copy.yaml"
    copy.write_text((CONFIGS / "mrtl.yaml").read_text())
    assert load_config(copy) == load_config("mrtl")
    assert "base" not in packaged_config_names()


@pytest.mark.parametrize(
    ("files", "match"),
    [
        (
            {"a": "base: b\nmethod: a\n", "b": "base: a\n"},
            r"base inheritance has a cycle: a\.yaml -> b\.yaml -> a\.yaml",
        ),
        ({"a": "base: a\nmethod: a\n"}, r"a cycle: a\.yaml -> a\.yaml"),
        ({"a": "base: nosuch\nmethod: a\n"}, r"base='nosuch' does not exist; give a YAML file beside it or a packaged"),
        ({"a": "base: [mrmel]\nmethod: a\n"}, r"base=\['mrmel'\] is invalid; expected the name of a config"),
        (
            {"a": "base: b\nmethod: a\n", "b": "base: mrmel\nppo:\n  learning_rat: 1\n"},
            r"ppo\.learning_rat is an unknown key",
        ),
        ({"a": "base: b\nmethod: a\n", "b": "- a list\n"}, r"b\.yaml' is invalid; expected a mapping at the top level"),
    ],
)
def test_bad_inheritance_is_one_line(tmp_path: Path, files: dict[str, str], match: str) -> None:
    for name, text in files.items():
        (tmp_path / f"{name}.yaml").write_text(text)
    with pytest.raises(ConfigError, match=match) as err:
        load_config(tmp_path / "a.yaml")
    assert "\n" not in str(err.value)
