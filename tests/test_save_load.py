"""PPO.save / PPO.load of MRMEL models: a fresh process gives identical deterministic actions."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch as th
from helpers_envs import EnvIndexAvailableExpert, PointMassEnv, RecordingExpert
from stable_baselines3 import A2C, PPO
from stable_baselines3.common.vec_env import DummyVecEnv

from mrmel_sb3 import ConstantExpert, MRMELActionSpace, MRMELPolicy, MRMELVecEnv, ZeroExpert

#: seconds a child process may take: a limit for a hung process on a loaded 2-core machine, not a speed check
SUBPROCESS_TIMEOUT = 600

LOAD_SCRIPT = textwrap.dedent(
    """
    import json, sys
    import numpy as np
    from stable_baselines3 import PPO

    out = {}
    for name in sys.argv[2:]:
        base = sys.argv[1] + "/" + name
        model = PPO.load(base + "_model.zip", device="cpu")
        data = np.load(base + "_obs.npz")
        obs = data["obs"] if list(data.files) == ["obs"] else {k: data[k] for k in data.files}
        actions, _ = model.predict(obs, deterministic=True)
        np.save(base + "_actions_fresh.npy", actions)
        space = model.action_space
        out[name] = {
            "policy": type(model.policy).__name__,
            "space": type(space).__name__,
            "names": list(space.expert_names),
            "gating": space.gating,
            "weights": [model.policy.residual_entropy_weight, model.policy.expert_entropy_weight],
            "mask_key": model.policy.expert_mask_key,
            "modules": sorted(sys.modules),
        }
    print(json.dumps(out))
    """
)


def make_env(kind: str) -> MRMELVecEnv:
    venv = DummyVecEnv([lambda: PointMassEnv(dim=1, max_steps=6) for _ in range(3)])
    venv.seed(0)
    experts: list[Any] = [RecordingExpert("p_ctrl"), ConstantExpert(0.7, name="c07"), ZeroExpert(name="zero")]
    if kind == "soft":
        return MRMELVecEnv(venv, experts, gating="soft")
    if kind == "masked":
        experts[1] = EnvIndexAvailableExpert("c07", 0.7, (0, 2))
        return MRMELVecEnv(venv, experts, append_expert_mask=True, residual_bounds=0.25)
    return MRMELVecEnv(venv, experts)


POLICY_KWARGS = {
    "hard": {"net_arch": [8]},
    "soft": {"net_arch": [8], "expert_entropy_weight": 0.0},
    "masked": {"net_arch": [8], "residual_entropy_weight": 0.5, "expert_entropy_weight": 2.0},
}


def trained(kind: str) -> tuple[PPO, MRMELVecEnv]:
    env = make_env(kind)
    model = PPO(
        MRMELPolicy,
        env,
        n_steps=8,
        batch_size=24,
        n_epochs=2,
        seed=0,
        device="cpu",
        policy_kwargs=POLICY_KWARGS[kind],
    )
    model.learn(48)
    return model, env


def fixed_obs(env: MRMELVecEnv, rng: np.random.Generator) -> Any:
    """A batch of fixed observations in the policy's format (what the wrapper would produce)."""
    raw = rng.uniform(-5.0, 5.0, size=(3, 2)).astype(np.float32)
    nominal, available = env.mixer.evaluate(raw)
    return env.mixer.augment(raw, nominal, available)


