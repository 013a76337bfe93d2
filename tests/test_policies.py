"""MRMELPolicy with plain SB3 PPO / A2C: construction, SB3 options, predict, entropy weights, log-probs."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
import torch as th
from helpers_envs import EnvIndexAvailableExpert, PointMassEnv, RecordingExpert, TargetBanditEnv
from stable_baselines3 import A2C, PPO
from stable_baselines3.common.policies import ActorCriticPolicy
from stable_baselines3.common.vec_env import DummyVecEnv
from torch import nn

from mrmel_sb3 import ConstantExpert, MRMELPolicy, MRMELVecEnv, ZeroExpert


def collect(model: Any) -> None:
    """One rollout with PPO/A2C's own collect_rollouts, no training."""
    _, callback = model._setup_learn(model.n_steps * model.n_envs, callback=None)
    model.collect_rollouts(model.env, callback, model.rollout_buffer, model.n_steps)


def head_outputs(policy: MRMELPolicy, obs: Any) -> th.Tensor:
    obs_t = policy.obs_to_tensor(obs)[0]
    with th.no_grad():
        features = policy.extract_features(obs_t, policy.pi_features_extractor)
        return policy.action_net(policy.mlp_extractor.forward_actor(features))


def params_vector(policy: MRMELPolicy) -> th.Tensor:
    return th.cat([p.detach().flatten().clone() for p in policy.parameters()])


@pytest.mark.parametrize("algo", [PPO, A2C])
def test_trains_without_policy_kwargs(algo: type, mrmel_2d: MRMELVecEnv) -> None:
    model = algo(MRMELPolicy, mrmel_2d, n_steps=8, seed=0, device="cpu")
    policy = model.policy
    assert isinstance(policy, MRMELPolicy)
    assert (policy.residual_dim, policy.n_experts, policy.gating) == (2, 3, "hard")
    assert policy.action_net.out_features == 2 + 3
    assert policy.log_std.shape == (2,)
    # The optimiser was rebuilt over the trimmed log_std.
    optimised = {id(p) for group in policy.optimizer.param_groups for p in group["params"]}
    assert id(policy.log_std) in optimised
    assert optimised == {id(p) for p in policy.parameters()}
    before = params_vector(policy)
    model.learn(32)
    assert model.num_timesteps >= 32
    after = params_vector(model.policy)
    assert not th.equal(before, after)
    assert th.all(th.isfinite(after))


SB3_OPTIONS = [
    {"net_arch": {"pi": [16, 8], "vf": [4]}},
    {"net_arch": [12], "activation_fn": nn.ReLU},
    {"net_arch": [8], "share_features_extractor": False},
    {"net_arch": [8], "ortho_init": False},
    {"net_arch": [8], "log_std_init": -1.5},
]


@pytest.mark.parametrize("options", SB3_OPTIONS, ids=lambda o: ",".join(o))
def test_sb3_options_build_the_same_networks_as_sb3(options: dict[str, Any], mrmel_1d: MRMELVecEnv) -> None:
    """Same seed, same options: every network of MRMELPolicy equals SB3's ActorCriticPolicy's."""
    lr = lambda _: 1e-3  # noqa: E731
    th.manual_seed(123)
    ours = MRMELPolicy(mrmel_1d.observation_space, mrmel_1d.action_space, lr, **options)
    th.manual_seed(123)
    ref = ActorCriticPolicy(mrmel_1d.observation_space, mrmel_1d.action_space, lr, **options)
    ours_sd, ref_sd = ours.state_dict(), ref.state_dict()
    assert set(ours_sd) == set(ref_sd)
    for key, value in ref_sd.items():
        if key == "log_std":
            assert ours_sd[key].shape == (1,)
            th.testing.assert_close(ours_sd[key], value[:1])
        else:
            assert th.equal(ours_sd[key], value), key
    if "activation_fn" in options:
        assert any(isinstance(m, nn.ReLU) for m in ours.mlp_extractor.policy_net)
        assert not any(isinstance(m, nn.Tanh) for m in ours.mlp_extractor.modules())
    if options.get("share_features_extractor") is False:
        assert ours.pi_features_extractor is not ours.vf_features_extractor
    if "log_std_init" in options:
        assert th.all(ours.log_std == -1.5)
    if options.get("ortho_init") is False:
        # torch's default Linear init, not the 0.01-gain orthogonal head
        assert float(ours.action_net.weight.detach().abs().max()) > 0.05
    else:
        w = ours.action_net.weight.detach()
        th.testing.assert_close(w @ w.T, 1e-4 * th.eye(w.shape[0]), atol=1e-6, rtol=0)


