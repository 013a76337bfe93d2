"""A real ``mrmel-sb3 train`` killed with SIGKILL resumes from its last checkpoint, losing at most one interval.

The run is started as its own process group (``start_new_session=True``), so ``os.killpg`` also kills
the SUMO worker processes and the forkserver they were forked from; nothing gets a chance to clean up.
The kill comes as soon as the first checkpoint that follows a PPO update is complete (so the Adam
state in it is non-empty). ``mrmel-sb3 train --resume`` in a new process must then:

- resume at the newest complete checkpoint (the ``resuming ... at N timesteps`` line = the folder's N);
- lose at most one checkpoint interval of the steps done before the kill (progress from the checkpoints
  and the TensorBoard events, whose step is ``num_timesteps`` at every rollout);
- reach the budget (the final model's ``num_timesteps``);
- continue the VecNormalize statistics of the checkpoint (their sample count grows by exactly the steps
  run after the resume; fresh statistics would have lost the checkpoint's count);
- restore the optimiser (the checkpoint's Adam state is non-empty and ``PPO.load`` gives exactly it);
- carry the env's sampler state in ``env_state.pkl`` (once ``EcoDrivingVecEnv.get_state`` exists).

Budget: one run of 2 simulations × 8 slots, rollouts of 16 × 16 = 256 steps, checkpoints every 400,
2000 steps in all; about 30-40 s on a loaded 2-core machine.
"""

from __future__ import annotations

import io
import os
import pickle
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch as th

pytest.importorskip("libsumo")

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "configs" / "mrmel.yaml"

N_SIMS, SLOTS, N_STEPS = 2, 8, 16
ROLLOUT = N_SIMS * SLOTS * N_STEPS  # 256 timesteps per PPO rollout
INTERVAL = 400  # checkpoint interval (a multiple of the 16 steps per env step)
# The first run's budget is out of reach, so it is always killed mid-run however fast the machine is; the
# resumed run extends from the newest checkpoint by two rollouts (only the budget may change on resume).
FIRST_BUDGET = 10_000_000
TINY = [
    "env.horizon=120",
    "env.n_train_scenarios=4",
    "env.n_test_scenarios=2",
    f"env.n_sims={N_SIMS}",
    f"env.slots_per_sim={SLOTS}",
    f"ppo.n_steps={N_STEPS}",
    "ppo.batch_size=64",
    "ppo.n_epochs=2",
    "policy.net_arch=[32,32]",
    f"train.checkpoint_freq={INTERVAL}",
    "train.eval_freq=0",
]
START_TIMEOUT = 60.0  # s until the first checkpoint must exist


def _command(out: Path, resume: bool, budget: int) -> list[str]:
    cmd = [sys.executable, "-m", "mrmel_sb3.cli", "train", str(CONFIG), "--out", str(out), "--no-progress"]
    for item in [*TINY, f"train.av_decisions={budget}"]:
        cmd += ["--set", item]
    return [*cmd, "--resume"] if resume else cmd


def _env(cache: Path) -> dict[str, str]:
    env = dict(os.environ)
    env["MRMEL_SB3_CACHE"] = str(cache)  # scenario builds stay in the test's temporary folder
    env.setdefault("OMP_NUM_THREADS", "1")
    return env


def _step_of(checkpoint: Path) -> int:
    match = re.fullmatch(r"step_(\d+)", checkpoint.name)
    assert match, checkpoint
    return int(match.group(1))


def _latest(run: Path) -> Path | None:
    pointer = run / "checkpoints" / "latest"
    if not pointer.is_file():
        return None
    return run / "checkpoints" / pointer.read_text().strip()


