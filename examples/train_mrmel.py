"""MRMEL: one PPO policy picks one expert of a pool per step and adds a learned residual.

This example shows three things of the Python API:

- a custom expert pool: the paper's five nominal policies (GLOSA, IDM, +0.1, -0.1, zero; built by name with
  :func:`mrmel_sb3.make_experts`) plus ``cruise``, an expert of your own written as a
  :class:`~mrmel_sb3.FunctionExpert` over the named observation fields (``--paper-pool``: the five only);
- :class:`~mrmel_sb3.ExpertUsageCallback`: the share of each expert per rollout, logged to TensorBoard
  (``mrmel/expert_share/<name>``) and read back after training into the paper's Figure 4
  (``expert_usage.png``);
- hard or soft gating (``--gating soft``: the policy blends the experts with softmax weights).

Usage::

    python examples/train_mrmel.py                    # ~2 minutes on 2 cores, small network
    python examples/train_mrmel.py --gating soft --paper --total-timesteps 2000000 --horizon 1000
    tensorboard --logdir runs/examples/tb             # mrmel/expert_share/<name>
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from ecodriving_common import (
    Result,
    UsageCounter,
    evaluate,
    learn,
    make_parser,
    make_ppo,
    make_raw_env,
    parse_settings,
    print_result,
)

from mrmel_sb3 import (
    ActiveVecNormalize,
    ExpertUsageCallback,
    FunctionExpert,
    MRMELController,
    MRMELVecEnv,
    make_experts,
)
from mrmel_sb3.ecodriving.observation import ObservationLayout
from mrmel_sb3.experiments.plots import SHARE_PREFIX, plot_expert_usage, read_scalars
from mrmel_sb3.experts import ObsBatch

#: The paper's pool, by registry name, in its order.
PAPER_POOL = ("glosa", "idm", "const_acc", "const_dec", "zero")


def cruise_expert(layout: ObservationLayout) -> FunctionExpert:
    """An expert of your own: close half the gap to the speed limit per second, ignoring the signal.

    :param layout: the env's observation layout (the observation is scaled; ``layout.raw`` undoes it)
    """

    def cruise(obs: ObsBatch) -> np.ndarray:
        assert isinstance(obs, np.ndarray)  # the eco-driving observation is a flat Box
        gap = layout.raw(obs, "speed_limit") - layout.raw(obs, "speed")  # m/s
        return np.clip(gap / 2.0, -3.0, 3.0).astype(np.float32)[:, None]  # m/s², shape (n, 1)

    return FunctionExpert("cruise", cruise, observation_check=layout.check_space)


def make_pool(layout: ObservationLayout, custom: bool = True) -> list[Any]:
    """The paper's five experts, and ``cruise`` after them.

    :param layout: the env's observation layout
    :param custom: add the ``cruise`` expert
    """
    pool = make_experts(list(PAPER_POOL), layout=layout)
    return [*pool, cruise_expert(layout)] if custom else pool


def main(argv: Sequence[str] | None = None) -> dict[str, Result]:
    """Train MRMEL, draw its expert usage from TensorBoard, evaluate it against all human drivers.

    :param argv: command-line arguments (``None``: ``sys.argv[1:]``); see ``--help``
    :return: ``{"mrmel": result}``
    """
    parser = make_parser(__doc__)
    parser.add_argument("--gating", choices=("hard", "soft"), default="hard", help="pick one expert, or blend them")
    parser.add_argument("--paper-pool", action="store_true", help="the paper's five experts, without cruise")
    args, s = parse_settings(parser, argv)
    name = "mrmel" if args.gating == "hard" else "mrmel_soft"

    raw = make_raw_env(s)
    active = raw.layout.index("active")
    try:
        # Experts read the raw (physical) observation: MRMELVecEnv sits directly on the raw env, and
        # computes the experts of occupied slots only.
        mixed = MRMELVecEnv(raw, make_pool(raw.layout, custom=not args.paper_pool), gating=args.gating,
                            active_key=active, experts_on_active_only=True)  # fmt: skip
        # The env scales its own observations: only rewards are normalised, with statistics from occupied slots.
        env = ActiveVecNormalize(mixed, active_index=active, norm_obs=False, norm_reward=True)
        model = make_ppo(env, s, active)
        # Once per rollout: mrmel/expert_share/<name>, mrmel/residual_abs_mean, mrmel/nominal_mean/<name>.
        logs = learn(model, s, active, name, callbacks=[ExpertUsageCallback()])
        mixer = mixed.mixer  # the same experts, bounds and gating, to drive simulations outside the VecEnv
    finally:
        raw.close()

    # What the callback logged, read back from the event files of this run: tag -> (steps, values).
    series = read_scalars(logs)
    shares = {n: series[SHARE_PREFIX + n][1][-1] for n in mixer.expert_names if SHARE_PREFIX + n in series}
    print("expert shares in the last training rollout: " + ", ".join(f"{n} {v:.0%}" for n, v in shares.items()))
    print(f"expert usage over training (Figure 4): {plot_expert_usage(logs, s.out / 'expert_usage.png')}")

    # VecNormalize only normalised rewards, so the controller feeds the raw observation to the policy.
    controller = UsageCounter(MRMELController(model, mixer, deterministic=True), active)
    result = evaluate(name, controller, s)
    print_result(result, s)
    return {name: result}


# The SUMO simulations run in worker processes (forkserver or spawn): guard the entry point.
if __name__ == "__main__":
    main()