@pytest.mark.parametrize("options", SB3_OPTIONS[1:4], ids=lambda o: ",".join(o))
def test_sb3_options_train(options: dict[str, Any], mrmel_1d: MRMELVecEnv, tiny_ppo_kwargs: dict) -> None:
    model = PPO(MRMELPolicy, mrmel_1d, policy_kwargs=options, **tiny_ppo_kwargs)
    before = params_vector(model.policy)
    model.learn(16)
    assert not th.equal(before, params_vector(model.policy))


def test_deterministic_predict_is_mean_residual_and_most_likely_expert(mrmel_2d: MRMELVecEnv) -> None:
    th.manual_seed(0)
    model = PPO(MRMELPolicy, mrmel_2d, policy_kwargs={"net_arch": [8], "ortho_init": False}, device="cpu")
    obs = np.random.default_rng(0).uniform(-5, 5, size=(64, 4)).astype(np.float32)
    head = head_outputs(model.policy, obs).numpy()
    actions, _ = model.predict(obs, deterministic=True)
    space = mrmel_2d.action_space
    np.testing.assert_allclose(actions[:, :2], np.clip(head[:, :2], space.low[:2], space.high[:2]), atol=1e-6)
    expected_expert = head[:, 2:].argmax(axis=1)
    np.testing.assert_array_equal(actions[:, 2:], np.eye(3, dtype=np.float32)[expected_expert])
    assert len(set(expected_expert.tolist())) > 1  # the check is not trivially about one expert
    again, _ = model.predict(obs, deterministic=True)
    np.testing.assert_array_equal(actions, again)
    stochastic, _ = model.predict(obs, deterministic=False)
    assert not np.array_equal(stochastic[:, :2], actions[:, :2])
    assert all(space.contains(a) for a in stochastic)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"use_sde": True}, "use_sde=True is not supported"),
        ({"policy_kwargs": {"squash_output": True}}, "squash_output=True is not supported"),
    ],
)
def test_sde_and_squash_refused(kwargs: dict, match: str, mrmel_1d: MRMELVecEnv) -> None:
    with pytest.raises(ValueError, match=match) as err:
        PPO(MRMELPolicy, mrmel_1d, device="cpu", **kwargs)
    assert "\n" not in str(err.value)


def test_separate_entropy_weights(mrmel_2d: MRMELVecEnv) -> None:
    w_r, w_e = 0.25, 3.0
    policies = {}
    for weights in ((1.0, 1.0), (w_r, w_e)):
        th.manual_seed(0)
        model = PPO(
            MRMELPolicy,
            mrmel_2d,
            device="cpu",
            policy_kwargs={"net_arch": [8], "residual_entropy_weight": weights[0], "expert_entropy_weight": weights[1]},
        )
        policies[weights] = model.policy
    policy = policies[(w_r, w_e)]
    assert (policy.residual_entropy_weight, policy.expert_entropy_weight) == (w_r, w_e)
    with th.no_grad():
        policy.log_std.copy_(th.tensor([-0.3, 0.4]))
    obs = np.random.default_rng(1).uniform(-5, 5, size=(16, 4)).astype(np.float32)
    obs_t = policy.obs_to_tensor(obs)[0]
    actions = th.as_tensor(
        mrmel_2d.action_space.from_dict({"residual": np.zeros((16, 2)), "expert": np.zeros(16, int)})
    )
    with th.no_grad():
        _, _, entropy = policy.evaluate_actions(obs_t, actions)
    logits = head_outputs(policy, obs)[:, 2:].double()
    h_cat = -(th.softmax(logits, 1) * th.log_softmax(logits, 1)).sum(1)
    h_n = sum(0.5 * math.log(2 * math.pi * math.e) + s for s in (-0.3, 0.4))
    th.testing.assert_close(entropy.double(), w_r * h_n + w_e * h_cat, rtol=1e-5, atol=1e-5)
    # Unit weights give the plain sum, i.e. the weights really change entropy().
    unit = policies[(1.0, 1.0)]
    with th.no_grad():
        unit.log_std.copy_(th.tensor([-0.3, 0.4]))
        _, _, unit_entropy = unit.evaluate_actions(obs_t, actions)
    th.testing.assert_close(unit_entropy.double(), h_n + h_cat, rtol=1e-5, atol=1e-5)
    assert not th.allclose(unit_entropy, entropy)


