"""The eco-driving examples (``examples/train_*.py``) run end to end with real SUMO on a few hundred AV decisions."""

from __future__ import annotations

import atexit
import importlib
import math
import os
import re
import shutil
import sys
import tempfile
from pathlib import Path

import pytest

pytest.importorskip("libsumo")

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT / "examples") not in sys.path:  # a script folder, not a package
    sys.path.insert(0, str(ROOT / "examples"))

# Scenario builds go to a temporary cache for the test run, never ~/.cache. Set at import (collection), so
# that the forkserver the simulations' worker processes fork from, started later, inherits it.
if "MRMEL_SB3_CACHE" not in os.environ:
    _CACHE = tempfile.mkdtemp(prefix="mrmel-sb3-test-cache-")
    atexit.register(shutil.rmtree, _CACHE, ignore_errors=True)
    os.environ["MRMEL_SB3_CACHE"] = _CACHE

#: example -> (run name, the evaluations it returns, the experts of the trained pool; ``None``: plain PPO)
EXAMPLES: dict[str, tuple[str, list[str], list[str] | None]] = {
    "train_mrmel": ("mrmel", ["mrmel"], ["glosa", "idm", "const_acc", "const_dec", "zero", "cruise"]),
    "train_mrtl": ("mrtl", ["glosa", "mrtl"], ["glosa"]),
    "train_rrl_idm": ("rrl_idm", ["rrl_idm x0 (IDM alone)", "rrl_idm x1"], ["idm"]),
    "train_multitask": ("multitask", ["multitask"], None),
}
#: One held-out task, 100 s episodes, one simulation of 4 slots, rollouts of 32 steps, 256 AV decisions.
TINY = ["--seed", "0", "--horizon", "100", "--n-train", "2", "--n-test", "1"]
TINY_TRAIN = ["--total-timesteps", "256", "--n-sims", "1", "--slots", "4", "--n-steps", "32", "--no-progress"]
#: Flags of one example only, kept small.
EXTRA = {"train_rrl_idm": ["--residual-scales", "0", "1"]}


@pytest.mark.parametrize("name", list(EXAMPLES))
def test_example_runs(name: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    run, evaluated, experts = EXAMPLES[name]
    module = importlib.import_module(name)
    results = module.main([*TINY, *TINY_TRAIN, *EXTRA.get(name, []), "--out", str(tmp_path)])

    out = capsys.readouterr().out
    assert "emission benefit" in out and "throughput benefit" in out, out
    assert list(results) == evaluated
    for result in results.values():
        assert len(result.episodes) == 1
        base, ours = result.episodes[0]
        assert base.scenario == ours.scenario and base.seed == ours.seed == 0
        assert base.n_av_controlled == 0  # the baseline: everyone human
        assert ours.n_av_controlled > 0
        assert math.isfinite(result.emission_benefit) and math.isfinite(result.throughput_benefit)
    # the budget counts AV decisions: training stops at the end of the rollout that spends it
    trained = re.search(rf"trained {run} for (\d+) AV decisions \((\d+) slot-steps\)", out)
    assert trained, out
    decisions, slot_steps = int(trained.group(1)), int(trained.group(2))
    assert 256 <= decisions < 256 + 32 * 4 and slot_steps % (32 * 4) == 0 and decisions <= slot_steps
    assert (tmp_path / f"{run}.zip").is_file()
    assert list((tmp_path / "tb").rglob("events.out.tfevents.*"))
    if experts is None:
        assert all(r.expert_shares == {} for r in results.values())
    if name == "train_mrmel":
        shares = results[run].expert_shares
        assert list(shares) == experts
        assert sum(shares.values()) == pytest.approx(1.0)
        assert "expert shares in the last training rollout: glosa" in out
        assert (tmp_path / "expert_usage.png").stat().st_size > 0
    if name == "train_rrl_idm":
        # scale 0 is the IDM expert alone: the same episode whatever the residual learned
        idm = results["rrl_idm x0 (IDM alone)"].episodes[0][1]
        assert idm.n_av_controlled == results["rrl_idm x1"].episodes[0][1].n_av_controlled


def test_mrmel_soft_gating_and_paper_pool(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    module = importlib.import_module("train_mrmel")
    results = module.main([*TINY, *TINY_TRAIN, "--gating", "soft", "--paper-pool", "--out", str(tmp_path)])
    assert list(results) == ["mrmel_soft"]
    assert list(results["mrmel_soft"].expert_shares) == ["glosa", "idm", "const_acc", "const_dec", "zero"]
    assert (tmp_path / "mrmel_soft.zip").is_file()


def test_pendulum_experts_example(capsys: pytest.CaptureFixture[str]) -> None:
    module = importlib.import_module("pendulum_experts")
    returns = module.main(n_episodes=1)
    assert set(returns) == {"energy_swingup", "pd_balance", "zero", "const_push", "hand_switch"}
    assert all(math.isfinite(r) for r in returns.values())


@pytest.mark.parametrize("name", list(EXAMPLES))
def test_help_shows_the_docstring(name: str, capsys: pytest.CaptureFixture[str]) -> None:
    module = importlib.import_module(name)
    with pytest.raises(SystemExit) as exit_info:
        module.main(["--help"])
    assert exit_info.value.code == 0
    out = capsys.readouterr().out
    for flag in ("--total-timesteps", "--seed", "--horizon", "--out", "--paper"):
        assert flag in out
    assert "This example" in out  # the docstring says what the example shows


@pytest.mark.slow
def test_pettingzoo_example_runs(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """RLlib's PPO trains one iteration on the PettingZoo env (the ``pettingzoo`` and ``rllib`` extras)."""
    pytest.importorskip("pettingzoo")
    pytest.importorskip("ray.rllib")
    module = importlib.import_module("pettingzoo_ecodriving")
    argv = ["--iterations", "1", "--train-batch", "128", "--epochs", "1", "--horizon", "130", "--max-agents", "6"]
    result = module.main(argv)

    out = capsys.readouterr().out
    assert "trained RLlib PPO on the PettingZoo env for 1 iterations" in out, out
    runners = result["env_runners"]
    assert runners["num_env_steps_sampled_lifetime"] >= 128
    assert sum(runners["num_agent_steps_sampled_lifetime"].values()) > 0  # the AVs acted
