"""MRMELVecEnv: mixing, clipping, bounds, appended observations, VecNormalize and SubprocVecEnv."""

from __future__ import annotations

import warnings
from functools import partial
from typing import Any

import numpy as np
import pytest
import torch as th
from helpers_envs import PointMassEnv, RecordingExpert, make_point_mass
from stable_baselines3 import PPO
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecFrameStack, VecMonitor, VecNormalize

from mrmel_sb3 import ConstantExpert, MRMELActionSpace, MRMELPolicy, MRMELVecEnv, ZeroExpert, find_mrmel_wrapper
from mrmel_sb3.experts import is_hand_over
from mrmel_sb3.vec_env import ExpertUsageStats


def applied_actions(infos: list[dict]) -> np.ndarray:
    return np.stack([info["applied_action"] for info in infos])


def random_flat_actions(space: MRMELActionSpace, n: int, rng: np.random.Generator, scale: float = 4.0) -> np.ndarray:
    residual = rng.normal(0.0, scale, size=(n, space.residual_dim)).astype(np.float32)
    expert = rng.integers(0, space.n_experts, size=n)
    return space.from_dict({"residual": residual, "expert": expert})


def test_default_residual_bounds_are_half_the_inner_range(mrmel_2d: MRMELVecEnv) -> None:
    np.testing.assert_array_equal(mrmel_2d.residual_low, [-1.0, -2.5])
    np.testing.assert_array_equal(mrmel_2d.residual_high, [1.0, 2.5])
    space = mrmel_2d.action_space
    assert isinstance(space, MRMELActionSpace)
    assert (space.residual_dim, space.n_experts, space.expert_names) == (2, 3, ("p_ctrl", "const", "zero"))
    np.testing.assert_array_equal(space.low, [-1.0, -2.5, 0, 0, 0])
    np.testing.assert_array_equal(space.high, [1.0, 2.5, 1, 1, 1])
    assert mrmel_2d.observation_space is mrmel_2d.venv.observation_space  # nothing appended


@pytest.mark.parametrize(
    ("bounds", "low", "high"),
    [
        (0.3, [-0.3, -0.3], [0.3, 0.3]),
        ((-0.2, 0.5), [-0.2, -0.2], [0.5, 0.5]),
        (([-0.1, -1.0], [0.2, 2.0]), [-0.1, -1.0], [0.2, 2.0]),
        ((np.array([-0.1, -1.0]), 1.5), [-0.1, -1.0], [1.5, 1.5]),
    ],
)
def test_residual_bounds_forms(point_vec_2d: DummyVecEnv, experts_2d: list, bounds: Any, low: list, high: list) -> None:
    env = MRMELVecEnv(point_vec_2d, experts_2d, residual_bounds=bounds)
    np.testing.assert_allclose(env.residual_low, low)
    np.testing.assert_allclose(env.residual_high, high)
    np.testing.assert_allclose(env.action_space.low[:2], low)
    np.testing.assert_allclose(env.action_space.high[:2], high)


@pytest.mark.parametrize("bounds", [None, 0.3, ([-0.1, -1.0], [0.2, 2.0])])
def test_applied_action_is_clip_of_nominal_plus_clipped_residual(
    point_vec_2d: DummyVecEnv, experts_2d: list, bounds: Any
) -> None:
    env = MRMELVecEnv(point_vec_2d, experts_2d, residual_bounds=bounds)
    rng = np.random.default_rng(0)
    env.reset()
    inner_low, inner_high = point_vec_2d.action_space.low, point_vec_2d.action_space.high
    clipped_some = False
    for _ in range(30):
        nominal = env.nominal_actions.copy()
        actions = random_flat_actions(env.action_space, env.num_envs, rng)
        expert = actions[:, 2:].argmax(axis=1)
        residual = np.clip(actions[:, :2], env.residual_low, env.residual_high)
        expected = np.clip(nominal[np.arange(2), expert] + residual, inner_low, inner_high)
        clipped_some |= bool(np.any(residual != actions[:, :2]))
        _, _, _, infos = env.step(actions)
        np.testing.assert_allclose(applied_actions(infos), expected, rtol=0, atol=1e-6)
        np.testing.assert_allclose(env.last_applied_action, expected, rtol=0, atol=1e-6)
        np.testing.assert_array_equal(env.last_residual, residual)
        np.testing.assert_array_equal(env.last_expert, expert)
        assert [info["mrmel_expert"] for info in infos] == expert.tolist()
    assert clipped_some


