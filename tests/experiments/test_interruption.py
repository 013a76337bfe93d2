"""A real ``mrmel-sb3 train`` killed with SIGKILL resumes from its last checkpoint, losing at most one interval.

The run is started as its own process group (``start_new_session=True``), so ``os.killpg`` also kills
the SUMO worker processes and the forkserver they were forked from; nothing gets a chance to clean up.
The kill comes as soon as the first checkpoint that follows a PPO update is complete (so the Adam
state in it is non-empty). ``mrmel-sb3 train --resume`` in a new process must then:

- resume at the newest complete checkpoint (the ``resuming ... from step_<N> at <D> AV decisions`` line names
  the folder and the checkpoint's AV decisions; ``N`` is SB3's ``num_timesteps``, the slot-steps trained on);
- lose at most one checkpoint interval rounded up to a rollout (:data:`LOSS_BOUND`) of the AV decisions
  collected before the kill (progress from the checkpoints and the TensorBoard ``time/av_decisions`` events,
  written at the end of every rollout, before that rollout is trained on and checkpointed);
- reach the budget (the final model's ``av_decisions``, at a rollout boundary);
- continue the VecNormalize statistics of the checkpoint (their return count grows by exactly the AV
  decisions run after the resume; fresh statistics would have lost the checkpoint's count);
- continue from exactly the checkpoint: the model that ``train(..., resume=True)`` hands to ``learn`` has the
  checkpoint's step count, policy weights, Adam state and VecNormalize statistics, and its env the
  checkpoint's sampler state (:func:`resume_start` resumes in-process to look);
- continue the scenario sequence of an uninterrupted run: the checkpoint's sampler state is the one an
  uninterrupted env with the run's seed has after as many sim episodes, and the resumed run starts, in every
  simulation, the (scenario, episode seed) the uninterrupted env starts next.

Budget: one run of 2 simulations × 8 slots on the built-in Salt Lake City tasks, rollouts of 16 × 16 = 256
slot-steps, checkpoints every 400 AV decisions (the time limits below are sized for a loaded 2-core machine).
"""

from __future__ import annotations

import atexit
import copy
import io
import json
import math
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

ROOT = Path(__file__).resolve().parents[2]
CONFIG = ROOT / "configs" / "mrmel.yaml"

# The in-process resume (:func:`resume_start`) builds scenarios too: a temporary cache, never ~/.cache. Set at
# import, so that a forkserver the simulations' worker processes fork from, started later, inherits it.
if "MRMEL_SB3_CACHE" not in os.environ:
    _CACHE = tempfile.mkdtemp(prefix="mrmel-sb3-interrupt-inprocess-cache-")
    atexit.register(shutil.rmtree, _CACHE, ignore_errors=True)
    os.environ["MRMEL_SB3_CACHE"] = _CACHE

N_SIMS, SLOTS, N_STEPS = 2, 8, 16
ROLLOUT = N_SIMS * SLOTS * N_STEPS  # 256 slot-steps per PPO rollout: at most 256 AV decisions
INTERVAL = 400  # checkpoint interval in AV decisions (train.checkpoint_freq)
# The guarantee of CheckpointEveryCallback(unit="av_decisions"): a checkpoint is written at the start of the
# first rollout that begins with at least the next multiple of INTERVAL AV decisions after the previous
# checkpoint, before any step of that rollout. The boundary before it had fewer decisions than that multiple,
# which is at most INTERVAL after the previous checkpoint's count, and one rollout adds at most ROLLOUT
# decisions (one per slot-step). A run never collects a step beyond the next checkpoint's boundary before that
# checkpoint is complete, so a kill at any instant loses fewer than one interval rounded up to a rollout of
# the AV decisions collected. When every slot holds an AV at every step (decisions = slot-steps) this is
# ceil(INTERVAL / ROLLOUT) whole rollouts (512; see test_loss_bound_is_what_the_callback_schedules).
LOSS_BOUND = INTERVAL + ROLLOUT
# The first run's budget is out of reach, so it is always killed mid-run however fast the machine is; the
# resumed run extends from the newest checkpoint by two rollouts' worth of AV decisions (only the budget may
# change on resume).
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
# Limits for a hung run, sized for a loaded 2-core machine (not speed checks: a healthy run passes them by far)
START_TIMEOUT = 600.0  # s until the first checkpoint after an update must exist
RUN_TIMEOUT = 900  # s for the resumed run


def _command(out: Path, resume: bool, budget: int) -> list[str]:
    cmd = [sys.executable, "-m", "mrmel_sb3.experiments.cli", "train", str(CONFIG), "--out", str(out), "--no-progress"]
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