def _masked_env() -> MRMELVecEnv:
    venv = DummyVecEnv([lambda: PointMassEnv(dim=1) for _ in range(3)])
    venv.seed(0)
    experts = [
        EnvIndexAvailableExpert("only_env0", 0.5, (0,)),
        EnvIndexAvailableExpert("env0_env1", -0.5, (0, 1)),
        EnvIndexAvailableExpert("only_env0_too", 0.1, (0,)),
    ]
    return MRMELVecEnv(venv, experts, append_expert_mask=True)


def _round_trip_env(kind: str) -> MRMELVecEnv:
    venv = DummyVecEnv([lambda: PointMassEnv(dim=2 if kind == "2d" else 1, max_steps=5) for _ in range(2)])
    venv.seed(0)
    if kind == "masked":
        return _masked_env()
    if kind == "2d":
        return MRMELVecEnv(venv, [RecordingExpert("p", dim=2), ZeroExpert(2)])
    experts = [RecordingExpert("p"), ConstantExpert(0.7, name="c07"), ZeroExpert()]
    if kind == "soft":
        return MRMELVecEnv(venv, experts, gating="soft")
    if kind == "nominal":
        return MRMELVecEnv(venv, experts, append_nominal_actions=True, append_expert_mask=True)
    return MRMELVecEnv(venv, experts)


@pytest.mark.parametrize("algo", [PPO, A2C])
@pytest.mark.parametrize("kind", ["hard", "2d", "soft", "masked", "nominal"])
def test_log_prob_round_trip_through_rollout_buffer(algo: type, kind: str) -> None:
    env = _round_trip_env(kind)
    extra = {"batch_size": 16} if algo is PPO else {}
    model = algo(MRMELPolicy, env, n_steps=16, seed=0, device="cpu", policy_kwargs={"net_arch": [8]}, **extra)
    collect(model)
    buffer = model.rollout_buffer
    n = 0
    for batch in buffer.get(batch_size=None):
        with th.no_grad():
            _, log_prob, entropy = model.policy.evaluate_actions(batch.observations, batch.actions)
        th.testing.assert_close(log_prob, batch.old_log_prob, atol=1e-5, rtol=0)
        assert th.all(th.isfinite(entropy))
        n += len(batch.actions)
    assert n == 16 * env.num_envs
    # Stored actions are valid MRMEL actions (after SB3's clipping the tail is untouched).
    flat = buffer.actions.reshape(-1, env.action_space.shape[0])
    clipped = np.clip(flat, env.action_space.low, env.action_space.high)
    np.testing.assert_array_equal(clipped[:, env.action_space.expert_slice], flat[:, env.action_space.expert_slice])
    assert all(env.action_space.contains(a) for a in clipped)