def test_sb3_clipping_then_wrapper_never_touches_the_one_hot(mrmel_2d: MRMELVecEnv) -> None:
    space = mrmel_2d.action_space
    rng = np.random.default_rng(1)
    mrmel_2d.reset()
    for _ in range(20):
        actions = random_flat_actions(space, 2, rng, scale=20.0)
        clipped = np.clip(actions, space.low, space.high)  # what SB3 does before env.step
        np.testing.assert_array_equal(clipped[:, 2:], actions[:, 2:])
        mrmel_2d.step(clipped)
        np.testing.assert_array_equal(mrmel_2d.last_expert, actions[:, 2:].argmax(axis=1))


def test_dict_actions_are_accepted(point_vec_1d: DummyVecEnv) -> None:
    env = MRMELVecEnv(point_vec_1d, [ConstantExpert(0.5, name="half"), ConstantExpert(-0.25, name="neg")])
    env.reset()
    _, _, _, infos = env.step({"residual": np.array([[0.1], [-0.2]], dtype=np.float32), "expert": np.array([1, 0])})
    np.testing.assert_allclose(applied_actions(infos), [[-0.15], [0.3]], atol=1e-6)
    np.testing.assert_array_equal(env.last_expert, [1, 0])
    assert [info["mrmel_expert"] for info in infos] == [1, 0]
    _, _, _, flat_infos = env.step(np.array([[0.1, 0, 1], [-0.2, 1, 0]], dtype=np.float32))
    np.testing.assert_allclose(applied_actions(flat_infos), applied_actions(infos), atol=1e-6)


def test_append_nominal_actions_in_expert_order(point_vec_2d: DummyVecEnv, experts_2d: list) -> None:
    env = MRMELVecEnv(point_vec_2d, experts_2d, append_nominal_actions=True)
    assert list(env.observation_space.spaces) == ["observation", "nominal_actions"]
    assert env.observation_space["nominal_actions"].shape == (6,)
    obs = env.reset()
    rng = np.random.default_rng(2)
    for _ in range(12):
        raw = obs["observation"]
        np.testing.assert_array_equal(raw, env.raw_observation)
        nominal = obs["nominal_actions"]
        assert nominal.shape == (2, 6)
        # Flattened expert-major: [expert0 (d) | expert1 (d) | expert2 (d)].
        np.testing.assert_allclose(nominal[:, 0:2], 0.5 * (raw[:, 2:] - raw[:, :2]), atol=1e-6)
        np.testing.assert_array_equal(nominal[:, 2:4], [[0.5, -1.5], [0.5, -1.5]])
        np.testing.assert_array_equal(nominal[:, 4:6], np.zeros((2, 2)))
        np.testing.assert_array_equal(nominal.reshape(2, 3, 2), env.nominal_actions)
        obs, _, _, _ = env.step(random_flat_actions(env.action_space, 2, rng))


def test_terminal_observation_is_augmented(point_vec_1d: DummyVecEnv, experts_1d: list) -> None:
    env = MRMELVecEnv(point_vec_1d, experts_1d, append_nominal_actions=True, append_expert_mask=True)
    env.reset()
    action = np.array([[0.2, 0, 1, 0]] * 2, dtype=np.float32)
    for step in range(10):
        obs, _, dones, infos = env.step(action)
        if step < 9:
            assert not dones.any()
    assert dones.all()  # truncated after 10 steps
    for i, info in enumerate(infos):
        assert info["TimeLimit.truncated"]
        terminal = info["terminal_observation"]
        assert set(terminal) == {"observation", "nominal_actions", "expert_mask"}
        np.testing.assert_array_equal(terminal["observation"], info["raw_obs"])
        raw = terminal["observation"]
        np.testing.assert_allclose(terminal["nominal_actions"], [0.5 * (raw[1] - raw[0]), 0.7, 0.0], atol=1e-6)
        np.testing.assert_array_equal(terminal["expert_mask"], [1, 1, 1])
        assert terminal["nominal_actions"].shape == (3,)
        # The new (reset) observation differs from the terminal one.
        assert not np.array_equal(obs["observation"][i], raw)