def _tensorboard_max(tb: Path) -> tuple[int, int]:
    """Largest ``num_timesteps`` (event step) and ``time/av_decisions`` (value) SB3 logged to TensorBoard (it
    dumps at the end of every rollout); 0 without events."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    step = decisions = 0
    for events in tb.rglob("events.out.tfevents.*"):
        acc = EventAccumulator(str(events.parent), size_guidance={"scalars": 0})
        acc.Reload()
        for tag in acc.Tags().get("scalars", []):
            step = max([step, *(e.step for e in acc.Scalars(tag))])
            if tag == "time/av_decisions":
                decisions = max([decisions, *(int(e.value) for e in acc.Scalars(tag))])
    return step, decisions


def _decisions_of(checkpoint: Path) -> int:
    return int(json.loads((checkpoint / "meta.json").read_text())["av_decisions"])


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
        proc = subprocess.Popen(
            _command(run, resume=False, budget=FIRST_BUDGET),
            stdout=log,
            stderr=subprocess.STDOUT,
            env=_env(cache),
            start_new_session=True,
        )
        pgid = proc.pid  # the leader of its own process group: the group id is its pid
        deadline = time.monotonic() + START_TIMEOUT
        try:
            while True:
                latest = _latest(run)
                if latest is not None and _step_of(latest) > ROLLOUT:  # at least one PPO update in it
                    break
                if proc.poll() is not None:
                    pytest.fail(
                        f"training ended (status {proc.returncode}) before a checkpoint:\n"
                        f"{(base / 'first.log').read_text()}"
                    )
                if time.monotonic() > deadline:
                    pytest.fail(f"no checkpoint after {START_TIMEOUT:.0f} s:\n{(base / 'first.log').read_text()}")
                time.sleep(0.05)
            time.sleep(0.5)  # let training run on past the checkpoint: the kill lands between two of them
        finally:
            if proc.poll() is None:
                os.killpg(pgid, signal.SIGKILL)
            proc.wait(timeout=120)
            log.close()
        status = proc.returncode
        for _ in range(1200):  # the workers are reparented and reaped by init; wait (up to 60 s) for the group to go
            if not _group_alive(pgid):
                break
            time.sleep(0.05)
        group_gone = not _group_alive(pgid)
        newest = _latest(run)
        assert newest is not None
        tb_step, tb_decisions = _tensorboard_max(run / "tb")
        kill_step = max(_step_of(newest), tb_step)
        kill_decisions = max(_decisions_of(newest), tb_decisions)
        checkpoints_at_kill = sorted(p.name for p in (run / "checkpoints").glob("step_*"))
        done_at_kill = (run / "done.json").exists()
        snapshot = base / "checkpoint_at_kill"
        shutil.copytree(newest, snapshot)  # the resumed run deletes old checkpoints (keeps 3)

        budget = _decisions_of(newest) + 2 * ROLLOUT
        resumed = subprocess.run(
            _command(run, resume=True, budget=budget),
            capture_output=True,
            text=True,
            env=_env(cache),
            timeout=RUN_TIMEOUT,
            start_new_session=True,
        )
        return {
            "run": run,
            "status": status,
            "group_gone": group_gone,
            "newest": newest,
            "snapshot": snapshot,
            "kill_step": kill_step,
            "kill_decisions": kill_decisions,
            "checkpoints_at_kill": checkpoints_at_kill,
            "done_at_kill": done_at_kill,
            "resumed": resumed,
            "budget": budget,
        }
    finally:
        shutil.rmtree(cache, ignore_errors=True)


def _resumed_at(result: dict) -> tuple[str, int]:
    """The checkpoint folder and the AV decisions the resumed run says it resumes from."""
    out = result["resumed"]
    assert out.returncode == 0, out.stdout + out.stderr
    match = re.search(r"resuming mrmel from (step_\d+) at (\d+) AV decisions", out.stdout)
    assert match, out.stdout
    return match.group(1), int(match.group(2))


def test_the_kill_took_the_whole_process_group(interrupted: dict) -> None:
    assert interrupted["status"] == -signal.SIGKILL
    assert interrupted["group_gone"], "SUMO worker processes survived the SIGKILL of the process group"
    assert not interrupted["done_at_kill"], "the first run finished before the kill"


def test_resumes_at_the_newest_checkpoint(interrupted: dict) -> None:
    folder, decisions = _resumed_at(interrupted)
    assert folder == interrupted["newest"].name
    # the snapshot: the resumed run may have rotated the checkpoint folder itself away (it keeps 3)
    assert decisions == _decisions_of(interrupted["snapshot"]) >= INTERVAL  # a scheduled checkpoint, not the start
    assert _step_of(interrupted["newest"]) > ROLLOUT


def test_loses_at_most_one_checkpoint_interval(interrupted: dict) -> None:
    _, decisions = _resumed_at(interrupted)
    step = _step_of(interrupted["newest"])
    print(
        f"kill at >= {interrupted['kill_decisions']} AV decisions ({interrupted['kill_step']} steps), checkpoints "
        f"{interrupted['checkpoints_at_kill']}, resumed at {decisions} AV decisions ({step} steps)"
    )
    assert interrupted["kill_step"] >= step and interrupted["kill_decisions"] >= decisions
    lost = interrupted["kill_decisions"] - decisions
    assert lost < LOSS_BOUND, (interrupted["kill_decisions"], decisions, LOSS_BOUND)
    # the newest checkpoint is one of the rollout boundaries the callback schedules
    assert step % ROLLOUT == 0


def _schedule(monkeypatch: pytest.MonkeyPatch, per_rollout: list[int]) -> tuple[list[int], list[int]]:
    """Drive CheckpointEveryCallback(unit="av_decisions") through rollouts with these AV decisions each; return
    the AV decisions at the rollout boundaries and at the checkpoints it saved."""
    from mrmel_sb3.experiments import checkpoints

    saved: list[int] = []
    monkeypatch.setattr(checkpoints, "save_checkpoint", lambda model, folder, keep: saved.append(model.av_decisions))
    callback = checkpoints.CheckpointEveryCallback(Path("unused"), INTERVAL, unit="av_decisions")
    callback.model = model = type("Model", (), {"num_timesteps": 0, "av_decisions": 0})()
    callback.num_timesteps = 0
    callback._on_training_start()
    boundaries = [0]
    for k, decisions in enumerate([0, *per_rollout]):  # the start of the rollout after k rollouts
        model.av_decisions += decisions
        callback.num_timesteps = model.num_timesteps = k * ROLLOUT
        boundaries.append(model.av_decisions)
        callback._on_rollout_start()
    return boundaries[1:], saved


def test_loss_bound_is_what_the_callback_schedules(monkeypatch: pytest.MonkeyPatch) -> None:
    """The largest gap between checkpoints in AV decisions stays below LOSS_BOUND, whatever the activity."""
    # an AV in every slot at every step: AV decisions = slot-steps, checkpoints ceil(INTERVAL / ROLLOUT) rollouts apart
    _, saved = _schedule(monkeypatch, [ROLLOUT] * 40)
    assert saved[:4] == [512, 1024, 1280, 1792]
    assert np.diff([0, *saved]).max() == math.ceil(INTERVAL / ROLLOUT) * ROLLOUT
    # varying activity, empty rollouts (the warm-up) included: each checkpoint at the first boundary at or after
    # the next multiple of INTERVAL, so less than INTERVAL + one rollout apart, and the bound is nearly reached
    rng = np.random.default_rng(0)
    per_rollout = [0, 0, *rng.integers(0, ROLLOUT + 1, size=400).tolist(), 399, ROLLOUT, ROLLOUT]
    boundaries, saved = _schedule(monkeypatch, per_rollout)
    gaps = np.diff([0, *saved])
    assert len(saved) > 10 and gaps.max() < LOSS_BOUND and gaps.max() > LOSS_BOUND - ROLLOUT // 4
    for previous, current in zip([0, *saved], saved):
        multiple = (previous // INTERVAL + 1) * INTERVAL
        assert current == next(b for b in boundaries if b >= multiple)


def test_reaches_the_budget(interrupted: dict) -> None:
    from stable_baselines3 import PPO

    _resumed_at(interrupted)
    model = PPO.load(interrupted["run"] / "model.zip", device="cpu")
    # the budget in AV decisions is spent, and training stopped at the end of the rollout that spent it
    assert interrupted["budget"] <= model.av_decisions < interrupted["budget"] + ROLLOUT
    assert model.num_timesteps % ROLLOUT == 0 and model.num_timesteps > _step_of(interrupted["newest"])
    done = json.loads((interrupted["run"] / "done.json").read_text())
    assert (done["num_timesteps"], done["av_decisions"]) == (model.num_timesteps, model.av_decisions)


def test_vecnormalize_statistics_were_restored(interrupted: dict) -> None:
    """The final statistics = the checkpoint's + one return sample per AV decision after the resume (not fresh
    ones): ActiveVecNormalize updates its return statistics with the slots that were active for the reward."""
    from stable_baselines3 import PPO

    _, decisions = _resumed_at(interrupted)
    run, snapshot = interrupted["run"], interrupted["snapshot"]
    at_checkpoint = _ret_count(snapshot / "vecnormalize.pkl")
    assert at_checkpoint == pytest.approx(decisions, abs=1e-3)  # one return sample per AV decision so far
    final_decisions = PPO.load(run / "model.zip", device="cpu").av_decisions
    final = _ret_count(run / "vecnormalize.pkl")
    # plus the AVs of the one step that ended training (stepped, then not trained on nor counted)
    extra = final - (at_checkpoint + (final_decisions - decisions))
    assert -1e-3 < extra < N_SIMS * SLOTS + 1e-3, extra
    # the env scales its own observations: no observation statistics (norm_obs=False), before and after
    assert _obs_count(snapshot / "vecnormalize.pkl") is None and _obs_count(run / "vecnormalize.pkl") is None


def _policy_state(model_zip: Path) -> dict:
    with zipfile.ZipFile(model_zip) as archive:
        data = archive.read("policy.pth")
    return th.load(io.BytesIO(data), map_location="cpu", weights_only=False)


def _assert_same_tensors(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for key in a:
        if isinstance(a[key], dict):
            _assert_same_tensors(a[key], b[key])
        else:
            np.testing.assert_array_equal(th.as_tensor(a[key]).numpy(), th.as_tensor(b[key]).numpy(), err_msg=str(key))


SEQUENCE_KEYS = ("seed", "sim_index", "sampler_rng", "episode")  # the scenario sequence and where it stands


def _sim_states(state: dict, keys: tuple[str, ...] = (*SEQUENCE_KEYS, "reward_rng")) -> list[dict]:
    """What of each sim's sampler state a resume must carry (``reward_rng`` advances per step, not episode)."""
    return [{k: s[k] for k in keys} for s in state["sims"]]