def test_masked_experts_get_zero_probability_and_are_never_chosen() -> None:
    env = _masked_env()
    model = PPO(MRMELPolicy, env, n_steps=32, batch_size=32, seed=0, device="cpu", policy_kwargs={"net_arch": [8]})
    assert model.policy.expert_mask_key == "expert_mask"
    obs = env.reset()
    np.testing.assert_array_equal(obs["expert_mask"], [[1, 1, 1], [0, 1, 0], [0, 0, 0]])
    probs = model.policy.expert_probabilities(model.policy.obs_to_tensor(obs)[0]).numpy()
    assert probs[1, 0] == 0.0 and probs[1, 2] == 0.0 and probs[1, 1] == 1.0
    np.testing.assert_allclose(probs.sum(axis=1), 1.0, rtol=1e-6)
    assert np.all(probs[2] > 0.0)  # all masked -> left unmasked, still a distribution
    chosen: list[np.ndarray] = []
    for _ in range(100):
        actions, _ = model.predict(obs, deterministic=False)
        obs, _, _, infos = env.step(actions)
        chosen.append(np.array([info["mrmel_expert"] for info in infos]))
        np.testing.assert_array_equal(env.last_expert, chosen[-1])
    picks = np.stack(chosen)
    assert np.all(picks[:, 1] == 1)  # env 1 may only use expert 1
    assert set(np.unique(picks[:, 0])) == {0, 1, 2}
    assert set(np.unique(picks[:, 2])) == {0, 1, 2}


def test_policy_masking_can_be_disabled() -> None:
    env = _masked_env()
    model = PPO(MRMELPolicy, env, device="cpu", policy_kwargs={"net_arch": [8], "expert_mask_key": None})
    obs = env.reset()
    probs = model.policy.expert_probabilities(model.policy.obs_to_tensor(obs)[0]).numpy()
    assert np.all(probs > 0.0)


def test_soft_policy_mean_is_gated_nominal_plus_residual(mrmel_soft_1d: MRMELVecEnv) -> None:
    th.manual_seed(0)
    model = PPO(MRMELPolicy, mrmel_soft_1d, device="cpu", policy_kwargs={"net_arch": [8], "ortho_init": False})
    policy = model.policy
    assert policy.gating == "soft"
    obs = mrmel_soft_1d.reset()
    np.testing.assert_array_equal(obs["nominal_actions"].reshape(2, 3, 1), mrmel_soft_1d.nominal_actions)
    head = head_outputs(policy, obs)
    w = th.softmax(head[:, 1:], dim=1)
    nominal = th.as_tensor(obs["nominal_actions"]).reshape(2, 3, 1)
    expected_mean = head[:, :1] + (w[:, :, None] * nominal).sum(dim=1)
    with th.no_grad():
        dist = policy.get_distribution(policy.obs_to_tensor(obs)[0])
    th.testing.assert_close(dist.mean, expected_mean)
    actions, _ = model.predict(obs, deterministic=True)
    np.testing.assert_allclose(actions[:, :1], np.clip(expected_mean.numpy(), -1, 1), atol=1e-6)
    np.testing.assert_allclose(actions[:, 1:], w.numpy(), atol=1e-6)
    th.testing.assert_close(policy.expert_probabilities(policy.obs_to_tensor(obs)[0]), w)


def test_short_soft_ppo_run(mrmel_soft_1d: MRMELVecEnv, tiny_ppo_kwargs: dict) -> None:
    model = PPO(MRMELPolicy, mrmel_soft_1d, policy_kwargs={"net_arch": [8]}, **tiny_ppo_kwargs)
    before = params_vector(model.policy)
    model.learn(48)
    after = params_vector(model.policy)
    assert model.num_timesteps == 48
    assert th.all(th.isfinite(after)) and not th.equal(before, after)
    usage = mrmel_soft_1d.expert_usage()
    shares = [usage[f"expert_share/{name}"] for name in ("p_ctrl", "c07", "zero")]
    assert abs(sum(shares) - 1.0) < 1e-6 and all(0 < s < 1 for s in shares)  # soft weights, not one-hots


def test_soft_gate_is_trained_through_the_mean(mrmel_soft_1d: MRMELVecEnv) -> None:
    """With zero entropy bonus, the only gradient to the gate logits is through the Gaussian mean."""
    model = PPO(
        MRMELPolicy,
        mrmel_soft_1d,
        n_steps=16,
        batch_size=32,
        n_epochs=1,
        ent_coef=0.0,
        seed=0,
        device="cpu",
        policy_kwargs={"net_arch": [8]},
    )
    gate_before = model.policy.action_net.weight[1:].detach().clone()
    model.learn(32)
    gate_after = model.policy.action_net.weight[1:].detach()
    assert float((gate_after - gate_before).abs().max()) > 0.0