def test_terminal_observation_untouched_without_augmentation(mrmel_1d: MRMELVecEnv) -> None:
    mrmel_1d.reset()
    for _ in range(10):
        _, _, dones, infos = mrmel_1d.step(np.array([[0.0, 1, 0, 0]] * 2, dtype=np.float32))
    assert dones.all()
    assert isinstance(infos[0]["terminal_observation"], np.ndarray)
    np.testing.assert_array_equal(infos[0]["terminal_observation"], infos[0]["raw_obs"])


def test_inner_dict_observation(dict_point_vec: DummyVecEnv) -> None:
    expert = RecordingExpert("p_ctrl")
    env = MRMELVecEnv(dict_point_vec, [expert, ZeroExpert()], append_nominal_actions=True, append_expert_mask=True)
    assert list(env.observation_space.spaces) == ["position", "target", "nominal_actions", "expert_mask"]
    obs = env.reset()
    assert isinstance(expert.seen[-1], dict) and set(expert.seen[-1]) == {"position", "target"}
    np.testing.assert_allclose(obs["nominal_actions"][:, 0], 0.5 * (obs["target"] - obs["position"])[:, 0])
    for _ in range(10):
        _, _, dones, infos = env.step(np.array([[0.1, 1, 0]] * 2, dtype=np.float32))
    assert dones.all()
    terminal = infos[0]["terminal_observation"]
    assert set(terminal) == {"position", "target", "nominal_actions", "expert_mask"}
    np.testing.assert_allclose(terminal["nominal_actions"], [0.5 * (terminal["target"] - terminal["position"])[0], 0])
    model = PPO(MRMELPolicy, env, n_steps=8, batch_size=16, n_epochs=1, device="cpu", policy_kwargs={"net_arch": [8]})
    model.learn(16)
    assert model.num_timesteps == 16


def test_experts_see_raw_observations_inside_vecnormalize(point_vec_1d: DummyVecEnv) -> None:
    expert = RecordingExpert("p_ctrl")
    mrmel = MRMELVecEnv(point_vec_1d, [expert, ZeroExpert()])
    env = VecNormalize(mrmel, norm_reward=False)
    assert find_mrmel_wrapper(env) is mrmel
    obs = env.reset()
    rng = np.random.default_rng(3)
    differs = False
    for _ in range(25):
        inner_raw = np.stack([e._obs() for e in point_vec_1d.envs])
        np.testing.assert_array_equal(expert.seen[-1], inner_raw)
        np.testing.assert_array_equal(env.get_original_obs(), inner_raw)
        np.testing.assert_allclose(obs, env.normalize_obs(inner_raw), atol=1e-6)
        differs |= not np.allclose(obs, inner_raw, atol=1e-2)
        obs, _, _, _ = env.step(random_flat_actions(mrmel.action_space, 2, rng))
    assert differs  # the policy really sees normalised observations


@pytest.mark.parametrize(
    ("wrap", "name"),
    [
        (lambda v: VecNormalize(v), "VecNormalize"),
        (lambda v: VecMonitor(VecNormalize(v, norm_reward=False)), "VecNormalize"),  # found under other wrappers
        (lambda v: VecFrameStack(v, n_stack=2), "VecFrameStack"),
    ],
)
def test_observation_wrappers_inside_are_refused(point_vec_1d: DummyVecEnv, wrap: Any, name: str) -> None:
    """Inside MRMELVecEnv they would hand the experts normalised or stacked observations, silently."""
    with pytest.raises(ValueError, match=rf"wrapped in {name}.*wrap {name} outside MRMELVecEnv") as err:
        MRMELVecEnv(wrap(point_vec_1d), [ZeroExpert()])
    assert "\n" not in str(err.value)


