"""rl-zoo3 trains and replays MRMEL from the shipped hyperparameter file alone (no factory module)."""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
CONF = ROOT / "configs" / "rl_zoo3" / "mrmel_pendulum.yml"

pytestmark = pytest.mark.skipif(
    importlib.util.find_spec("rl_zoo3") is None, reason="rl_zoo3 is not importable (pip install -e '.[tests]')"
)


def zoo(module: str, *args: str, cwd: Path) -> str:
    # PYTHONPATH first: the subprocess must import this checkout's mrmel_sb3.
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            module,
            "--algo",
            "ppo",
            "--env",
            "Pendulum-v1",
            "--device",
            "cpu",
            "--num-threads",
            "1",
            *args,
        ],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-3000:]
    return result.stdout


@pytest.mark.slow
def test_rl_zoo3_trains_and_enjoys_mrmel_from_the_yaml(tmp_path: Path) -> None:
    from stable_baselines3 import PPO

    from mrmel_sb3 import MRMELPolicy

    # A few thousand steps: 2 rollouts of 4 envs × 256 steps (the file's n_steps is 1024).
    out = zoo(
        "rl_zoo3.train",
        "-conf",
        str(CONF),
        "-n",
        "2048",
        "--hyperparams",
        "n_steps:256",
        "n_epochs:1",
        "--eval-freq",
        "-1",
        "--seed",
        "0",
        "-f",
        "logs",
        cwd=tmp_path,
    )
    assert "expert_share/pd_balance" in out  # ExpertUsageCallback, named in the file, logged
    assert "expert_entropy" in out and "residual_entropy" in out

    model = PPO.load(tmp_path / "logs" / "ppo" / "Pendulum-v1_1" / "Pendulum-v1.zip", device="cpu")
    assert isinstance(model.policy, MRMELPolicy)
    assert model.action_space.expert_names == ("energy_swingup", "pd_balance", "zero", "const_push")
    assert model.num_timesteps == 2048

    # rl-zoo3 rebuilds the same wrapper from the saved config to replay the agent.
    out = zoo(
        "rl_zoo3.enjoy", "-f", "logs", "--exp-id", "1", "-n", "200", "--no-render", "--deterministic", cwd=tmp_path
    )
    assert "Episode Reward" in out


def test_zoo_default_pendulum_hyperparameters_use_sde_which_mrmel_refuses() -> None:
    # Why the shipped file leaves gSDE out (documented in it and in the README).
    import yaml

    zoo_file = Path(importlib.util.find_spec("rl_zoo3").origin).parent / "hyperparams" / "ppo.yml"  # type: ignore[arg-type,union-attr]
    assert yaml.safe_load(zoo_file.read_text())["Pendulum-v1"].get("use_sde") is True
    ours = yaml.safe_load(CONF.read_text())["Pendulum-v1"]
    assert "use_sde" not in ours and "sde_sample_freq" not in ours
    assert ours["policy"] == "mrmel_sb3.MRMELPolicy"
