"""Checkpoints that a crashed or killed training resumes from, losing at most one interval.

A checkpoint is a folder ``checkpoints/step_<N>/`` holding the model (policy, optimiser, step count:
SB3's zip), the ``VecNormalize`` statistics and the env's sampler state. ``checkpoints/latest`` names
the newest *complete* checkpoint and is replaced atomically after every file of it is written, so a kill
at any instant leaves the previous checkpoint usable.
"""

from __future__ import annotations

import json
import os
import pickle
import shutil
from pathlib import Path
from typing import Any

from stable_baselines3.common.callbacks import BaseCallback

LATEST = "latest"


def _atomic_text(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with tmp.open("w") as fh:
        fh.write(text)
        fh.flush()
        os.fsync(fh.fileno())
    tmp.replace(path)


def save_checkpoint(model: Any, folder: Path, keep: int = 3) -> Path:
    """Write a checkpoint of a model (and its env stack) and point ``latest`` at it.

    :param model: the SB3 model being trained
    :param folder: the run's ``checkpoints`` folder
    :param keep: number of checkpoints kept (older ones are deleted)
    :return: the checkpoint folder
    """
    folder.mkdir(parents=True, exist_ok=True)
    step = int(model.num_timesteps)
    target = folder / f"step_{step:012d}"
    tmp = folder / f".{target.name}.partial"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    model.save(tmp / "model.zip")
    env = model.get_env()
    if hasattr(env, "save"):  # VecNormalize statistics
        env.save(str(tmp / "vecnormalize.pkl"))
    raw = env.unwrapped if env is not None else None
    get_state = getattr(raw, "get_state", None)
    state = get_state() if get_state is not None else None
    with (tmp / "env_state.pkl").open("wb") as fh:
        pickle.dump(state, fh)
    (tmp / "meta.json").write_text(
        json.dumps({"num_timesteps": step, "av_decisions": getattr(model, "av_decisions", None)})
    )
    shutil.rmtree(target, ignore_errors=True)
    tmp.rename(target)
    _atomic_text(folder / LATEST, target.name)
    old = sorted(p for p in folder.glob("step_*") if p.is_dir() and p != target)
    for path in old[: max(0, len(old) - (keep - 1))]:
        shutil.rmtree(path, ignore_errors=True)
    return target


def latest_checkpoint(folder: Path) -> Path | None:
    """The newest complete checkpoint of a run, or ``None``.

    :param folder: the run's ``checkpoints`` folder
    """
    pointer = folder / LATEST
    if not pointer.is_file():
        return None
    target = folder / pointer.read_text().strip()
    if not (target / "model.zip").is_file():
        raise ValueError(f"checkpoint {str(target)!r} named by {str(pointer)!r} is incomplete; delete the pointer")
    return target


def load_env_state(checkpoint: Path) -> Any:
    """The env sampler state saved with a checkpoint (``None`` if the env had none).

    :param checkpoint: a checkpoint folder
    """
    path = checkpoint / "env_state.pkl"
    if not path.is_file():
        return None
    with path.open("rb") as fh:
        return pickle.load(fh)


class CheckpointEveryCallback(BaseCallback):
    """Save a checkpoint at the first rollout boundary after every ``freq`` steps (and at the end).

    :param folder: the run's ``checkpoints`` folder
    :param freq: interval, in ``unit``
    :param keep: checkpoints kept
    :param unit: ``"timesteps"`` (SB3's count: every env of every step) or ``"av_decisions"``
        (``model.av_decisions`` of :class:`~mrmel_sb3.callbacks.ActiveDecisionBudget`: active slot-steps)
    """

    def __init__(self, folder: Path, freq: int, keep: int = 3, unit: str = "timesteps") -> None:
        super().__init__()
        if unit not in ("timesteps", "av_decisions"):
            raise ValueError(f"CheckpointEveryCallback: unit={unit!r} is invalid; allowed 'timesteps', 'av_decisions'")
        self.folder = Path(folder)
        self.freq = int(freq)
        self.keep = keep
        self.unit = unit
        self._next = 0

    def _count(self) -> int:
        if self.unit == "av_decisions":
            return int(getattr(self.model, "av_decisions", 0))
        return int(self.num_timesteps)

    def _on_training_start(self) -> None:
        self._next = (self._count() // self.freq + 1) * self.freq

    def _on_step(self) -> bool:
        return True

    def _on_rollout_start(self) -> None:
        # Here the previous rollout has been trained on: the saved step count is what the model learnt
        # from (a checkpoint in the middle of a rollout would count steps that a resume never trains on).
        if self._count() >= self._next:
            save_checkpoint(self.model, self.folder, self.keep)
            self._next = (self._count() // self.freq + 1) * self.freq

    def _on_training_end(self) -> None:
        save_checkpoint(self.model, self.folder, self.keep)