def test_reward_only_vecnormalize_inside_is_accepted(point_vec_1d: DummyVecEnv) -> None:
    expert = RecordingExpert("p_ctrl")
    env = MRMELVecEnv(VecNormalize(point_vec_1d, norm_obs=False), [expert])
    env.reset()
    np.testing.assert_array_equal(expert.seen[-1], np.stack([e._obs() for e in point_vec_1d.envs]))


def test_vecnormalize_with_dict_obs_keeps_nominals_and_mask_raw(point_vec_1d: DummyVecEnv) -> None:
    expert = RecordingExpert("p_ctrl")
    mrmel = MRMELVecEnv(
        point_vec_1d, [expert, ConstantExpert(0.7, name="c07")], append_nominal_actions=True, append_expert_mask=True
    )
    env = VecMonitor(VecNormalize(mrmel, norm_obs_keys=["observation"], norm_reward=False))
    assert find_mrmel_wrapper(env) is mrmel
    model = PPO(MRMELPolicy, env, n_steps=16, batch_size=32, n_epochs=1, device="cpu", policy_kwargs={"net_arch": [8]})
    model.learn(32)
    obs = env.reset()
    for _ in range(5):
        inner_raw = np.stack([e._obs() for e in point_vec_1d.envs])
        np.testing.assert_array_equal(expert.seen[-1], inner_raw)
        np.testing.assert_allclose(obs["nominal_actions"][:, 0], 0.5 * (inner_raw[:, 1] - inner_raw[:, 0]), atol=1e-6)
        np.testing.assert_array_equal(obs["nominal_actions"][:, 1], np.float32([0.7, 0.7]))
        np.testing.assert_array_equal(obs["expert_mask"], np.ones((2, 2)))
        assert not np.allclose(obs["observation"], inner_raw, atol=1e-2)
        actions, _ = model.predict(obs)
        obs, _, _, _ = env.step(actions)


def test_over_subprocvecenv() -> None:
    venv = SubprocVecEnv([partial(make_point_mass, 1, seed) for seed in (1, 2)], start_method="spawn")
    try:
        expert = RecordingExpert("p_ctrl")
        env = MRMELVecEnv(venv, [expert, ConstantExpert(0.7, name="c07"), ZeroExpert()])
        model = PPO(
            MRMELPolicy, env, n_steps=8, batch_size=16, n_epochs=1, device="cpu", policy_kwargs={"net_arch": [8]}
        )
        model.learn(16)
        assert model.num_timesteps == 16
        obs = env.reset()
        for _ in range(5):
            nominal = env.nominal_actions.copy()
            actions, _ = model.predict(obs, deterministic=False)
            actions = np.clip(actions, env.action_space.low, env.action_space.high)
            expert_idx = actions[:, 1:].argmax(axis=1)
            expected = np.clip(nominal[np.arange(2), expert_idx] + actions[:, :1], -1, 1)
            obs, _, _, infos = env.step(actions)
            np.testing.assert_allclose(applied_actions(infos), expected, atol=1e-6)
            assert [info["mrmel_expert"] for info in infos] == expert_idx.tolist()
            np.testing.assert_array_equal(expert.seen[-1], obs)
    finally:
        venv.close()


def test_soft_gating_wrapper_mixes_nominals(point_vec_1d: DummyVecEnv) -> None:
    experts = [ConstantExpert(0.8, name="up"), ConstantExpert(-0.4, name="down")]
    env = MRMELVecEnv(point_vec_1d, experts, gating="soft", residual_bounds=0.1)
    assert env.mixer.append_nominal_actions and "nominal_actions" in env.observation_space.spaces
    np.testing.assert_array_equal(env.action_space.low[:1], [-1.0])  # head = final action, inner bounds
    env.reset()
    # weights (3, 1) -> normalised (0.75, 0.25): mixture 0.5; head 0.9 -> residual clipped to 0.1
    _, _, _, infos = env.step(np.array([[0.9, 3.0, 1.0], [0.0, 0.0, 1.0]], dtype=np.float32))
    np.testing.assert_allclose(applied_actions(infos), [[0.6], [-0.3]], atol=1e-6)
    np.testing.assert_allclose(env.last_residual, [[0.1], [0.1]], atol=1e-6)
    np.testing.assert_array_equal(env.last_expert, [0, 1])
    usage = env.expert_usage()
    assert usage["expert_share/up"] == pytest.approx(0.375) and usage["expert_share/down"] == pytest.approx(0.625)


