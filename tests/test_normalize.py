"""ActiveVecNormalize: statistics from active slots only, the active flag passed through unnormalised."""

from __future__ import annotations

import numpy as np
import pytest
from gymnasium import spaces
from stable_baselines3.common.vec_env import VecEnv, VecNormalize

from mrmel_sb3 import ActiveVecNormalize


class SlotsEnv(VecEnv):
    """``n`` slots; slot ``k`` is active when ``k < n_active``; active slots earn reward 1, empty ones 0."""

    def __init__(self, n: int = 10, n_active: int = 2) -> None:
        super().__init__(n, spaces.Box(-np.inf, np.inf, (3,), np.float32), spaces.Box(-1, 1, (1,), np.float32))
        self.n_active = n_active
        self.rng = np.random.default_rng(0)

    def _obs(self) -> np.ndarray:
        obs = self.rng.normal(5.0, 2.0, (self.num_envs, 3)).astype(np.float32)
        obs[:, 2] = (np.arange(self.num_envs) < self.n_active).astype(np.float32)
        obs[self.n_active :, :2] = 0.0  # empty slots observe zeros
        return obs

    def reset(self) -> np.ndarray:
        return self._obs()

    def step_async(self, actions: np.ndarray) -> None:
        pass

    def step_wait(self):
        rewards = (np.arange(self.num_envs) < self.n_active).astype(np.float32)
        dones = np.zeros(self.num_envs, dtype=bool)
        return self._obs(), rewards, dones, [{} for _ in range(self.num_envs)]

    def close(self) -> None:
        pass

    def get_attr(self, attr_name, indices=None):
        return [getattr(self, attr_name)] * self.num_envs

    def set_attr(self, attr_name, value, indices=None):
        setattr(self, attr_name, value)

    def env_method(self, method_name, *args, indices=None, **kwargs):
        return []

    def env_is_wrapped(self, wrapper_class, indices=None):
        return [False] * self.num_envs


def run(wrapper: VecNormalize, steps: int = 300) -> VecNormalize:
    wrapper.reset()
    for _ in range(steps):
        wrapper.step(np.zeros((wrapper.num_envs, 1), dtype=np.float32))
    return wrapper


@pytest.mark.parametrize("n_active", [1, 5])
def test_reward_scale_does_not_drift_with_the_empty_share(n_active):
    # discounted return of an active slot earning 1 per step converges to 1 / (1 - gamma) = 10 at gamma 0.9
    ours = run(ActiveVecNormalize(SlotsEnv(10, n_active), active_index=2, norm_obs=False, gamma=0.9))
    plain = run(VecNormalize(SlotsEnv(10, n_active), norm_obs=False, gamma=0.9))
    assert ours.ret_rms.mean == pytest.approx(10.0, rel=0.1)
    # SB3's wrapper averages the empty slots' zeros in: its mean return scales with the active share
    assert plain.ret_rms.mean == pytest.approx(10.0 * n_active / 10, rel=0.15)


def test_active_flag_is_not_normalised_and_obs_stats_use_active_rows():
    env = ActiveVecNormalize(SlotsEnv(10, 3), active_index=2, norm_obs=True, norm_reward=False)
    obs = env.reset()
    for _ in range(200):
        obs, *_ = env.step(np.zeros((10, 1), dtype=np.float32))
    np.testing.assert_array_equal(obs[:, 2], [1, 1, 1, 0, 0, 0, 0, 0, 0, 0])
    assert env.obs_rms.mean[0] == pytest.approx(5.0, abs=0.3)  # the active rows' mean, not diluted by zeros
    plain = VecNormalize(SlotsEnv(10, 3), norm_obs=True, norm_reward=False)
    run(plain, 200)
    assert plain.obs_rms.mean[0] < 2.5


def test_bad_active_index():
    with pytest.raises(ValueError, match="active_index=7 is invalid"):
        ActiveVecNormalize(SlotsEnv(4, 1), active_index=7)


def test_save_load_roundtrip(tmp_path):
    env = run(ActiveVecNormalize(SlotsEnv(6, 2), active_index=2, gamma=0.9), 50)
    env.save(str(tmp_path / "vn.pkl"))
    loaded = VecNormalize.load(str(tmp_path / "vn.pkl"), SlotsEnv(6, 2))
    assert isinstance(loaded, ActiveVecNormalize) and loaded.active_index == 2
    assert loaded.ret_rms.mean == pytest.approx(env.ret_rms.mean)


class DictSlotsEnv(SlotsEnv):
    """:class:`SlotsEnv` observed as MRMELVecEnv observes with soft gating: ``{"observation", "nominal"}``."""

    def __init__(self, n: int = 10, n_active: int = 2) -> None:
        super().__init__(n, n_active)
        self.observation_space = spaces.Dict(
            {"observation": self.observation_space, "nominal": spaces.Box(-np.inf, np.inf, (2,), np.float32)}
        )

    def _obs(self):
        flat = super()._obs()
        return {"observation": flat, "nominal": flat[:, :2] * 2.0}


def test_dict_observations_use_the_active_key():
    # soft gating appends the experts' nominal actions: the observation becomes a Dict
    env = ActiveVecNormalize(DictSlotsEnv(10, 3), active_index=2, norm_obs=True, gamma=0.9)
    obs = env.reset()
    for _ in range(300):
        obs, *_ = env.step(np.zeros((10, 1), dtype=np.float32))
    np.testing.assert_array_equal(obs["observation"][:, 2], [1, 1, 1, 0, 0, 0, 0, 0, 0, 0])
    assert env.obs_rms["observation"].mean[0] == pytest.approx(5.0, abs=0.3)  # active rows only
    assert env.obs_rms["nominal"].mean[0] == pytest.approx(10.0, abs=0.6)
    assert env.ret_rms.mean == pytest.approx(10.0, rel=0.1)
    with pytest.raises(ValueError, match=r"active_key='obs' is not a key of \['nominal', 'observation'\]"):
        ActiveVecNormalize(DictSlotsEnv(4, 1), active_index=2, active_key="obs")
