"""Build the objects of an experiment from its config: scenario sets, experts, env stack, PPO model.

Every baseline of the paper is a configuration of the same machinery: multi-task RL = ``[zero]``,
RRL(X) = ``[X]``, MRTL = ``[glosa]``, MRMEL = the pool of five.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3 import PPO

from mrmel_sb3.buffers import ActiveAgentDictRolloutBuffer, ActiveAgentRolloutBuffer
from mrmel_sb3.ecodriving.observation import ObservationLayout
from mrmel_sb3.ecodriving.reward import RewardConfig
from mrmel_sb3.ecodriving.scenarios import ScenarioSet
from mrmel_sb3.ecodriving.simulation import ACTION_HIGH, ACTION_LOW
from mrmel_sb3.ecodriving.vec_env import EcoDrivingVecEnv
from mrmel_sb3.experiments.config import EXPERT_NAMES, EnvSection, ExperimentConfig
from mrmel_sb3.experts import hands_over
from mrmel_sb3.mixer import OBS_KEY, ExpertMixer
from mrmel_sb3.normalize import ActiveVecNormalize
from mrmel_sb3.policies import MRMELPolicy
from mrmel_sb3.registry import make_experts as registry_make_experts
from mrmel_sb3.vec_env import MRMELVecEnv

ACTIVATIONS: dict[str, type[th.nn.Module]] = {
    "tanh": th.nn.Tanh,
    "relu": th.nn.ReLU,
    "elu": th.nn.ELU,
    "leaky_relu": th.nn.LeakyReLU,
}


def make_experts(names: list[str] | tuple[str, ...], layout: Any = None) -> list[Any]:
    """Experts by config name, in the given order (built by :mod:`mrmel_sb3.registry`).

    :param names: among :data:`~mrmel_sb3.experiments.config.EXPERT_NAMES`
    :param layout: the eco-driving observation layout (default layout when ``None``)
    """
    for name in names:
        if name not in EXPERT_NAMES:
            raise ValueError(f"expert {name!r} is unknown; allowed: {sorted(EXPERT_NAMES)}")
    return registry_make_experts(list(names), action_dim=1, layout=layout)


def action_space() -> spaces.Box:
    """The eco-driving env's action space (longitudinal acceleration, m/s²)."""

    return spaces.Box(np.float32(ACTION_LOW), np.float32(ACTION_HIGH), shape=(1,), dtype=np.float32)


def make_mixer(names: list[str] | tuple[str, ...], gating: str = "hard", layout: Any = None) -> ExpertMixer:
    """The mixer a model of these experts was trained with (for evaluation outside the VecEnv).

    :param names: expert names, in training order
    :param gating: ``hard`` or ``soft``
    :param layout: observation layout (default when ``None``)
    """

    layout = layout if layout is not None else ObservationLayout()
    return ExpertMixer(make_experts(names, layout), action_space(), layout.observation_space(), gating=gating)  # type: ignore[arg-type]


def scenario_sets(env: EnvSection) -> tuple[Any, Any, str]:
    """Training and held-out scenario sets (disjoint) and the city / profile name.

    A dataset (``env.dataset``: ``salt-lake-city`` or an IntersectionZoo city folder) is split by
    intersection into train / validation / test (:meth:`ScenarioSet.split_by_intersection`, fixed seed);
    ``n_train_scenarios`` tasks are drawn from the train split and ``n_test_scenarios`` from the split
    named by ``env.eval_split`` (``test`` for reported numbers, ``validation`` for choosing settings).
    A synthetic profile samples ``n_train + n_test`` scenarios and holds ``n_test`` out.

    :param env: the config's env section
    """

    if env.dataset is not None:
        full = ScenarioSet.from_intersectionzoo(env.dataset, tasks=env.tasks)
        city = full[0].city or Path(env.dataset).name
        splits = full.split_by_intersection()
        train = splits["train"].subsample(env.n_train_scenarios, seed=env.scenario_seed)
        held_out = splits[env.eval_split].subsample(env.n_test_scenarios, seed=env.scenario_seed)
        return train, held_out, city
    total = env.n_train_scenarios + env.n_test_scenarios
    assert env.profile is not None  # validated: either a dataset or a profile
    full = ScenarioSet.from_profile(env.profile, total, seed=env.scenario_seed)
    train, test = full.train_test_split(test_fraction=env.n_test_scenarios / total, seed=env.scenario_seed)
    return train[: env.n_train_scenarios], test[: env.n_test_scenarios], str(env.profile)


def scenario_source(env: EnvSection) -> str:
    """The scenario source written in evaluation rows: the dataset (task kind, split) or the synthetic profile.

    Rows of different sources never compare (it is one of the row settings).

    :param env: the config's env section
    """
    if env.dataset is not None:
        return f"{env.dataset}:{env.tasks}:{env.eval_split}"
    return f"profile:{env.profile}:seed{env.scenario_seed}"


