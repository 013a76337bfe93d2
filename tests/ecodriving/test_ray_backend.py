"""Simulations as Ray actors (``backend="ray"``), on a Ray instance bound to 127.0.0.1.

The same seeds give bit-identical observations, rewards, dones and episode metrics as the local worker
processes, across sim-episode restarts; a killed actor is a fault like a killed worker (logged, restarted
on the next scenario in a new actor); ``mrmel-sb3 train --backend ray`` trains through it.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("libsumo")
ray = pytest.importorskip("ray")

from mrmel_sb3.ecodriving.ray_backend import check_ray_address  # noqa: E402
from mrmel_sb3.ecodriving.vec_env import EcoDrivingVecEnv  # noqa: E402

FAST = {"horizon": 60.0, "warmup": 20.0}  # 80 control steps per sim episode


@pytest.fixture(scope="module")
def ray_instance():
    """One local Ray instance for the module (starting one costs seconds)."""
    if ray.is_initialized():  # pragma: no cover - another module left Ray running
        ray.shutdown()
    ray.init(include_dashboard=False, num_cpus=2, log_to_driver=False, _node_ip_address="127.0.0.1")
    yield
    ray.shutdown()


def _scenarios(tiny_context_factory) -> list:
    return [tiny_context_factory("a", penetration=1.0), tiny_context_factory("b", penetration=0.5)]


def _rollout(env: EcoDrivingVecEnv, n: int, kill_at: int | None = None) -> list:
    rng = np.random.default_rng(0)
    out = [env.reset()]
    for t in range(n):
        if t == kill_at:
            env.inject_fault(1, "kill")
        obs, rewards, dones, infos = env.step(rng.uniform(-2, 2, (env.num_envs, 1)))
        terminal = [i.get("terminal_observation") for i in infos]
        out.append((obs, rewards, dones, terminal, [sorted(i) for i in infos]))
    return out


def test_ray_actors_are_bit_identical_to_local_workers(ray_instance, tiny_context_factory, scenario_cache):
    scenarios = _scenarios(tiny_context_factory)
    runs = {}
    for backend in ("local", "ray"):
        env = EcoDrivingVecEnv(
            scenarios, n_sims=2, slots_per_sim=6, seed=5, cache_dir=scenario_cache, backend=backend, **FAST
        )
        try:
            runs[backend] = (_rollout(env, 200), list(env.episode_metrics))  # 2 sim episodes and a half
            assert env.backend == backend
        finally:
            env.close()
    (local, local_metrics), (remote, remote_metrics) = runs["local"], runs["ray"]
    np.testing.assert_array_equal(local[0], remote[0])
    for a, b in zip(local[1:], remote[1:], strict=True):
        for x, y in zip(a[:3], b[:3]):
            np.testing.assert_array_equal(x, y)
        for x, y in zip(a[3], b[3]):  # every slot's terminal observation, empty slots' zeros included
            assert (x is None) == (y is None)
            if x is not None:
                np.testing.assert_array_equal(x, y)
        assert a[4] == b[4]  # the same info keys per slot
    assert len(local_metrics) == len(remote_metrics) >= 4
    assert local_metrics == remote_metrics
    assert sum(int(step[1].astype(bool).sum()) for step in local[1:]) > 0  # AVs drove (rewards were given)


def test_killed_actor_is_a_fault_and_restarts(ray_instance, tiny_context_factory, scenario_cache):
    env = EcoDrivingVecEnv(
        _scenarios(tiny_context_factory),
        n_sims=2,
        slots_per_sim=6,
        seed=5,
        cache_dir=scenario_cache,
        backend="ray",
        **FAST,
    )
    try:
        assert env.start_method is None  # Ray actors have no multiprocessing start method
        env.reset()
        old_pid = env.worker_pids[1]
        _rollout(env, 5)
        env.inject_fault(1, "kill")
        _, _, dones, infos = env.step(np.zeros((env.num_envs, 1)))
        s = env.slots_per_sim
        assert len(env.fault_log) == 1 and env.fault_log[0]["sim"] == 1
        assert "Ray actor died" in env.fault_log[0]["error"]
        assert dones[s:].all() and all("mrmel_fault" in i for i in infos[s:])
        assert not any("mrmel_fault" in i for i in infos[:s])  # simulation 0 went on
        assert env.worker_pids[1] != old_pid  # a new actor
        for _ in range(100):  # the new actor serves steps and finishes episodes
            env.step(np.zeros((env.num_envs, 1)))
        assert len(env.fault_log) == 1
        assert any(m is not None for m in env.metrics())
    finally:
        env.close()


def test_a_scenario_whose_actor_keeps_dying_is_excluded(ray_instance, tiny_context_factory, scenario_cache):
    env = EcoDrivingVecEnv(
        _scenarios(tiny_context_factory),
        n_sims=1,
        slots_per_sim=4,
        seed=5,
        cache_dir=scenario_cache,
        backend="ray",
        max_scenario_failures=2,
        **FAST,
    )
    try:
        env.reset()
        with pytest.warns(RuntimeWarning, match="excluded from sampling"):
            for _ in range(8):  # each kill blames the scenario running; two in a row exclude it
                env.inject_fault(0, "kill")
                env.step(np.zeros((env.num_envs, 1)))
                if env.excluded_scenarios:
                    break
        ((_, excluded),) = env.excluded_scenarios.items()
        assert excluded["failures"] == 2 and env.fault_log[-1].get("excluded")
        left = ({"a", "b"} - {excluded["scenario"]}).pop()
        for _ in range(100):  # the other scenario only, from a healthy actor
            env.step(np.zeros((env.num_envs, 1)))
        assert env.get_attr("scenario_name") == [left] * env.num_envs
    finally:
        env.close()


def test_bad_backend_is_refused(tiny_context_factory) -> None:
    with pytest.raises(ValueError, match=r"backend='cluster' is invalid; allowed: \['local', 'ray'\]"):
        EcoDrivingVecEnv(_scenarios(tiny_context_factory), backend="cluster")
    with pytest.raises(ValueError, match="start_method='spawn' is for local workers"):
        EcoDrivingVecEnv(_scenarios(tiny_context_factory), backend="ray", start_method="spawn")


def test_train_cli_with_the_ray_backend(tmp_path: Path) -> None:
    from mrmel_sb3.experiments.cli import main

    if ray.is_initialized():  # pragma: no cover - the CLI starts (and stops) its own local instance
        ray.shutdown()
    out = tmp_path / "run"
    tiny = [
        "env.horizon=100",
        "env.n_train_scenarios=2",
        "env.n_test_scenarios=2",
        "env.penetration=[1.0]",
        "env.n_sims=2",
        "env.slots_per_sim=4",
        "ppo.n_steps=32",
        "ppo.batch_size=64",
        "ppo.n_epochs=1",
        "policy.net_arch=[16,16]",
        "train.av_decisions=200",
        "train.checkpoint_freq=200",
        "train.eval_freq=0",
    ]
    args = ["train", "mrmel", "--out", str(out), "--backend", "ray", "--no-progress"]
    assert main([*args, *[x for item in tiny for x in ("--set", item)]]) == 0
    done = json.loads((out / "done.json").read_text())
    assert done["av_decisions"] >= 200
    assert "backend: ray" in (out / "config.yaml").read_text()
    assert not ray.is_initialized()  # the env shut down the instance it started
    # after losing the learner's node: resume from the last checkpoint, through new actors
    more = [*tiny[:-3], "train.av_decisions=400", "train.checkpoint_freq=200", "train.eval_freq=0"]
    assert main([*args, "--resume", *[x for item in more for x in ("--set", item)]]) == 0
    assert json.loads((out / "done.json").read_text())["av_decisions"] >= 400


def _closed_port() -> int:
    """A local port nothing listens on (bound, then released)."""
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def test_unreachable_ray_address_fails_at_once(tmp_path: Path) -> None:
    """A wrong --ray-address ends in one line naming it, not in minutes of Ray's GCS retries."""
    address = f"127.0.0.1:{_closed_port()}"
    cmd = [sys.executable, "-m", "mrmel_sb3", "train", "quickstart", "--backend", "ray", "--ray-address", address,
           "--out", str(tmp_path / "run"), "--no-progress", "--set", "env.n_train_scenarios=2"]  # fmt: skip
    env = {**os.environ, "RAY_ADDRESS": ""}  # Ray prefers RAY_ADDRESS to the address it is given
    # generous: the command builds its scenarios before connecting; Ray's own retries last minutes
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=150, env=env)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert lines == [f"mrmel-sb3: error: cannot reach a Ray cluster at {address} (connection refused): "
                     "start one with `ray start --head` or fix --ray-address"], proc.stderr  # fmt: skip
    assert "Failed to connect to GCS" not in proc.stderr
    assert not (tmp_path / "run" / "done.json").exists()


def test_ray_address_without_port_is_refused() -> None:
    with pytest.raises(RuntimeError, match="Ray address 'head-node' has no port"):
        check_ray_address("head-node")
    with pytest.raises(RuntimeError, match=r"at ray://127\.0\.0\.1:\d+ \(connection refused\)"):
        check_ray_address(f"ray://127.0.0.1:{_closed_port()}")
