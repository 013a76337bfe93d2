"""A training run on disk: its folder layout, the packaged configs, and a saved model with its config.

A run folder written by :func:`~mrmel_sb3.experiments.train.train` holds ``config.yaml`` (the config it
was trained with), ``checkpoints/``, ``tb/`` (TensorBoard), ``eval_curve.csv`` (held-out evaluations
during training), ``model.zip``, ``vecnormalize.pkl`` and ``done.json`` once training finished.
"""

from __future__ import annotations

import json
import warnings
import zipfile
from dataclasses import dataclass
from pathlib import Path

import yaml
from stable_baselines3.common.save_util import json_to_data

from mrmel_sb3.experiments.config import ExperimentConfig, load_config
from mrmel_sb3.spaces import MRMELActionSpace

CONFIG_FILE = "config.yaml"
#: Held-out evaluation during training, one row per evaluation and penetration (``plot curves``).
CURVE_FILE = "eval_curve.csv"
MODEL_FILE = "model.zip"
TB_NAME = "tb"
DONE_FILE = "done.json"


@dataclass
class RunPaths:
    """Files of one training run folder.

    :param root: the run folder
    """

    root: Path

    @property
    def config(self) -> Path:
        """The config the run was trained with."""
        return self.root / CONFIG_FILE

    @property
    def checkpoints(self) -> Path:
        """Folder of the periodic checkpoints."""
        return self.root / "checkpoints"

    @property
    def tensorboard(self) -> Path:
        """TensorBoard log folder."""
        return self.root / TB_NAME

    @property
    def model(self) -> Path:
        """The final model."""
        return self.root / MODEL_FILE

    @property
    def curve(self) -> Path:
        """Held-out evaluations during training (the learning curve)."""
        return self.root / CURVE_FILE

    @property
    def done(self) -> Path:
        """Written when training finished: the steps and AV decisions trained on."""
        return self.root / DONE_FILE


def default_configs_dir() -> Path:
    """The packaged ``configs`` folder (one YAML per method)."""
    return Path(__file__).resolve().parents[1] / "configs"


def write_config(cfg: ExperimentConfig, path: Path) -> None:
    """Write a config as YAML (the run folder's ``config.yaml``).

    :param cfg: the config
    :param path: YAML file to write (its folder is created)
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(yaml.safe_dump(cfg.to_dict(), sort_keys=False))


def is_trained(run_dir: Path, budget: int) -> bool:
    """Whether a run folder holds a finished training of at least ``budget`` AV decisions.

    :param run_dir: the run folder
    :param budget: AV decisions required
    """
    done = RunPaths(run_dir).done
    return done.is_file() and int(json.loads(done.read_text()).get("av_decisions") or 0) >= budget


def model_and_config(what: str | Path, config: str | Path | None = None) -> tuple[Path, ExperimentConfig]:
    """The model file and the config of a run folder or a model ``.zip``, checked against each other.

    :param what: a run folder or a model ``.zip``
    :param config: the model's training config (default: the run folder's ``config.yaml``)
    :raises ValueError: no model or config there, or a model the config's experts cannot drive
    """
    path = Path(what)
    if path.is_dir():
        model, cfg_path = path / MODEL_FILE, Path(config) if config else path / CONFIG_FILE
    elif path.suffix == ".zip" and path.is_file():
        model, cfg_path = path, Path(config) if config else path.parent / CONFIG_FILE
    else:
        raise ValueError(
            f"{str(what)!r} is neither a run folder, a model .zip, nor a controller; "
            "allowed controllers: idm, glosa, sumo"
        )
    if not model.is_file():
        raise ValueError(f"{str(model)!r} does not exist; train first (mrmel-sb3 train CONFIG)")
    if not cfg_path.is_file():
        raise ValueError(f"{str(cfg_path)!r} does not exist; pass --config with the model's training config")
    cfg = load_config(cfg_path)
    check_model_file(model, cfg, cfg_path)
    return model, cfg


def check_model_file(model: Path, cfg: ExperimentConfig, cfg_path: Path | None = None) -> None:
    """Refuse, before any episode runs, a model file that the config's experts and gating cannot drive.

    Reads only the zip's ``data`` entry (the pickled spaces), not the weights.

    :param model: a saved model ``.zip``
    :param cfg: the config the model is said to be trained with
    :param cfg_path: where that config came from (for the message)
    :raises ValueError: unreadable zip, no MRMEL action space, other experts or gating than the config's
    """
    allowed = "allowed: a model.zip saved by mrmel-sb3 train (PPO with MRMELPolicy)"
    try:
        with zipfile.ZipFile(model) as archive:
            text = archive.read("data").decode()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # an undeserialisable space is reported below, in one line
            data = json_to_data(text)
    except Exception as err:  # a truncated or corrupt zip fails in many ways (BadZipFile, zlib, JSON, pickle)
        reason = " ".join(str(err).split()) or type(err).__name__
        raise ValueError(
            f"model file {str(model)!r} is unreadable ({type(err).__name__}: {reason}); {allowed}"
        ) from None
    space = data.get("action_space")
    if not isinstance(space, MRMELActionSpace):
        raise ValueError(
            f"model file {str(model)!r} has action space {space}, not an MRMELActionSpace "
            f"(another version or a plain SB3 policy); {allowed}"
        )
    if tuple(space.expert_names) != tuple(cfg.experts) or space.gating != cfg.gating:
        where = f"the config {str(cfg_path)!r}" if cfg_path is not None else "the config"
        raise ValueError(
            f"model file {str(model)!r} was trained with experts {list(space.expert_names)} ({space.gating} gating) "
            f"but {where} has experts={list(cfg.experts)} ({cfg.gating}); "
            "pass --config with the model's training config"
        )