@pytest.fixture(scope="module")
def resume_start(interrupted: dict, tmp_path_factory: pytest.TempPathFactory) -> dict:
    """Resume the killed run in this process and record what ``learn`` is handed, before it trains.

    ``PPO.learn`` is replaced by a probe that records the model, its optimiser, the VecNormalize statistics
    and the env's sampler state, then runs SB3's ``_setup_learn`` (which resets the env, so every
    simulation starts its first sim episode after the resume) and records the (scenario, episode seed)
    started, without training.
    """
    from stable_baselines3 import PPO

    from mrmel_sb3.experiments.config import load_config
    from mrmel_sb3.experiments.train import train

    run = tmp_path_factory.mktemp("resume-in-process") / "run"
    (run / "checkpoints").mkdir(parents=True)
    shutil.copy(interrupted["run"] / "config.yaml", run / "config.yaml")
    shutil.copytree(interrupted["snapshot"], run / "checkpoints" / interrupted["newest"].name)
    (run / "checkpoints" / "latest").write_text(interrupted["newest"].name)
    seen: dict = {}

    def probe(
        self,
        total_timesteps,
        callback=None,
        log_interval=1,
        tb_log_name="run",
        reset_num_timesteps=True,
        progress_bar=False,
    ):
        env = self.get_env()
        raw = env.unwrapped
        seen["num_timesteps"] = self.num_timesteps
        seen["av_decisions"] = self.av_decisions
        seen["reset_num_timesteps"] = reset_num_timesteps
        seen["policy"] = copy.deepcopy(self.policy.state_dict())
        seen["optimizer"] = copy.deepcopy(self.policy.optimizer.state_dict())
        seen["ret_rms"] = copy.deepcopy(env.ret_rms)
        seen["obs_rms"] = copy.deepcopy(env.__dict__.get("obs_rms"))  # only with norm_obs
        seen["training"] = env.training
        seen["env_state"] = raw.get_state()
        self._setup_learn(total_timesteps, callback, reset_num_timesteps, tb_log_name, progress_bar)
        seen["started"] = list(zip(raw.get_attr("scenario_name"), raw.get_attr("episode_seed")))[:: raw.slots_per_sim]
        seen["episode"] = raw.get_attr("_episode")[:: raw.slots_per_sim]
        return self

    cfg = load_config(CONFIG, [*TINY, f"train.av_decisions={interrupted['budget']}"])
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(PPO, "learn", probe)
        train(cfg, run, resume=True, progress_bar=False)
    seen["cfg"] = cfg
    return seen