def test_fresh_process_gives_identical_deterministic_actions(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    kinds = ["hard", "soft", "masked"]
    for kind in kinds:
        model, env = trained(kind)
        obs = np.concatenate([np.asarray(fixed_obs(env, rng)) for _ in range(4)]) if kind == "hard" else None
        if obs is None:
            parts = [fixed_obs(env, rng) for _ in range(4)]
            obs = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
            np.savez(tmp_path / f"{kind}_obs.npz", **obs)
        else:
            np.savez(tmp_path / f"{kind}_obs.npz", obs=obs)
        actions, _ = model.predict(obs, deterministic=True)
        np.save(tmp_path / f"{kind}_actions.npy", actions)
        model.save(tmp_path / f"{kind}_model.zip")
    result = subprocess.run(
        [sys.executable, "-c", LOAD_SCRIPT, str(tmp_path), *kinds],
        capture_output=True,
        text=True,
        timeout=SUBPROCESS_TIMEOUT,
    )
    assert result.returncode == 0, result.stderr
    info = json.loads(result.stdout.strip().splitlines()[-1])
    for kind in kinds:
        expected = np.load(tmp_path / f"{kind}_actions.npy")
        fresh = np.load(tmp_path / f"{kind}_actions_fresh.npy")
        assert fresh.dtype == expected.dtype and fresh.shape == expected.shape == (12, 4)
        np.testing.assert_array_equal(fresh, expected)
        meta = info[kind]
        assert meta["policy"] == "MRMELPolicy" and meta["space"] == "MRMELActionSpace"
        assert meta["names"] == ["p_ctrl", "c07", "zero"]
        assert meta["gating"] == ("soft" if kind == "soft" else "hard")
        assert meta["weights"] == [
            POLICY_KWARGS[kind].get("residual_entropy_weight", 1.0),
            POLICY_KWARGS[kind].get("expert_entropy_weight", 1.0),
        ]
        assert meta["mask_key"] == ("expert_mask" if kind == "masked" else None)
        assert "helpers_envs" not in meta["modules"]  # loading needs no env code
    # The masked model never picks the unavailable expert, in the fresh process either.
    masked_obs = np.load(tmp_path / "masked_obs.npz")
    fresh = np.load(tmp_path / "masked_actions_fresh.npy")
    assert np.all(masked_obs["expert_mask"][np.arange(12), fresh[:, 1:].argmax(axis=1)] == 1.0)


@pytest.mark.parametrize("kind", ["hard", "soft"])
def test_training_continues_after_load(kind: str, tmp_path: Path) -> None:
    model, _ = trained(kind)
    model.save(tmp_path / "model.zip")
    env = make_env(kind)
    loaded = PPO.load(tmp_path / "model.zip", env=env, device="cpu")
    assert isinstance(loaded.policy, MRMELPolicy) and isinstance(loaded.action_space, MRMELActionSpace)
    assert loaded.action_space == env.action_space
    assert loaded.num_timesteps == 48
    for p, q in zip(model.policy.parameters(), loaded.policy.parameters()):
        assert th.equal(p, q)
    before = th.cat([p.detach().flatten().clone() for p in loaded.policy.parameters()])
    loaded.learn(48, reset_num_timesteps=False)
    assert loaded.num_timesteps == 96
    after = th.cat([p.detach().flatten() for p in loaded.policy.parameters()])
    assert th.all(th.isfinite(after)) and not th.equal(before, after)


def test_a2c_save_load_round_trip(tmp_path: Path) -> None:
    env = make_env("hard")
    model = A2C(MRMELPolicy, env, n_steps=4, seed=0, device="cpu", policy_kwargs={"net_arch": [8]})
    model.learn(24)
    obs = fixed_obs(env, np.random.default_rng(5))
    expected, _ = model.predict(obs, deterministic=True)
    model.save(tmp_path / "a2c.zip")
    loaded = A2C.load(tmp_path / "a2c.zip", device="cpu")
    np.testing.assert_array_equal(loaded.predict(obs, deterministic=True)[0], expected)


def test_policy_save_load_alone(tmp_path: Path) -> None:
    """``policy.save`` / ``MRMELPolicy.load`` rebuild the policy from its constructor parameters."""
    model, env = trained("masked")
    obs = fixed_obs(env, np.random.default_rng(6))
    expected, _ = model.predict(obs, deterministic=True)
    model.policy.save(str(tmp_path / "policy.pth"))
    policy = MRMELPolicy.load(str(tmp_path / "policy.pth"), device="cpu")
    assert (policy.residual_entropy_weight, policy.expert_entropy_weight) == (0.5, 2.0)
    assert policy.expert_mask_key == "expert_mask"
    np.testing.assert_array_equal(policy.predict(obs, deterministic=True)[0], expected)


def test_load_with_mismatched_experts_is_refused(tmp_path: Path) -> None:
    model, _ = trained("hard")
    model.save(tmp_path / "model.zip")
    venv = DummyVecEnv([lambda: PointMassEnv(dim=1) for _ in range(3)])
    other = MRMELVecEnv(venv, [ZeroExpert(name="zero"), ConstantExpert(0.7, name="c07")])  # K = 2
    with pytest.raises(ValueError, match="Action spaces do not match"):
        PPO.load(tmp_path / "model.zip", env=other, device="cpu")

    model.save(tmp_path / "model.zip")
    venv = DummyVecEnv([lambda: PointMassEnv(dim=1, max_steps=6) for _ in range(3)])
    reordered = MRMELVecEnv(venv, [ZeroExpert(name="zero"), ConstantExpert(0.7, name="c07"), RecordingExpert("p_ctrl")])
    with pytest.raises(ValueError, match="Action spaces do not match"):  # same K, other order: not equal
        PPO.load(tmp_path / "model.zip", env=reordered, device="cpu")