def test_expert_mask_from_available(point_vec_1d: DummyVecEnv) -> None:
    from mrmel_sb3 import FunctionExpert

    gated = FunctionExpert(
        "right_only", lambda o: np.ones(len(o), np.float32), available_fn=lambda o: o[:, 0] > 0.0
    )  # 1-d return of shape (n,) is accepted for d = 1
    env = MRMELVecEnv(point_vec_1d, [gated, ZeroExpert()], append_expert_mask=True)
    obs = env.reset()
    np.testing.assert_array_equal(obs["expert_mask"][:, 0], (obs["observation"][:, 0] > 0).astype(np.float32))
    np.testing.assert_array_equal(obs["expert_mask"][:, 1], [1, 1])
    np.testing.assert_array_equal(env.nominal_actions[:, 0, 0], [1, 1])
    assert obs["expert_mask"].dtype == np.float32


def test_active_key_counts_only_active_envs(active_vec: DummyVecEnv) -> None:
    env = MRMELVecEnv(active_vec, [ConstantExpert(0.7, name="c07"), ZeroExpert()], active_key=2)
    obs = env.reset()
    n_active = 0
    for _ in range(20):
        n_active += int((obs[:, 2] > 0.5).sum())
        obs, _, _, _ = env.step(np.array([[0.0, 1, 0]] * 3, dtype=np.float32))
    usage = env.expert_usage()
    assert 0 < n_active < 60
    assert usage["samples"] == n_active
    assert usage["expert_share/c07"] == 1.0 and usage["nominal_mean/c07"] == pytest.approx(0.7)
    env.reset_expert_usage()
    assert env.expert_usage() == {}


def test_expert_usage_stats_summary() -> None:
    stats = ExpertUsageStats(("a", "b"), action_dim=2)
    assert stats.summary() == {}
    stats.update(
        weights=np.array([[1.0, 0.0], [0.0, 1.0], [1.0, 0.0]]),
        nominal=np.array([[[1.0, 3.0], [0.0, 0.0]]] * 3),
        residual=np.array([[0.5, -0.5], [1.0, 1.0], [0.0, -2.0]]),
    )
    out = stats.summary()
    assert out["expert_share/a"] == pytest.approx(2 / 3) and out["expert_share/b"] == pytest.approx(1 / 3)
    assert out["nominal_mean/a"] == pytest.approx(2.0) and out["nominal_mean/b"] == 0.0
    assert out["residual_abs_mean"] == pytest.approx((0.5 + 1.0 + 1.0) / 3)
    assert out["samples"] == 3.0


def test_expert_reset_hook_and_step_before_reset(point_vec_1d: DummyVecEnv) -> None:
    class Stateful(ZeroExpert):
        def __init__(self) -> None:
            super().__init__(1, "stateful")
            self.resets: list[int] = []

        def reset(self, n_envs: int) -> None:
            self.resets.append(n_envs)

    expert = Stateful()
    env = MRMELVecEnv(point_vec_1d, [expert])
    with pytest.raises(RuntimeError, match="before reset"):
        env.step(np.zeros((2, 2), dtype=np.float32))
    with pytest.raises(RuntimeError, match="reset"):
        _ = env.nominal_actions
    env.reset()
    assert expert.resets == [2]


def test_find_mrmel_wrapper_none_for_plain_env() -> None:
    assert find_mrmel_wrapper(DummyVecEnv([lambda: PointMassEnv()])) is None
    assert find_mrmel_wrapper(None) is None


class EpisodeClockExpert(ZeroExpert):
    """Zero expert counting steps per env; ``reset_envs`` restarts the count of finished envs."""

    def __init__(self) -> None:
        super().__init__(1, "clock")
        self.t = np.zeros(0, dtype=int)
        self.seen: list[list[int]] = []
        self.reset_calls: list[list[int]] = []
        self.full_resets: list[int] = []

    def reset(self, n_envs: int) -> None:
        self.full_resets.append(n_envs)
        self.t = np.zeros(n_envs, dtype=int)

    def reset_envs(self, indices: np.ndarray) -> None:
        self.reset_calls.append(indices.tolist())
        self.t[indices] = 0

    def act(self, obs: np.ndarray) -> np.ndarray:
        self.seen.append(self.t.tolist())
        self.t = self.t + 1
        return super().act(obs)