def test_resume_hands_learn_the_checkpoint(interrupted: dict, resume_start: dict) -> None:
    """Step count, weights, Adam state, VecNormalize statistics and sampler state are the checkpoint's."""
    snapshot = interrupted["snapshot"]
    assert resume_start["num_timesteps"] == _step_of(interrupted["newest"])
    assert resume_start["av_decisions"] == _decisions_of(interrupted["snapshot"])  # the budget's count continues
    assert resume_start["reset_num_timesteps"] is False  # SB3 would restart the step count (and the TB steps)
    _assert_same_tensors(resume_start["policy"], _policy_state(snapshot / "model.zip"))
    saved = _optimizer_state(snapshot / "model.zip")
    assert saved["state"], "the checkpoint's Adam state is empty"
    _assert_same_tensors(resume_start["optimizer"]["state"], saved["state"])
    assert resume_start["optimizer"]["param_groups"] == saved["param_groups"]  # lr, betas, Adam's step count
    with (snapshot / "vecnormalize.pkl").open("rb") as fh:
        vecnorm = pickle.load(fh).__dict__
    ret = resume_start["ret_rms"]
    assert resume_start["training"] is True  # statistics keep updating after the resume
    assert (ret.count, ret.mean.tolist(), ret.var.tolist()) == (
        vecnorm["ret_rms"].count,
        vecnorm["ret_rms"].mean.tolist(),
        vecnorm["ret_rms"].var.tolist(),
    )
    assert ret.count == pytest.approx(resume_start["av_decisions"], abs=1e-3)  # not fresh statistics
    assert (resume_start["obs_rms"] is None) == (vecnorm.get("obs_rms") is None)
    with (snapshot / "env_state.pkl").open("rb") as fh:
        env_state = pickle.load(fh)
    assert env_state is not None, "the checkpoint carries no sampler state"
    assert _sim_states(resume_start["env_state"]) == _sim_states(env_state)
    assert resume_start["env_state"]["excluded_scenarios"] == env_state["excluded_scenarios"]