def test_expert_mask_key_must_exist(mrmel_1d: MRMELVecEnv) -> None:
    with pytest.raises(ValueError, match="expert_mask_key='mask' is not a key") as err:
        PPO(MRMELPolicy, mrmel_1d, device="cpu", policy_kwargs={"expert_mask_key": "mask"})
    assert "\n" not in str(err.value)


# The direction of the hybrid update ----------------------------------------------------------------
@pytest.mark.parametrize("gating", ["hard", "soft"])
def test_ppo_raises_the_better_experts_probability(gating: str) -> None:
    """A two-expert bandit: the applied action of expert ``good`` (0.8) earns about 0, that of ``bad``
    (−0.8) about −1.6 whatever the residual (±1). A few PPO updates must move the choice (hard) or the gate
    weight (soft) towards ``good``, from an even start."""
    venv = DummyVecEnv([TargetBanditEnv] * 8)
    env = MRMELVecEnv(venv, [ConstantExpert(-0.8, name="bad"), ConstantExpert(0.8, name="good")], gating=gating)
    model = PPO(
        MRMELPolicy,
        env,
        n_steps=16,
        batch_size=64,
        n_epochs=4,
        learning_rate=3e-3,
        ent_coef=0.0,
        seed=0,
        device="cpu",
        policy_kwargs={"net_arch": [16]},
    )
    obs_tensor = model.policy.obs_to_tensor(env.reset())[0]

    def p_good() -> float:
        return float(model.policy.expert_probabilities(obs_tensor)[:, 1].mean())

    before = p_good()
    assert before == pytest.approx(0.5, abs=0.05)  # the head starts near uniform (gain 0.01)
    model.learn(4 * 16 * 8)  # four PPO updates
    after = p_good()
    assert after > before + 0.1, (before, after)
    assert after > 0.6


@pytest.mark.parametrize("gating", ["hard", "soft"])
def test_active_rows_only_inference_matches_the_full_batch(gating: str) -> None:
    """``active_index``: the networks run on the active rows only, with the outputs those rows get in a
    full batch; inactive rows get residual 0, a valid expert part, value 0 and log-probability 0."""
    inner = DummyVecEnv([lambda: PointMassEnv(dim=1)] * 6)
    env = MRMELVecEnv(inner, [ConstantExpert([0.5], name="up"), ZeroExpert(1)], gating=gating)
    kwargs: dict[str, Any] = {"net_arch": [16]}
    full = PPO(MRMELPolicy, env, n_steps=8, seed=0, device="cpu", policy_kwargs=kwargs).policy
    lean = PPO(MRMELPolicy, env, n_steps=8, seed=0, device="cpu", policy_kwargs={**kwargs, "active_index": 1}).policy
    lean.load_state_dict(full.state_dict())
    obs = env.reset()
    flat = obs["observation"] if isinstance(obs, dict) else obs
    flat[:, 1] = [1.0, 0.0, 1.0, 0.0, 0.0, 1.0]  # the column playing the active flag
    active = flat[:, 1] > 0.5
    obs_t = full.obs_to_tensor(obs)[0]
    with th.no_grad():
        a_full, v_full, lp_full = full(obs_t, deterministic=True)
        a_lean, v_lean, lp_lean = lean(obs_t, deterministic=True)
    np.testing.assert_allclose(a_lean[active].numpy(), a_full[active].numpy(), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(v_lean[active].numpy(), v_full[active].numpy(), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(lp_lean[active].numpy(), lp_full[active].numpy(), rtol=1e-5, atol=1e-5)
    idle = a_lean[~active].numpy()
    assert (idle[:, 0] == 0).all() and (v_lean[~active] == 0).all() and (lp_lean[~active] == 0).all()
    np.testing.assert_allclose(idle[:, 1:].sum(axis=1), 1.0)
    pred_lean, _ = lean.predict(obs, deterministic=True)
    pred_full, _ = full.predict(obs, deterministic=True)
    np.testing.assert_allclose(pred_lean[active], pred_full[active], rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="active_index=9 is invalid"):
        PPO(MRMELPolicy, env, n_steps=8, device="cpu", policy_kwargs={"active_index": 9})
