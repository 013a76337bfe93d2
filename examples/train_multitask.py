"""Multi-task RL from scratch: plain PPO (``MlpPolicy``), no expert, on the same env and tasks as MRMEL.

The baseline MRMEL is measured against: one policy over every training task, conditioned on each task's
context through the observation (the approach's signal timing, speed limit, length and grade and the AV
penetration are observed features, :data:`CONTEXT`), learning the acceleration itself. This example shows
that the eco-driving env is an ordinary SB3 ``VecEnv``: an SB3 policy trains on
:class:`~mrmel_sb3.ecodriving.vec_env.EcoDrivingVecEnv` directly, with no ``MRMELVecEnv`` and no
``MRMELPolicy``; only the slot bookkeeping (train on occupied slots, normalise rewards from them, budget in
AV decisions) stays.

Usage::

    python examples/train_multitask.py                # ~2 minutes on 2 cores, small network
    python examples/train_multitask.py --paper --total-timesteps 2000000 --horizon 1000
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from ecodriving_common import Result, evaluate, learn, make_parser, make_ppo, make_raw_env, parse_settings, print_result

from mrmel_sb3 import ActiveVecNormalize

#: The task's context in the observation: what lets one policy tell the tasks apart.
CONTEXT = ("penetration", "green_time", "red_time", "cycle", "speed_limit", "lane_length", "grade")


def main(argv: Sequence[str] | None = None) -> dict[str, Result]:
    """Train plain PPO on every training task, evaluate it on held-out tasks against all human drivers.

    :param argv: command-line arguments (``None``: ``sys.argv[1:]``); see ``--help``
    :return: ``{"multitask": result}``
    """
    _, s = parse_settings(make_parser(__doc__), argv)

    raw = make_raw_env(s)
    active = raw.layout.index("active")
    print(f"observation: {raw.layout.size} features, the task's context among them ({', '.join(CONTEXT)}); "
          f"action: {raw.action_space}")  # fmt: skip
    try:
        env = ActiveVecNormalize(raw, active_index=active, norm_obs=False, norm_reward=True)
        model = make_ppo(env, s, active, policy="MlpPolicy")
        learn(model, s, active, "multitask")
    finally:
        raw.close()

    def policy(obs: np.ndarray) -> np.ndarray:
        # the raw observation, as in training (only rewards were normalised); SB3 clips to the action space
        return model.predict(obs, deterministic=True)[0]

    result = evaluate("multitask", policy, s)
    print_result(result, s)
    return {"multitask": result}


# The SUMO simulations run in worker processes (forkserver or spawn): guard the entry point.
if __name__ == "__main__":
    main()