def test_resume_continues_the_uninterrupted_scenario_sequence(interrupted: dict, resume_start: dict) -> None:
    """Against an uninterrupted env built and seeded as the first run's: same sampler, next scenarios."""
    from mrmel_sb3.experiments import factory

    cfg = resume_start["cfg"]
    with (interrupted["snapshot"] / "env_state.pkl").open("rb") as fh:
        at_checkpoint = pickle.load(fh)
    episodes = [s["episode"] for s in at_checkpoint["sims"]]
    train_set, _, _ = factory.scenario_sets(cfg.env)
    raw = factory.make_env(cfg, factory.with_penetrations(train_set, cfg.env.penetration), seed=cfg.train.seed)
    try:
        env = factory.wrap_env(cfg, raw)
        factory.make_model(cfg, env, None, seed=cfg.train.seed)  # seeds the env as the first run's model did
        env.reset()
        slots = raw.slots_per_sim
        zeros = np.zeros((raw.num_envs, 1), dtype=np.float32)
        state_at: dict[int, dict] = {}
        started_next: dict[int, tuple[str, int]] = {}
        for _ in range(20 * int(cfg.env.horizon / 0.5)):  # a limit: ~20 sim episodes of 0.5 s steps
            now = raw.get_attr("_episode")[::slots]
            sims = raw.get_state()["sims"]
            names = list(zip(raw.get_attr("scenario_name"), raw.get_attr("episode_seed")))[::slots]
            for k in range(raw.n_sims):
                if now[k] == episodes[k] and k not in state_at:
                    state_at[k] = _sim_states({"sims": [sims[k]]}, SEQUENCE_KEYS)[0]
                if now[k] == episodes[k] + 1 and k not in started_next:
                    started_next[k] = names[k]
            if len(started_next) == raw.n_sims:
                break
            raw.step(zeros)
    finally:
        raw.close()
    assert len(started_next) == raw.n_sims, f"no sim episode after {episodes} in the uninterrupted env"
    # The checkpoint holds the sampler an uninterrupted run has after as many episodes ...
    assert [state_at[k] for k in range(raw.n_sims)] == _sim_states(at_checkpoint, SEQUENCE_KEYS)
    # ... and the resumed run starts, in every simulation, what the uninterrupted run starts next.
    assert resume_start["episode"] == [e + 1 for e in episodes]
    assert resume_start["started"] == [started_next[k] for k in range(raw.n_sims)]
