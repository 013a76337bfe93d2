"""The eco-driving examples (``examples/train_*.py``, ``examples/evaluate_*.py``) run end to end on a tiny budget."""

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

#: example -> the experts it trains with (empty: a fixed controller, no training)
EXAMPLES = {
    "train_mrmel": ["glosa", "idm", "const_acc", "const_dec", "zero"],
    "train_mrmel_soft": ["glosa", "idm", "const_acc", "const_dec", "zero"],
    "train_mrtl": ["glosa"],
    "train_rrl_idm": ["idm"],
    "train_rrl_const_acc": ["const_acc"],
    "train_rrl_const_dec": ["const_dec"],
    "train_multitask": ["zero"],
    "evaluate_glosa": [],
    "evaluate_idm": [],
}
#: One held-out task, 100 s episodes, one simulation of 4 slots, rollouts of 32 steps, 256 AV decisions.
TINY = ["--seed", "0", "--horizon", "100", "--n-train", "2", "--n-test", "1"]
TINY_TRAIN = ["--timesteps", "256", "--n-sims", "1", "--slots", "4", "--n-steps", "32", "--no-progress"]


@pytest.mark.parametrize("name", list(EXAMPLES))
def test_example_runs(name: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    experts = EXAMPLES[name]
    module = importlib.import_module(name)
    argv = [*TINY, *TINY_TRAIN, "--out", str(tmp_path)] if experts else TINY
    result = module.main(argv)

    out = capsys.readouterr().out
    assert "emission benefit" in out and "throughput benefit" in out, out
    assert len(result.episodes) == 1
    base, ours = result.episodes[0]
    assert base.scenario == ours.scenario and base.seed == ours.seed == 0
    assert base.n_av_controlled == 0  # the baseline: everyone human
    assert math.isfinite(result.emission_benefit) and math.isfinite(result.throughput_benefit)
    if not experts:
        assert result.expert_shares == {}
        assert ours.n_av_controlled > 0
        return
    # the budget counts AV decisions: training stops at the end of the rollout that spends it
    trained = re.search(rf"trained {name.removeprefix('train_')} for (\d+) AV decisions \((\d+) slot-steps\)", out)
    assert trained, out
    decisions, slot_steps = int(trained.group(1)), int(trained.group(2))
    assert 256 <= decisions < 256 + 32 * 4 and slot_steps % (32 * 4) == 0 and decisions <= slot_steps
    assert (tmp_path / f"{name.removeprefix('train_')}.zip").is_file()
    assert list((tmp_path / "tb").rglob("events.out.tfevents.*"))
    assert list(result.expert_shares) == experts
    if ours.n_av_controlled:
        assert sum(result.expert_shares.values()) == pytest.approx(1.0)
        assert "expert shares:" in out


def test_help_shows_the_docstring(capsys: pytest.CaptureFixture[str]) -> None:
    module = importlib.import_module("train_mrmel")
    with pytest.raises(SystemExit) as exit_info:
        module.main(["--help"])
    assert exit_info.value.code == 0
    out = capsys.readouterr().out
    for flag in ("--timesteps", "--seed", "--horizon", "--out", "--paper"):
        assert flag in out
    assert "pool" in out
