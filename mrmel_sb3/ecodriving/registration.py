"""The built-in default task and the Gymnasium registration of the eco-driving env.

Importing :mod:`mrmel_sb3.ecodriving` registers ``mrmel_sb3/EcoDriving-v0`` in Gymnasium's registry, with
a *vector* entry point only: the task is many AVs sharing one policy, and one vehicle alone has no
well-defined ``gymnasium.Env`` (it appears and leaves with traffic, its reward is shared with the fleet,
the other AVs need actions too). So ``gymnasium.make`` refuses the id and ``gymnasium.make_vec`` builds
the SB3 :class:`~mrmel_sb3.ecodriving.vec_env.EcoDrivingVecEnv` of :func:`make_vec_env`:

.. code-block:: python

    import gymnasium as gym
    import mrmel_sb3.ecodriving  # registers mrmel_sb3/EcoDriving-v0

    env = gym.make_vec("mrmel_sb3/EcoDriving-v0", num_envs=2, horizon=200.0)  # 2 simulations x 32 slots

Without arguments both this factory and :class:`~mrmel_sb3.ecodriving.parallel_env.EcoDrivingParallelEnv`
run :func:`default_task`, one Salt Lake City task of the built-in dataset (package data, no download).
"""

from __future__ import annotations

import functools
from typing import Any

from gymnasium.vector import AutoresetMode

from mrmel_sb3.ecodriving.context import ScenarioContext
from mrmel_sb3.ecodriving.scenarios import ScenarioSet
from mrmel_sb3.ecodriving.vec_env import EcoDrivingVecEnv

#: Gymnasium id of the eco-driving env (:func:`make_vec_env` through ``gymnasium.make_vec``), registered by
#: ``import mrmel_sb3.ecodriving`` (which does not import this module: the registration names it).
ENV_ID = "mrmel_sb3/EcoDriving-v0"
#: Built-in dataset of the default task.
DEFAULT_DATASET = "salt-lake-city"
#: AV penetration of the default task (one of the examples' training penetrations).
DEFAULT_PENETRATION = 0.3
#: The default task is the first one that ``subsample(1, seed=DEFAULT_TASK_SEED)`` draws from the train split.
DEFAULT_TASK_SEED = 0


@functools.cache
def _default_context() -> ScenarioContext:
    splits = ScenarioSet.from_intersectionzoo(DEFAULT_DATASET).split_by_intersection()
    return splits["train"].subsample(1, seed=DEFAULT_TASK_SEED)[0]


def default_task(penetration: float = DEFAULT_PENETRATION) -> ScenarioContext:
    """The default built-in task: one approach of a Salt Lake City intersection of the dataset's train split.

    It is the task the examples draw first (``split_by_intersection()["train"].subsample(1, seed=0)``); the
    dataset is read once per process.

    :param penetration: AV penetration rate of the task
    """
    return _default_context().replace(penetration=float(penetration))


def make_vec_env(
    num_envs: int = 1, scenarios: Any = None, penetration: float = DEFAULT_PENETRATION, **kwargs: Any
) -> EcoDrivingVecEnv:
    """The eco-driving VecEnv of ``gymnasium.make_vec("mrmel_sb3/EcoDriving-v0")``.

    :param num_envs: number of SUMO simulations (``n_sims``); the VecEnv's ``num_envs`` is
        ``n_sims × slots_per_sim`` (one SB3 env per AV slot)
    :param scenarios: tasks (a ``ScenarioSet`` or a sequence of contexts); ``None``: :func:`default_task`
    :param penetration: AV penetration of the default task (ignored when ``scenarios`` is given)
    :param kwargs: further arguments of :class:`~mrmel_sb3.ecodriving.vec_env.EcoDrivingVecEnv`
        (``slots_per_sim``, ``horizon``, ``seed``, ...)
    """
    if "n_sims" in kwargs:
        raise ValueError("make_vec_env: give the number of simulations as num_envs, not n_sims")
    if scenarios is None:
        scenarios = [default_task(penetration)]
    env = EcoDrivingVecEnv(scenarios, n_sims=num_envs, **kwargs)
    # SB3's autoreset: a slot's next episode starts in the step that ends the last one (terminal_observation)
    metadata: dict[str, Any] = {**env.metadata, "autoreset_mode": AutoresetMode.SAME_STEP}
    env.metadata = metadata
    return env
