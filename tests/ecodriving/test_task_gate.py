"""The task-level gate of a config: task features, costs, dispatch, and ``train`` / ``evaluate`` (real SUMO)."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest

from mrmel_sb3.context_gate import ContextGate
from mrmel_sb3.ecodriving.scenarios import ScenarioSet
from mrmel_sb3.ecodriving.task_features import TASK_FEATURES, task_features
from mrmel_sb3.experiments.cli import main
from mrmel_sb3.experiments.config import load_config
from mrmel_sb3.experiments.task_gate import COSTS_FILE, GATE_FILE, cost_matrix, model_tasks, training_contexts

ROOT = Path(__file__).resolve().parents[2]
CONFIG = ROOT / "configs" / "mrmel_taskgate.yaml"


@pytest.fixture(scope="module")
def tasks() -> ScenarioSet:
    return ScenarioSet.from_intersectionzoo("salt-lake-city")


def test_task_features_of_a_real_task(tasks: ScenarioSet) -> None:
    ctx = tasks[0]
    a = ctx.inflow_approaches[0]
    f = dict(zip(TASK_FEATURES, task_features(ctx, 0.3), strict=True))
    assert f["penetration"] == 0.3 and f["lanes"] == a.lanes and f["speed_limit"] == pytest.approx(a.speed_limit)
    assert f["cycle"] == pytest.approx(ctx.signal.cycle / 100) and 0 < f["green_share"] <= 1
    assert f["saturation"] == pytest.approx(min(a.demand / (1800 * f["green_share"]), 5.0))
    static = TASK_FEATURES[1 : 1 + (len(TASK_FEATURES) - 1) // 2]
    assert len(TASK_FEATURES) == 1 + 2 * len(static)
    for name in static:  # each static feature has its penetration interaction
        assert f[f"penetration*{name}"] == pytest.approx(0.3 * f[name])
    assert task_features(ctx.replace(penetration=1.0))[0] == 1.0  # default: the context's own penetration
    with pytest.raises(ValueError, match=r"penetration=1\.5 is invalid"):
        task_features(ctx, 1.5)


def _row(method: str, scenario: str, pen: float, seed: int, co2: float, thr: float) -> dict[str, str]:
    return {"method": method, "scenario": scenario, "penetration": str(pen), "seed": str(seed),
            "co2_per_vehicle": str(co2), "throughput": str(thr)}  # fmt: skip


def test_costs_apply_the_throughput_rule_and_skip_tasks_without_traffic() -> None:
    rows = [
        _row("idm", "a", 0.0, 0, 100.0, 50), _row("idm", "b", 0.0, 0, float("nan"), 0),
        _row("glosa", "a", 0.3, 0, 80.0, 50), _row("sumo", "a", 0.3, 0, 70.0, 49),  # sumo loses throughput
        _row("glosa", "b", 0.3, 0, 10.0, 5), _row("sumo", "b", 0.3, 0, 10.0, 5),  # the baseline has no CO2 here
    ]  # fmt: skip
    keys, costs = cost_matrix(rows, ["glosa", "sumo"])
    assert keys == [("a", 0.3)]
    assert costs.tolist() == [[80.0, 100.0]]  # sumo's 70 g count as the baseline's 100 g


def _gate_by_penetration(tasks: ScenarioSet) -> ContextGate:
    """A gate fit to pick glosa at 30 % and sumo at 100 %."""
    ctxs = list(tasks)[:20]
    x = np.stack([task_features(c, p) for c in ctxs for p in (0.3, 1.0)])
    costs = np.array([[0.0, 10.0] if p == 0.3 else [10.0, 0.0] for _ in ctxs for p in (0.3, 1.0)])
    return ContextGate(["glosa", "sumo"], TASK_FEATURES, l2=1e-3).fit(x, costs)


def test_training_contexts_all_or_the_gates_own_pairs(tasks: ScenarioSet) -> None:
    gate = _gate_by_penetration(tasks)
    train = ScenarioSet(list(tasks)[40:45], name="part")
    every = training_contexts(load_config(CONFIG), gate, train)
    assert [(c.name, c.penetration) for c in every] == [(c.name, p) for c in train for p in (0.3, 1.0)]
    assert [c.name for c in training_contexts(load_config(CONFIG), None, train)] == [c.name for c in every]
    own = training_contexts(load_config(CONFIG, ["task_gate.train_on=own"]), gate, train)
    assert own.name == "part" and [(c.name, c.penetration) for c in own] == [(c.name, 0.3) for c in train]
    # a gate that gives the policy's expert nothing cannot train it
    cfg = load_config(CONFIG, ["task_gate.train_on=own", "task_gate.experts=[sumo, glosa]"])
    never = ContextGate(["sumo", "glosa"], TASK_FEATURES, l2=1e-3).fit(
        np.stack([task_features(c, p) for c in train for p in (0.3, 1.0)]), np.tile([0.0, 10.0], (10, 1))
    )
    with pytest.raises(ValueError, match=r"gives none of the 10 training .* to 'glosa'; use train_on 'all'"):
        training_contexts(cfg, never, train)
    with pytest.raises(ValueError, match=r"task_gate\.train_on.*'some'.*allowed: \['all', 'own'\]"):
        load_config(CONFIG, ["task_gate.train_on=some"])


def test_model_tasks_dispatch_by_the_gate(tasks: ScenarioSet, tmp_path: Path) -> None:
    cfg = load_config(CONFIG)
    _gate_by_penetration(tasks).save(tmp_path / GATE_FILE)
    common = dict(city="salt-lake-city", seeds=[0, 1], horizon=100.0, warmup=25.0, model_seed=4, residual_scale=0.5)
    out = model_tasks(cfg, list(tasks)[30:33], "m.zip", tmp_path, [0.3, 1.0], **common)
    assert len(out) == 3 * 2 * 2
    for t in out:
        assert t.method == "mrmel_taskgate" and t.model_seed == 4 and t.scenario_index in (0, 1, 2)
        if t.penetration == 0.3:  # the trained policy, with its residual
            assert (t.controller, t.experts, t.model_path, t.residual_scale) == ("model", ("glosa",), "m.zip", 0.5)
        else:  # SUMO's driver alone: no residual to scale
            assert (t.controller, t.experts, t.residual_scale) == ("expert", ("sumo",), 1.0)
    # the scenario order of the set, as without a gate
    assert [t.context["name"] for t in out[::4]] == [c.name for c in list(tasks)[30:33]]
    # a checkpoint's model uses its run's gate
    step = tmp_path / "checkpoints" / "step_1"
    step.mkdir(parents=True)
    assert len(model_tasks(cfg, list(tasks)[:1], str(step / "model.zip"), step, [1.0], **common)) == 2
    # without a gate file the run is not complete: one clear error
    with pytest.raises(ValueError, match=r"task_gate\.pt' is missing; train the run first"):
        model_tasks(cfg, list(tasks)[:1], "m.zip", tmp_path / "nothing", [1.0], **common)
    # a gate over other experts than the config's is refused
    other = load_config(CONFIG, ["task_gate.experts=[glosa, idm_av]"])
    with pytest.raises(ValueError, match=r"chooses among \['glosa', 'sumo'\]"):
        model_tasks(other, list(tasks)[:1], "m.zip", tmp_path, [1.0], **common)


TINY = [
    "env.horizon=100", "env.n_train_scenarios=3", "env.n_test_scenarios=2", "env.penetration=[0.3, 1.0]",
    "env.n_sims=1", "env.slots_per_sim=4", "ppo.n_steps=32", "ppo.batch_size=64", "ppo.n_epochs=2",
    "policy.net_arch=[16,16]", "train.av_decisions=256", "train.checkpoint_freq=128", "train.eval_freq=256",
    "task_gate.fit_tasks=3",
]  # fmt: skip


def _sets(items: list[str]) -> list[str]:
    return [a for item in items for a in ("--set", item)]


def test_train_fits_the_gate_once_and_evaluate_follows_it(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("MRMEL_SB3_CACHE", str(tmp_path / "cache"))  # the measured episodes' cache, fresh
    assert main(["train", str(CONFIG), "--out", str(tmp_path / "s0"), *_sets(TINY), "--no-progress"]) == 0
    first = capsys.readouterr().out
    assert "task gate: 2 experts and the baseline on 3 train tasks (15 episodes)" in first
    run = tmp_path / "s0"
    with (run / COSTS_FILE).open() as fh:
        costs = list(csv.DictReader(fh))
    assert costs and {r["chosen"] for r in costs} <= {"glosa", "sumo"}
    assert all(float(r["cost_glosa"]) > 0 and float(r["cost_sumo"]) > 0 for r in costs)
    # another training seed of the config reuses the measured episodes (cached), and fits its own gate
    assert main(["train", str(CONFIG), "--out", str(tmp_path / "s1"), *_sets([*TINY, "train.seed=1"]),
                 "--no-progress"]) == 0  # fmt: skip
    assert "episodes)" not in capsys.readouterr().out and (tmp_path / "s1" / GATE_FILE).is_file()
    # evaluate: each (task, penetration) driven as the saved gate decides
    out = tmp_path / "eval.csv"
    assert main(["evaluate", str(run), "--n-scenarios", "2", "--seeds", "0", "--out", str(out)]) == 0
    with out.open() as fh:
        rows = list(csv.DictReader(fh))
    gate = ContextGate.load(run / GATE_FILE)
    contexts = {c.name: c for c in ScenarioSet.from_intersectionzoo("salt-lake-city")}
    assert len(rows) == 4
    for r in rows:
        features = task_features(contexts[r["scenario"]], float(r["penetration"]))[None]
        chosen = gate.expert_names[int(gate.choose(features)[0])]
        assert r["method"] == "mrmel_taskgate" and r["expert_shares"].startswith(f"{chosen}=")
    with (run / "eval_curve.csv").open() as fh:  # the curve during training is the gated method's
        assert len(list(csv.DictReader(fh))) == 2