def test_reset_envs_hook_on_auto_reset() -> None:
    venv = DummyVecEnv([lambda: PointMassEnv(max_steps=3), lambda: PointMassEnv(max_steps=5)])
    clock = EpisodeClockExpert()
    env = MRMELVecEnv(venv, [clock])
    env.reset()
    for _ in range(10):
        env.step(np.array([[0.0, 1.0]] * 2, dtype=np.float32))
    assert clock.full_resets == [2]
    # Env 0 ends at steps 3, 6, 9; env 1 at step 5 and 10; both at once never.
    assert clock.reset_calls == [[0], [1], [0], [0], [1]]
    # The first observation of every episode is seen with a restarted clock.
    assert [row[0] for row in clock.seen] == [0, 1, 2, 0, 1, 2, 0, 1, 2, 0, 1]
    assert [row[1] for row in clock.seen] == [0, 1, 2, 3, 4, 0, 1, 2, 3, 4, 0]


def test_available_without_mask_warns(point_vec_1d: DummyVecEnv) -> None:
    from helpers_envs import ThresholdAvailableExpert

    gated = ThresholdAvailableExpert("gated", 0.5)
    with pytest.warns(UserWarning, match=r"experts \['gated'\] define available\(\) but append_expert_mask=False"):
        MRMELVecEnv(point_vec_1d, [gated, ZeroExpert()])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        MRMELVecEnv(point_vec_1d, [gated, ZeroExpert()], append_expert_mask=True)


def test_experts_on_active_only_give_the_same_actions_for_active_envs():
    """Experts asked about the active slots only: same nominal actions there, zeros elsewhere, fewer rows."""
    from helpers_envs import ActiveFlagEnv
    from stable_baselines3.common.vec_env import DummyVecEnv

    from mrmel_sb3 import FunctionExpert

    seen: list[int] = []

    def position(obs):
        seen.append(len(obs))
        return obs[:, :1] * 0.5

    def make(active_only: bool) -> MRMELVecEnv:
        venv = DummyVecEnv([lambda i=i: ActiveFlagEnv(episode_length=4, offset=i) for i in range(6)])
        venv.seed(0)
        return MRMELVecEnv(venv, [FunctionExpert("pos", position)], active_key=2, experts_on_active_only=active_only)

    full, lean = make(False), make(True)
    full.reset()
    lean.reset()
    rng = np.random.default_rng(0)
    for _ in range(12):
        seen.clear()
        active = lean._active()
        np.testing.assert_array_equal(lean.nominal_actions[active], full.nominal_actions[active])
        assert (lean.nominal_actions[~active] == 0).all()
        actions = rng.uniform(-1, 1, (6, 2)).astype(np.float32)
        actions[:, 1] = 1.0  # one-hot of the single expert
        full.step(actions)
        lean.step(actions)
        assert seen[0] == 6 and seen[1] == int(lean._active().sum())


