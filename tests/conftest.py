"""Core fixtures for the plugin tests: tiny custom envs, expert pools and PPO settings."""

from __future__ import annotations

import os
import sys
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
import torch as th
from stable_baselines3.common.vec_env import DummyVecEnv

sys.path.insert(0, os.path.dirname(__file__))

from helpers_envs import ActiveFlagEnv, DictPointMassEnv, PointMassEnv, RecordingExpert

from mrmel_sb3 import ConstantExpert, MRMELVecEnv, ZeroExpert

#: Tiny networks: keep every training test well under a second.
TINY_POLICY_KWARGS: dict[str, Any] = {"net_arch": [8]}
#: Tiny PPO settings (one short rollout per ``learn`` call of n_steps × n_envs steps).
TINY_PPO_KWARGS: dict[str, Any] = {"n_steps": 8, "batch_size": 8, "n_epochs": 1, "seed": 0, "device": "cpu"}


@pytest.fixture(autouse=True)
def _single_thread_torch() -> None:
    """Tiny nets are fastest single-threaded (and the suite shares 2 cores with other jobs)."""
    th.set_num_threads(1)


@pytest.fixture
def tiny_policy_kwargs() -> dict[str, Any]:
    return dict(TINY_POLICY_KWARGS)


@pytest.fixture
def tiny_ppo_kwargs() -> dict[str, Any]:
    return dict(TINY_PPO_KWARGS)


def _dummy(factory: Callable[[], Any], n_envs: int, seed: int) -> DummyVecEnv:
    venv = DummyVecEnv([factory for _ in range(n_envs)])
    venv.seed(seed)
    return venv


@pytest.fixture
def point_vec_1d() -> DummyVecEnv:
    """Two 1-d point masses, actions in [-1, 1]."""
    return _dummy(lambda: PointMassEnv(dim=1), 2, seed=0)


@pytest.fixture
def point_vec_2d() -> DummyVecEnv:
    """Two 2-d point masses with asymmetric action bounds [-1, 1] × [-2, 3]."""
    return _dummy(lambda: PointMassEnv(dim=2, action_low=[-1.0, -2.0], action_high=[1.0, 3.0]), 2, seed=0)


@pytest.fixture
def dict_point_vec() -> DummyVecEnv:
    """Two 1-d point masses with Dict observations ``{"position", "target"}``."""
    return _dummy(lambda: DictPointMassEnv(dim=1), 2, seed=0)


@pytest.fixture
def active_vec() -> DummyVecEnv:
    """Three slots with an ``active`` flag (last obs entry); every third episode is a 1-step dummy."""
    return DummyVecEnv([lambda i=i: ActiveFlagEnv(episode_length=4, offset=i) for i in range(3)])


@pytest.fixture
def experts_1d() -> list[Any]:
    """A recording P-controller, ConstantExpert(0.7) and ZeroExpert, for 1-d actions."""
    return [RecordingExpert("p_ctrl", dim=1), ConstantExpert(0.7, name="c07"), ZeroExpert(1, name="zero")]


@pytest.fixture
def experts_2d() -> list[Any]:
    """A recording P-controller, a constant and a zero expert, for 2-d actions."""
    return [RecordingExpert("p_ctrl", dim=2), ConstantExpert([0.5, -1.5], name="const"), ZeroExpert(2, name="zero")]


@pytest.fixture
def mrmel_1d(point_vec_1d: DummyVecEnv, experts_1d: list[Any]) -> MRMELVecEnv:
    """Hard-gating wrapper over the 1-d point masses (K = 3, d = 1)."""
    return MRMELVecEnv(point_vec_1d, experts_1d)


@pytest.fixture
def mrmel_2d(point_vec_2d: DummyVecEnv, experts_2d: list[Any]) -> MRMELVecEnv:
    """Hard-gating wrapper over the 2-d point masses (K = 3, d = 2)."""
    return MRMELVecEnv(point_vec_2d, experts_2d)


@pytest.fixture
def mrmel_soft_1d(point_vec_1d: DummyVecEnv, experts_1d: list[Any]) -> MRMELVecEnv:
    """Soft-gating wrapper over the 1-d point masses (nominal actions appended)."""
    return MRMELVecEnv(point_vec_1d, experts_1d, gating="soft")


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(0)
