"""The core plugin imports and trains without SUMO (``sumo``, ``libsumo``, ``traci``, ``sumolib`` blocked)."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import pytest

#: seconds a child process may take: a limit for a hung process on a loaded 2-core machine, not a speed check
SUBPROCESS_TIMEOUT = 600

SCRIPT = textwrap.dedent(
    """
    import sys

    BLOCKED = ("sumo", "libsumo", "traci", "sumolib")

    class BlockSumo:
        def find_spec(self, name, path=None, target=None):
            if name.split(".")[0] in BLOCKED:
                raise ImportError(f"blocked for the test: {name}")
            return None

    sys.meta_path.insert(0, BlockSumo())
    for name in list(sys.modules):
        if name.split(".")[0] in BLOCKED:
            del sys.modules[name]
    try:
        import traci  # noqa: F401
    except ImportError:
        pass
    else:
        raise SystemExit("the blocker does not work")

    import gymnasium as gym
    import numpy as np
    from gymnasium import spaces
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import DummyVecEnv

    import mrmel_sb3
    from mrmel_sb3 import ConstantExpert, ExpertUsageCallback, MRMELPolicy, MRMELVecEnv, ZeroExpert

    class Line(gym.Env):
        observation_space = spaces.Box(-5.0, 5.0, (2,), np.float32)
        action_space = spaces.Box(-1.0, 1.0, (1,), np.float32)

        def reset(self, *, seed=None, options=None):
            super().reset(seed=seed)
            self.x = 0.0
            return np.array([self.x, 1.0], np.float32), {}

        def step(self, action):
            self.x = float(np.clip(self.x + float(action[0]), -5, 5))
            return np.array([self.x, 1.0], np.float32), -abs(self.x - 1.0), False, False, {}

    env = MRMELVecEnv(DummyVecEnv([Line, Line]), [ConstantExpert(0.1, name="acc"), ZeroExpert()])
    model = PPO(MRMELPolicy, env, n_steps=8, batch_size=16, n_epochs=1, device="cpu", policy_kwargs={"net_arch": [8]})
    model.learn(16, callback=ExpertUsageCallback())
    assert model.num_timesteps == 16
    # Experts by name: the generic built-ins need no eco-driving module.
    named = MRMELVecEnv(DummyVecEnv([Line]), ["zero", {"name": "const_acc", "value": 0.2}, "const_dec"])
    assert named.expert_names == ("zero", "const_acc", "const_dec")
    assert not [n for n in sys.modules if n.startswith("mrmel_sb3.ecodriving")]
    loaded = sorted(n for n in sys.modules if n.split(".")[0] in BLOCKED)
    assert not loaded, loaded
    print("OK", mrmel_sb3.__version__, sorted(n for n in sys.modules if n.startswith("mrmel_sb3")))
    """
)


def test_core_plugin_imports_and_trains_without_sumo() -> None:
    env = {k: v for k, v in os.environ.items() if k != "SUMO_HOME"}
    result = subprocess.run(
        [sys.executable, "-c", SCRIPT], capture_output=True, text=True, timeout=SUBPROCESS_TIMEOUT, env=env
    )
    assert result.returncode == 0, result.stderr[-3000:]
    last = result.stdout.strip().splitlines()[-1]
    assert last.startswith("OK ")
    assert "'mrmel_sb3.policies'" in last and "'mrmel_sb3.vec_env'" in last


def test_every_public_name_resolves() -> None:
    import mrmel_sb3

    for name in mrmel_sb3.__all__:
        assert getattr(mrmel_sb3, name) is not None
    with pytest.raises(AttributeError, match="no attribute 'Nope'"):
        mrmel_sb3.Nope  # noqa: B018