# Evaluation equals training: MRMELController vs MRMELVecEnv -----------------------------------------
@pytest.mark.parametrize("normalize", [False, True], ids=["raw", "vecnormalize"])
@pytest.mark.parametrize("gating", ["hard", "soft"])
def test_controller_applies_what_the_vec_env_applies(gating: str, normalize: bool) -> None:
    """The same model on the same raw observations: ``MRMELController`` (behind every evaluation number)
    sends the task exactly the actions ``MRMELVecEnv`` sends it in training (deterministic policy)."""
    from mrmel_sb3 import ExpertMixer, MRMELController

    def experts() -> list[Any]:
        return [RecordingExpert("p_ctrl", dim=2), ConstantExpert([0.5, -1.5], name="const"), ZeroExpert(2)]

    inner = DummyVecEnv([lambda: PointMassEnv(dim=2, action_low=[-1.0, -2.0], action_high=[1.0, 3.0])] * 4)
    inner.seed(3)
    mixed = MRMELVecEnv(inner, experts(), gating=gating, residual_bounds=0.8)
    env = VecNormalize(mixed, norm_obs_keys=["observation"] if gating == "soft" else None) if normalize else mixed
    model = PPO(
        MRMELPolicy, env, n_steps=8, batch_size=16, n_epochs=1, seed=0, device="cpu", policy_kwargs={"net_arch": [16]}
    )
    model.learn(32)  # VecNormalize statistics that are not the identity
    with th.no_grad():  # a head whose most likely expert and residual vary with the observation
        model.policy.action_net.weight.normal_(0.0, 0.3, generator=th.Generator().manual_seed(0))
    mixer = ExpertMixer(experts(), inner.action_space, inner.observation_space, residual_bounds=0.8, gating=gating)
    controller = MRMELController(model, mixer, deterministic=True, vec_normalize=env if normalize else None)
    if normalize:
        env.training = False  # frozen statistics: the controller normalises with the same ones
    obs = env.reset()
    chosen, mixtures = set(), 0
    for _ in range(12):
        raw = mixed.raw_observation.copy()
        actions, _ = model.predict(obs, deterministic=True)
        obs, _, _, infos = env.step(actions)
        expected = applied_actions(infos)  # what the inner env received in training
        np.testing.assert_array_equal(mixed.last_applied_action, expected)
        np.testing.assert_array_equal(controller(raw), expected)
        np.testing.assert_array_equal(controller.last.expert, mixed.last_expert)
        chosen |= set(mixed.last_expert.tolist())
        mixtures += int(((controller.last.weights > 0.05) & (controller.last.weights < 0.95)).any())
    if gating == "hard":
        assert len(chosen) >= 2, chosen  # not a trivial policy that always picks one expert
    else:
        assert mixtures > 0  # the gate blends experts (not a one-hot in disguise)


@pytest.mark.parametrize("gating", ["hard", "soft"])
def test_controller_residual_scale_ablation(gating: str) -> None:
    """``residual_scale=0`` applies the chosen (hard) or blended (soft) nominal alone, with the same gate;
    ``0.5`` applies half the residual; a negative scale is refused."""
    from mrmel_sb3 import ExpertMixer, MRMELController

    experts = [ConstantExpert([0.5, -1.5], name="const"), ZeroExpert(2)]
    inner = DummyVecEnv([lambda: PointMassEnv(dim=2, action_low=[-1.0, -2.0], action_high=[1.0, 3.0])] * 4)
    env = MRMELVecEnv(inner, experts, gating=gating, residual_bounds=0.8)
    model = PPO(MRMELPolicy, env, n_steps=8, seed=0, device="cpu", policy_kwargs={"net_arch": [16]})
    with th.no_grad():
        model.policy.action_net.weight.normal_(0.0, 0.3, generator=th.Generator().manual_seed(0))
        model.policy.action_net.bias.fill_(0.2)  # a residual far from zero
    mixer = ExpertMixer(experts, inner.action_space, inner.observation_space, residual_bounds=0.8, gating=gating)
    full, none, half = (MRMELController(model, mixer, residual_scale=s) for s in (1.0, 0.0, 0.5))
    env.reset()
    raw = env.raw_observation
    a_full, a_none = full(raw), none(raw)
    half(raw)
    np.testing.assert_array_equal(none.last.expert, full.last.expert)
    np.testing.assert_allclose(a_none, np.clip(full.last.nominal, inner.action_space.low, inner.action_space.high))
    assert np.abs(a_full - a_none).max() > 0.05  # the residual mattered, so the ablation changed something
    np.testing.assert_allclose(half.last.residual, 0.5 * full.last.residual, rtol=1e-6)
    with pytest.raises(ValueError, match=r"residual_scale=-1.0 is invalid; must be finite and >= 0"):
        MRMELController(model, mixer, residual_scale=-1.0)


# Experts that hand the step over to the task's own controller ----------------------------------------
class HandOverExpert(ConstantExpert):
    """Estimates 0.3 but, when chosen, leaves the step to the task (``hands_over``)."""

    hands_over = True