def _group_alive(pgid: int) -> bool:
    try:
        os.killpg(pgid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # pragma: no cover - a reused id of someone else's group
        return False
    return True


def _tensorboard_max_step(tb: Path) -> int:
    """Largest ``num_timesteps`` SB3 logged to TensorBoard (it dumps at every rollout), 0 without events."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    best = 0
    for events in tb.rglob("events.out.tfevents.*"):
        acc = EventAccumulator(str(events.parent), size_guidance={"scalars": 0})
        acc.Reload()
        for tag in acc.Tags().get("scalars", []):
            best = max([best, *(e.step for e in acc.Scalars(tag))])
    return best


def _ret_count(path: Path) -> float:
    with path.open("rb") as fh:
        vecnorm = pickle.load(fh)
    return float(vecnorm.__dict__["ret_rms"].count)


def _obs_count(path: Path) -> float | None:
    with path.open("rb") as fh:
        vecnorm = pickle.load(fh)
    rms = vecnorm.__dict__.get("obs_rms")
    if rms is None:
        return None
    return float(rms.count if not isinstance(rms, dict) else next(iter(rms.values())).count)


def _optimizer_state(model_zip: Path) -> dict:
    with zipfile.ZipFile(model_zip) as archive:
        data = archive.read("policy.optimizer.pth")
    return th.load(io.BytesIO(data), map_location="cpu", weights_only=False)


@pytest.fixture(scope="module")
def interrupted(tmp_path_factory: pytest.TempPathFactory) -> dict:
    """Train, SIGKILL the process group after the first post-update checkpoint, resume; return what happened."""
    base = tmp_path_factory.mktemp("interruption")
    run, cache = base / "run", Path(tempfile.mkdtemp(prefix="mrmel-sb3-interrupt-cache-"))
    try:
        log = (base / "first.log").open("w")
        proc = subprocess.Popen(_command(run, resume=False, budget=FIRST_BUDGET), stdout=log, stderr=subprocess.STDOUT,
                                env=_env(cache), start_new_session=True)  # fmt: skip
        pgid = proc.pid  # a new session's leader: its group id is its pid
        deadline = time.monotonic() + START_TIMEOUT
        try:
            while True:
                latest = _latest(run)
                if latest is not None and _step_of(latest) > ROLLOUT:  # at least one PPO update in it
                    break
                if proc.poll() is not None:
                    pytest.fail(f"training ended (status {proc.returncode}) before a checkpoint:\n"
                                f"{(base / 'first.log').read_text()}")  # fmt: skip
                if time.monotonic() > deadline:
                    pytest.fail(f"no checkpoint after {START_TIMEOUT:.0f} s:\n{(base / 'first.log').read_text()}")
                time.sleep(0.05)
            time.sleep(0.5)  # let training run on past the checkpoint: the kill lands between two of them
        finally:
            if proc.poll() is None:
                os.killpg(pgid, signal.SIGKILL)
            proc.wait(timeout=30)
            log.close()
        status = proc.returncode
        for _ in range(200):  # the workers are reparented and reaped by init; wait for the group to vanish
            if not _group_alive(pgid):
                break
            time.sleep(0.05)
        group_gone = not _group_alive(pgid)
        newest = _latest(run)
        assert newest is not None
        kill_step = max(_step_of(newest), _tensorboard_max_step(run / "tb"))
        checkpoints_at_kill = sorted(p.name for p in (run / "checkpoints").glob("step_*"))
        done_at_kill = (run / "done.json").exists()
        snapshot = base / "checkpoint_at_kill"
        shutil.copytree(newest, snapshot)  # the resumed run deletes old checkpoints (keeps 3)

        budget = _step_of(newest) + 2 * ROLLOUT
        resumed = subprocess.run(_command(run, resume=True, budget=budget), capture_output=True, text=True, env=_env(cache),
                                 timeout=240, start_new_session=True)  # fmt: skip
        return {
            "run": run,
            "status": status,
            "group_gone": group_gone,
            "newest": newest,
            "snapshot": snapshot,
            "kill_step": kill_step,
            "checkpoints_at_kill": checkpoints_at_kill,
            "done_at_kill": done_at_kill,
            "resumed": resumed,
            "budget": budget,
        }
    finally:
        shutil.rmtree(cache, ignore_errors=True)


def _resumed_at(result: dict) -> tuple[str, int]:
    out = result["resumed"]
    assert out.returncode == 0, out.stdout + out.stderr
    match = re.search(r"resuming \S+ from (step_\d+) at (\d+) timesteps", out.stdout)
    assert match, out.stdout
    return match.group(1), int(match.group(2))


def test_the_kill_took_the_whole_process_group(interrupted: dict) -> None:
    assert interrupted["status"] == -signal.SIGKILL
    assert interrupted["group_gone"], "SUMO worker processes survived the SIGKILL of the process group"
    assert not interrupted["done_at_kill"], "the first run finished before the kill"


def test_resumes_at_the_newest_checkpoint(interrupted: dict) -> None:
    folder, step = _resumed_at(interrupted)
    assert folder == interrupted["newest"].name
    assert step == _step_of(interrupted["newest"])
    assert step > ROLLOUT


def test_loses_at_most_one_checkpoint_interval(interrupted: dict) -> None:
    _, step = _resumed_at(interrupted)
    print(
        f"kill at >= {interrupted['kill_step']} steps, checkpoints {interrupted['checkpoints_at_kill']}, resumed at {step}"
    )
    assert interrupted["kill_step"] >= step
    assert step >= interrupted["kill_step"] - INTERVAL, (interrupted["kill_step"], step)


def test_reaches_the_budget(interrupted: dict) -> None:
    from stable_baselines3 import PPO

    _resumed_at(interrupted)
    model = PPO.load(interrupted["run"] / "model.zip", device="cpu")
    assert model.num_timesteps >= interrupted["budget"]
    assert (interrupted["run"] / "done.json").is_file()


def test_vecnormalize_statistics_were_restored(interrupted: dict) -> None:
    """The final statistics = the checkpoint's + one sample per env step after the resume (not fresh ones)."""
    from stable_baselines3 import PPO

    _, step = _resumed_at(interrupted)
    run, snapshot = interrupted["run"], interrupted["snapshot"]
    at_checkpoint = _ret_count(snapshot / "vecnormalize.pkl")
    assert at_checkpoint == pytest.approx(step, abs=1e-3)  # one reward sample per env and step so far
    final_steps = PPO.load(run / "model.zip", device="cpu").num_timesteps
    final = _ret_count(run / "vecnormalize.pkl")
    assert final == pytest.approx(at_checkpoint + (final_steps - step), abs=1e-3)
    obs_ckpt, obs_final = _obs_count(snapshot / "vecnormalize.pkl"), _obs_count(run / "vecnormalize.pkl")
    if obs_ckpt is not None:  # observation statistics, when the config normalises observations
        assert obs_final == pytest.approx(obs_ckpt + (final_steps - step), abs=1e-3)


def test_optimizer_state_was_restored(interrupted: dict) -> None:
    from stable_baselines3 import PPO

    snapshot = interrupted["snapshot"]
    saved = _optimizer_state(snapshot / "model.zip")
    assert saved["state"], "the checkpoint's Adam state is empty"
    loaded = PPO.load(snapshot / "model.zip", device="cpu").policy.optimizer.state_dict()
    assert saved["state"].keys() == loaded["state"].keys()
    for key, entry in saved["state"].items():
        assert entry.keys() == loaded["state"][key].keys()
        for name, value in entry.items():
            np.testing.assert_array_equal(th.as_tensor(value).numpy(), th.as_tensor(loaded["state"][key][name]).numpy())
    assert saved["param_groups"][0]["lr"] == loaded["param_groups"][0]["lr"]


def test_sampler_state_is_checkpointed(interrupted: dict) -> None:
    from mrmel_sb3.ecodriving.vec_env import EcoDrivingVecEnv

    if not hasattr(EcoDrivingVecEnv, "get_state"):
        pytest.skip("EcoDrivingVecEnv.get_state/set_state do not exist yet: env_state.pkl holds None")
    with (interrupted["snapshot"] / "env_state.pkl").open("rb") as fh:
        state = pickle.load(fh)
    assert state is not None
