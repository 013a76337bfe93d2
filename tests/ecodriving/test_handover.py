"""Handing an AV's step over to SUMO's own driver: the ``"sumo"`` expert and NaN actions (real SUMO)."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest

from mrmel_sb3 import MRMELVecEnv
from mrmel_sb3.ecodriving.experts import SUMODriverExpert
from mrmel_sb3.ecodriving.rollout import run_controller
from mrmel_sb3.ecodriving.scenarios import ScenarioSet
from mrmel_sb3.ecodriving.simulation import SlotSimulation
from mrmel_sb3.ecodriving.vec_env import EcoDrivingVecEnv
from mrmel_sb3.experts import HAND_OVER, is_hand_over
from mrmel_sb3.registry import make_expert

ROOT = Path(__file__).resolve().parents[2]
TASK = "salt-lake-city/3/A"


@pytest.fixture(scope="module")
def task():
    tasks = ScenarioSet.from_intersectionzoo("salt-lake-city")
    return next(c for c in tasks if c.name == TASK).replace(penetration=1.0)


class HandEveryAVOver:
    """A controller of a pool that hands over: :data:`~mrmel_sb3.experts.HAND_OVER` for every slot."""

    hands_over = True

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        return np.full((len(obs), 1), HAND_OVER)


def _outcome(metrics) -> tuple:
    return (
        metrics.vehicles,
        metrics.throughput,
        metrics.co2_per_vehicle,
        metrics.mean_travel_time,
        metrics.stops_per_vehicle,
    )


def test_handing_every_av_over_drives_exactly_like_avs_left_to_sumo(task, tmp_path):
    kwargs = {"horizon": 250.0, "n_slots": 64, "seed": 1, "cache_dir": tmp_path}
    left = run_controller(task, None, **kwargs)
    assert left.vehicles > 10 and left.av_steps_controlled > 100  # AVs were in slots, under speed mode 25
    assert _outcome(run_controller(task, HandEveryAVOver(), **kwargs)) == _outcome(left)
    assert _outcome(run_controller(task, SUMODriverExpert(), **kwargs)) == _outcome(left)
    # the same IDM as a command is another driver: the check above can fail
    commanded = run_controller(task, make_expert("idm_av"), **kwargs)
    assert _outcome(commanded) != _outcome(left)


def test_nan_actions_need_the_handover_and_inf_is_always_refused(task, tmp_path):
    plain = SlotSimulation([task], n_slots=8, horizon=60.0, warmup=5.0, cache_dir=tmp_path, auto_restart=False)
    handing = SlotSimulation(
        [task], n_slots=8, horizon=60.0, warmup=5.0, cache_dir=tmp_path, auto_restart=False, handover=True
    )
    nan = np.full((8, 1), HAND_OVER)
    with pytest.raises(ValueError, match=r"slot 0\) is nan; actions must be finite$"):
        plain.check_actions(nan)
    np.testing.assert_array_equal(handing.check_actions(nan), nan)
    inf = np.zeros((8, 1))
    inf[3] = np.inf
    with pytest.raises(ValueError, match=r"slot 3\) is inf; actions must be finite, or NaN to hand the step over"):
        handing.check_actions(inf)


def test_the_mixer_refuses_sumo_on_an_env_without_handover(task, tmp_path):
    env = EcoDrivingVecEnv(
        [task], slots_per_sim=4, horizon=60.0, warmup=5.0, cache_dir=tmp_path, start_method="inprocess"
    )
    try:
        assert not env.accepts_handover
        with pytest.raises(ValueError, match=r"experts \['sumo'\] hand the step over.*EcoDrivingVecEnv does not"):
            MRMELVecEnv(env, ["glosa", "sumo"])
    finally:
        env.close()
    env = EcoDrivingVecEnv(
        [task], slots_per_sim=4, horizon=60.0, warmup=5.0, cache_dir=tmp_path, start_method="inprocess", handover=True
    )
    try:
        mixed = MRMELVecEnv(env, ["glosa", "sumo"])
        obs = mixed.reset()
        for _ in range(60):  # every AV handed over: NaN reaches SUMO as "no command"
            obs, _, _, _ = mixed.step(np.tile(np.array([[0.5, 0.0, 1.0]], dtype=np.float32), (4, 1)))
        assert np.all(np.isfinite(obs)) and is_hand_over(mixed.last_applied_action).all()
    finally:
        mixed.close()


def test_the_config_trains_and_evaluates(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """``mrmel-sb3 train mrmel --set experts=[glosa,sumo]``: the factory builds an env that accepts the
    handover, and ``evaluate`` drives the model, handing steps to SUMO where it chooses ``sumo``."""
    from test_cli import TINY, cli, sets

    monkeypatch.setenv("MRMEL_SB3_CACHE", str(tmp_path / "cache"))
    run = tmp_path / "run"
    pool = ["experts=[glosa,sumo]", "policy.expert_prior=[0.2,0.8]"]
    assert (
        cli(
            "train",
            ROOT / "configs" / "mrmel.yaml",
            "--out",
            run,
            *sets([*TINY, "train.eval_freq=0", *pool]),
            "--no-progress",
        )
        == 0
    )  # a gate leaning to "sumo": the evaluation hands steps over
    out = tmp_path / "eval.csv"
    assert (
        cli(
            "evaluate",
            run,
            "--n-scenarios",
            "1",
            "--seeds",
            "0",
            "--penetration",
            "1.0",
            "--horizon",
            "100",
            "--out",
            out,
        )
        == 0
    )
    rows = list(csv.DictReader(out.open()))
    assert len(rows) == 1 and rows[0]["method"] == "mrmel"
    shares = dict(item.split("=") for item in rows[0]["expert_shares"].split())
    assert set(shares) == {"glosa", "sumo"} and float(shares["sumo"]) > 0