class HandOverPointEnv(DummyVecEnv):
    """A DummyVecEnv whose task drives itself (action 0) where it receives :data:`~mrmel_sb3.experts.HAND_OVER`."""

    accepts_handover = True

    def step_async(self, actions: np.ndarray) -> None:
        self.received = np.array(actions, dtype=np.float32)
        super().step_async(np.where(is_hand_over(self.received), 0.0, self.received))


def test_a_chosen_hand_over_expert_sends_the_hand_over_and_no_residual() -> None:
    inner = HandOverPointEnv([lambda: PointMassEnv(dim=1)] * 3)
    env = MRMELVecEnv(inner, [ConstantExpert(0.5, name="c05"), HandOverExpert(0.3, name="task")])
    np.testing.assert_array_equal(env.mixer.hands_over, [False, True])
    obs = env.reset()
    assert np.all(np.isfinite(obs))
    # env 0 takes the constant, envs 1 and 2 hand over, all with residual 0.2
    env.step(np.array([[0.2, 1.0, 0.0], [0.2, 0.0, 1.0], [0.2, 0.0, 1.0]], dtype=np.float32))
    np.testing.assert_allclose(inner.received[0], [0.7])
    assert is_hand_over(inner.received[1:]).all()
    np.testing.assert_allclose(env.last_residual[:, 0], [0.2, 0.0, 0.0], rtol=1e-6)
    assert env.stats.summary()["residual_abs_mean"] == pytest.approx(0.2 / 3)
    # the nominal the policy would see for the hand-over expert is its finite estimate
    nominal, _ = env.mixer.evaluate(obs)
    np.testing.assert_allclose(nominal[:, 1, 0], 0.3)


def test_hand_over_needs_an_accepting_env_and_hard_gating(point_vec_1d: DummyVecEnv) -> None:
    with pytest.raises(ValueError, match=r"experts \['task'\] hand the step over.*DummyVecEnv does not accept"):
        MRMELVecEnv(point_vec_1d, [ZeroExpert(1), HandOverExpert(0.3, name="task")])
    inner = HandOverPointEnv([lambda: PointMassEnv(dim=1)] * 2)
    with pytest.raises(ValueError, match=r"gating='soft' cannot weigh.*use gating='hard'"):
        MRMELVecEnv(inner, [ZeroExpert(1), HandOverExpert(0.3, name="task")], gating="soft")
    # an accepting env seen through another wrapper is found
    MRMELVecEnv(VecMonitor(inner), [ZeroExpert(1), HandOverExpert(0.3, name="task")])


def test_controller_hands_over_like_the_vec_env() -> None:
    from mrmel_sb3 import ExpertMixer, MRMELController

    def experts() -> list[Any]:
        return [ConstantExpert([0.5, -0.5], name="c05"), HandOverExpert([0.3, 0.3], name="task")]

    inner = HandOverPointEnv([lambda: PointMassEnv(dim=2)] * 8)
    mixed = MRMELVecEnv(inner, experts())
    model = PPO(
        MRMELPolicy, mixed, n_steps=8, batch_size=16, n_epochs=1, seed=0, device="cpu", policy_kwargs={"net_arch": [16]}
    )
    obs = mixed.reset()
    with th.no_grad():  # a gate that varies with the observation, centred so that both experts are chosen
        model.policy.action_net.weight.normal_(0.0, 2.0, generator=th.Generator().manual_seed(1))
        probs = model.policy.expert_probabilities(model.policy.obs_to_tensor(obs)[0])
        model.policy.action_net.bias[-1] -= th.log(probs[:, 1] / probs[:, 0]).median()
    mixer = ExpertMixer(experts(), inner.action_space, inner.observation_space)
    controller = MRMELController(model, mixer)
    assert controller.hands_over
    handed = 0
    for _ in range(20):
        raw = mixed.raw_observation.copy()
        actions, _ = model.predict(obs, deterministic=True)
        obs, _, _, _ = mixed.step(actions)
        np.testing.assert_array_equal(controller(raw), inner.received)  # NaN where handed over, equal elsewhere
        handed += int(is_hand_over(inner.received).all(axis=1).sum())
    assert 0 < handed < 160