def with_penetrations(scenarios: Any, penetrations: list[float]) -> Any:
    """Every scenario at every penetration (penetration is a context feature the policy observes).

    :param scenarios: a ScenarioSet
    :param penetrations: AV penetration rates
    """

    return ScenarioSet([ctx.replace(penetration=p) for ctx in scenarios for p in penetrations], name=scenarios.name)


def make_env(cfg: ExperimentConfig, scenarios: Any, seed: int, n_sims: int | None = None) -> Any:
    """The raw many-vehicle VecEnv of a config (no mixing, no normalisation).

    :param cfg: experiment config
    :param scenarios: scenarios to sample from
    :param seed: env seed
    :param n_sims: override ``env.n_sims``
    """

    r = cfg.env.reward
    return EcoDrivingVecEnv(
        scenarios,
        n_sims=n_sims or cfg.env.n_sims,
        slots_per_sim=cfg.env.slots_per_sim,
        horizon=cfg.env.horizon,
        warmup=cfg.env.warmup,
        seed=seed,
        emission_model=cfg.env.emission_model,
        backend=cfg.env.backend,
        ray_address=cfg.env.ray_address,
        # a pool with the "sumo" expert hands steps over to SUMO: the env must take NaN as "SUMO drives"
        handover=any(hands_over(e) for e in make_experts(cfg.experts)),
        reward_config=RewardConfig(
            w_emission=r.w_emission,
            w_stop=r.w_stop,
            w_accel=r.w_accel,
            p_shared=r.p_shared,
            speed_term=r.speed_term,
            fleet=r.fleet,
            stop_penalty=r.stop_penalty,
        ),
    )


def wrap_env(cfg: ExperimentConfig, raw: Any) -> Any:
    """MRMEL mixing and reward normalisation over the raw env: ``ActiveVecNormalize(MRMELVecEnv(raw))``.

    The env normalises its own observations (scales in the layout), so only rewards are normalised, with
    return statistics from the active slots only (empty slots would drag the scale with their share).

    :param cfg: experiment config
    :param raw: the raw env from :func:`make_env`
    """

    layout = raw.layout
    mixed = MRMELVecEnv(
        raw,
        make_experts(cfg.experts, layout),
        gating=cfg.gating,  # type: ignore[arg-type]
        active_key=layout.index("active"),
        experts_on_active_only=True,
    )
    # soft gating appends the nominal actions: the observation is then a Dict with the state under "observation"
    return ActiveVecNormalize(
        mixed,
        active_index=layout.index("active"),
        active_key=OBS_KEY,
        norm_obs=False,
        norm_reward=cfg.ppo.normalize_reward,
        gamma=cfg.ppo.gamma,
    )


def make_model(
    cfg: ExperimentConfig, env: Any, tensorboard_log: str | None, seed: int, active_slots_only: bool = True
) -> Any:
    """``PPO(MRMELPolicy, env)`` with the config's numbers and the active-agent rollout buffer.

    :param cfg: experiment config
    :param env: the wrapped env from :func:`wrap_env`
    :param tensorboard_log: TensorBoard folder
    :param seed: seed of the model
    :param active_slots_only: rollout-time inference on the occupied slots only (``False``: on every slot,
        as plain PPO does; for benchmarks)
    """

    p, o = cfg.policy, cfg.ppo
    active_index = env.unwrapped.layout.index("active") if hasattr(env, "unwrapped") else -1
    dict_obs = isinstance(env.observation_space, spaces.Dict)  # soft gating: the nominal actions
    return PPO(
        MRMELPolicy,
        env,
        learning_rate=o.learning_rate,
        n_steps=o.n_steps,
        batch_size=o.batch_size,
        n_epochs=o.n_epochs,
        gamma=o.gamma,
        gae_lambda=o.gae_lambda,
        clip_range=o.clip_range,
        ent_coef=o.ent_coef,
        vf_coef=o.vf_coef,
        max_grad_norm=o.max_grad_norm,
        rollout_buffer_class=ActiveAgentRolloutBuffer if not dict_obs else ActiveAgentDictRolloutBuffer,
        rollout_buffer_kwargs={"active_index": active_index, **({"active_key": OBS_KEY} if dict_obs else {})},
        policy_kwargs={
            "net_arch": {"pi": list(p.net_arch), "vf": list(p.net_arch)},
            "activation_fn": ACTIVATIONS[p.activation],
            "log_std_init": p.log_std_init,
            "residual_entropy_weight": p.residual_entropy_weight,
            "expert_entropy_weight": p.expert_entropy_weight,
            "expert_prior": p.expert_prior,
            # rollout-time inference on the occupied slots only (most slots are empty)
            "active_index": active_index if active_index >= 0 and active_slots_only else None,
        },
        tensorboard_log=tensorboard_log,
        seed=seed,
        device="cpu",
        verbose=0,
    )
